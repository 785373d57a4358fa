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
import zipfile

import numpy as np
from tsmap.core.geometry import invert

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
    arrays = dict(run.resume_arrays)
    if run.loop is not None:
        # The closer's state of now (a few MB: it is taken here, not after every frame), and
        # the frames it has seen; a resume uses it where that is where the files end.
        arrays.update({f"loop.{k}": v for k, v in run.loop.snapshot().items()})
        arrays["loop_frames_done"] = np.array(len(run.records) + len(run.manifest.skipped))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def _loop_state(arrays: dict[str, np.ndarray], done: int) -> str | None:
    """What keeps the saved loop state from continuing a run ``done`` frames in (None:
    nothing): the arrays :func:`remember` writes, in the shapes it writes them."""
    for key in ("frames_done", "world_from_source", "prev_world_from_cam", "fusion_keyframe"):
        if key not in arrays:
            return f"no {key!r} array"
    saved = arrays["frames_done"]
    if saved.shape != () or saved.dtype.kind not in "iu":
        return f"frames_done is {saved!r}, not a count"
    if int(saved) != done:
        # A run killed between the files of a checkpoint: the state is of the one before.
        return f"saved after {int(saved)} frames, the run's files after {done}"
    if arrays["world_from_source"].shape != (4, 4):
        return f"world_from_source of shape {arrays['world_from_source'].shape}, not (4, 4)"
    for key in ("prev_world_from_cam", "fusion_keyframe"):
        if arrays[key].shape not in ((4, 4), (0, 4)):
            return f"{key} of shape {arrays[key].shape}, not (4, 4) or (0, 4)"
    return None


def _what(exc: BaseException) -> str:
    """``Type: first line of the message`` of an exception, for a one-line report."""
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _read(path) -> dict[str, np.ndarray]:
    """Every array of the file; raises ValueError saying why it cannot be read."""
    arrays = None
    try:
        with open(path, "rb") as fh:
            if zipfile.is_zipfile(fh):
                fh.seek(0)
                with np.load(fh, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # a damaged archive fails in zipfile, zlib or numpy's reader
        raise ValueError(_what(exc)) from None
    if arrays is None:
        raise ValueError("not a complete .npz archive")
    return arrays


def restore(run: MappingRun, done: int) -> bool:
    """Restore the saved loop and pose-source state; False when there is none to restore
    (a source that keeps no state, or a run saved before the file existed). A file that
    cannot be used (damaged, not this source's, or of an earlier checkpoint than the other
    files) is said in one line and the pose source re-starts on the last saved frame
    instead: the saved poses, tables and map are all a resume needs, the state only makes
    it exact."""
    path = run.run_dir / RESUME_STATE
    if done == 0 or not path.is_file():
        _restart_loop(run, None)
        return False
    try:
        arrays = _read(path)
    except ValueError as exc:
        _unusable(run, path, str(exc))
        _restart_loop(run, None)
        return False
    _restore_loop(run, arrays, done, path)
    pose_arrays = {k[len("pose."):]: v for k, v in arrays.items() if k.startswith("pose.")}
    if not pose_arrays:
        return False  # the source keeps no state: it re-starts in any case
    wrong = _loop_state(arrays, done)
    if wrong is not None:
        _unusable(run, path, wrong)
        return False
    try:
        run.pose.restore(pose_arrays)
    except Exception as exc:  # arrays of another source or version: they do not fit
        run.pose.reset()  # a half-restored source would carry some of them on
        _unusable(run, path, f"the pose source's state does not fit ({_what(exc)})")
        return False
    run.world_from_source = np.array(arrays["world_from_source"], dtype=np.float64)
    prev = arrays["prev_world_from_cam"]
    run.prev_world_from_cam = np.array(prev, dtype=np.float64) if prev.size else None
    run.keyframes.restore(arrays["fusion_keyframe"])
    return True


def _restore_loop(run: MappingRun, arrays: dict, done: int, path) -> None:
    """The loop closer's saved state where it was taken after the frames the files hold;
    else the closer starts anew from the last saved frame's correction (the loops already
    closed stay in the saved poses and map; later ones are found among new keyframes). A
    state of another checkpoint than the files is said once, by the pose source's line."""
    if run.loop is None:
        return
    loop_arrays = {k[len("loop."):]: v for k, v in arrays.items() if k.startswith("loop.")}
    saved = arrays.get("loop_frames_done")
    if loop_arrays and saved is not None and saved.shape == () and int(saved) == done:
        try:
            run.loop.restore(loop_arrays)
            return
        except Exception as exc:  # arrays of another version: start anew
            why = f"the loop closer's state does not fit ({_what(exc)})"
    elif not loop_arrays:
        why = "no loop closer state"
    elif saved is not None and saved.shape == ():
        why = None  # of another checkpoint: the whole state is, and _loop_state says so
    else:
        why = "no loop closer frame count"
    _restart_loop(run, why, path)


def _restart_loop(run: MappingRun, why: str | None, path=None) -> None:
    """Start the closer anew, continuing the last saved frame's correction."""
    if run.loop is None or not run.records:
        return
    last = run.records[-1]
    # Formed only where a loop moved the frame: T @ inv(T) is not the identity to the bit.
    moved = not np.array_equal(last.world_from_cam, last.odometry_world_from_cam)
    run.loop.start_from(last.world_from_cam @ invert(last.odometry_world_from_cam) if moved
                        else np.eye(4))
    if why is not None:
        line = (f"warning: {path}: {why}; loop closure starts anew from the last saved frame "
                "(loops closed before stay in the saved poses and map)")
        log.info(line)
        run.console.print(line, style="yellow", markup=False, highlight=False, soft_wrap=True)


def _unusable(run: MappingRun, path, why: str) -> None:
    """One line: the file, what is wrong with it, and what the resume does instead."""
    line = (f"warning: {path}: resume state unusable ({why}); the pose source re-starts on "
            "the last saved frame instead")
    log.info(line)
    run.console.print(line, style="yellow", markup=False, highlight=False, soft_wrap=True)
