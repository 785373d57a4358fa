"""The loop state a resume needs beyond the saved files: the pose source's own state (as
arrays, where it keeps one: :meth:`PoseSource.snapshot`) and the exact poses the next frame
builds on.

Taken after every completed frame (cheap: a few hundred kB of copies), written with every
checkpoint and when a run stops early, so a crash mid-frame saves the state of the frame
before it, the one the saved poses end with.
"""

from __future__ import annotations

import io
import logging

import numpy as np

from ..io import write_bytes
from ..runfolder import RESUME_STATE
from .step import MappingRun

log = logging.getLogger("tsmap.app")


def _rows(pose: np.ndarray | None) -> np.ndarray:
    """A 4x4 pose, or a (0, 4) array for none (npz holds no None)."""
    return np.zeros((0, 4)) if pose is None else np.array(pose, dtype=np.float64)


def remember(run: MappingRun) -> None:
    """Keep the loop state after the frame just completed."""
    arrays = {
        "frames_done": np.array(len(run.records) + len(run.manifest.skipped)),
        "world_from_source": run.world_from_source.copy(),
        "prev_world_from_cam": _rows(run.prev_world_from_cam),
        "fusion_keyframe": run.keyframes.snapshot(),
    }
    arrays.update({f"pose.{k}": v for k, v in run.pose.snapshot().items()})
    run.resume_arrays = arrays
    history = run.resume_history
    history.append(arrays)
    waiting = run.fusion.oldest
    oldest = waiting.done_before if waiting is not None else int(arrays["frames_done"])
    while int(history[0]["frames_done"]) < oldest:
        history.popleft()


def write(run: MappingRun, complete: bool) -> None:
    """``resume_state.npz`` of the last remembered state; a complete run resumes nothing."""
    path = run.run_dir / RESUME_STATE
    if complete or run.resume_arrays is None:
        path.unlink(missing_ok=True)
        return
    buf = io.BytesIO()
    np.savez(buf, **run.resume_arrays)
    write_bytes(path, buf.getvalue())


def restore(run: MappingRun, done: int) -> bool:
    """Restore the saved loop and pose-source state; False when there is none to restore
    (a source that keeps no state, a run saved before the file existed, or a mismatch)."""
    path = run.run_dir / RESUME_STATE
    if done == 0 or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        log.warning("%s unreadable (%s); the pose source re-starts instead", path, exc)
        return False
    pose_arrays = {k[len("pose."):]: v for k, v in arrays.items() if k.startswith("pose.")}
    if int(arrays.get("frames_done", -1)) != done or not pose_arrays:
        return False
    run.pose.restore(pose_arrays)
    run.world_from_source = np.array(arrays["world_from_source"])
    prev = arrays["prev_world_from_cam"]
    run.prev_world_from_cam = prev.copy() if prev.size else None
    run.keyframes.restore(arrays["fusion_keyframe"])
    return True
