"""What a run writes into its folder at each checkpoint and at its end; every file goes
through an atomic rename, so an interrupted run leaves valid files."""

from __future__ import annotations

import io
import logging

import numpy as np

from ..io import write_bytes, write_json
from .closure import LOOP_FILE, ODOMETRY_POSES, finish_map
from .records import write_metrics_before, write_tables
from .step import MappingRun

log = logging.getLogger("tsmap.app")

ADAPTED_WEIGHTS = "adapted.pt"
"""``--adapt``: the adapted weights in the run folder (a checkpoint ``--weights`` loads)."""
ADAPT_STATE = "adapt_state.pt"
"""``--adapt``: the adapter's optimiser and guard state, for ``--resume``."""


def save_progress(run: MappingRun, final: bool) -> list[str]:
    """Write what was computed so far; returns the names written."""
    from tsmap.pose.trajectory import write_kitti, write_tum

    # The map on disk holds every frame recorded so far (a resume continues from it).
    try:
        run.fuse_waiting()
    except Exception as exc:  # the caller raises it once the files are written
        log.error("fusing the waiting depth failed: %s", exc)
        run.forget_unfused(exc)
    if final and run.loop is not None:
        finish_map(run)
    written = []
    d = run.run_dir
    if run.records:
        if run.loop is not None:
            # Before poses_kitti.txt: a run killed between the two still has both trajectories
            # of every frame poses_kitti.txt holds.
            write_kitti(d / ODOMETRY_POSES,
                        np.stack([r.odometry_world_from_cam for r in run.records]))
            written.append(ODOMETRY_POSES)
        poses = np.stack([r.world_from_cam for r in run.records])
        write_kitti(d / "poses_kitti.txt", poses)
        write_tum(d / "poses_tum.txt", np.array([r.timestamp_s for r in run.records]), poses)
        written += ["poses_kitti.txt", "poses_tum.txt"]
    if run.loop is not None:
        write_json(d / LOOP_FILE, run.loop.summary())
        written.append(LOOP_FILE)
    write_tables(d, run.records)
    written += ["timings.csv", "frames.csv"]
    run.tsdf.save(d / "tsdf.npz")
    written.append("tsdf.npz")
    if run.samples:
        buf = io.BytesIO()
        np.savez_compressed(buf, **{f"{k}_{s['index']}": v for s in run.samples
                                    for k, v in s.items() if k != "index"})
        write_bytes(d / "eval_samples.npz", buf.getvalue())
    if run.adapter is not None:
        written += _save_adaptation(run)
    if final:
        written += _export_map(run)
    run.manifest.frames_done = len(run.records) + len(run.manifest.skipped)
    run.manifest.save(d)
    return written


def _save_adaptation(run: MappingRun) -> list[str]:
    """adapted.pt (a checkpoint --weights loads), adapt_state.pt (what --resume needs
    beyond it: optimiser, guard, records) and adapt.json (what metrics.json reports)."""
    import torch
    from tsmap.core.io import atomic_write
    from tsmap.depth.checkpoint import save_checkpoint

    d = run.run_dir
    save_checkpoint(run.adapter.model, d / ADAPTED_WEIGHTS)
    state = run.adapter.state()
    atomic_write(d / ADAPT_STATE, lambda fh: torch.save(state, fh))
    summary = run.adapter.summary()
    summary["per_frame"] = [{"index": r.index, "ms": r.ms, **r.loss}
                            for r in run.adapter.records]
    write_json(d / "adapt.json", summary)
    write_metrics_before(d, run.records)
    return [ADAPTED_WEIGHTS, ADAPT_STATE, "adapt.json"]


def _export_map(run: MappingRun) -> list[str]:
    # Streamed from the rolled-out parts and the grid: the whole route, in bounded memory,
    # without the floating pieces under tsdf.min_component_triangles.
    run.map_sizes = run.tsdf.write_map(run.run_dir / "cloud.ply", run.run_dir / "mesh.ply",
                                       run.tsdf.config.min_component_triangles)
    if run.viewer is not None and run.cfg.viewer.kind != "none":
        cloud = run.tsdf.extract_point_cloud()
        run.viewer.log_map(cloud.points, cloud.colors,
                           run.records[-1].index if run.records else 0)
        mesh = run.tsdf.extract_mesh()
        run.viewer.log_mesh(mesh.vertices, mesh.triangles, mesh.colors, mesh.normals)
    return ["cloud.ply", "mesh.ply"]


def restore_saved(run: MappingRun) -> int:
    """Load a partial run's records, TSDF and adaptation; returns how many planned frames
    are done."""
    from tsmap.fusion.tsdf import PARTS_DIRNAME, TsdfMap

    from .records import read_records

    d = run.run_dir
    manifest = run.manifest
    if manifest.frames_done == 0:
        return 0
    run.tsdf = TsdfMap.load(d / "tsdf.npz", parts_dir=d / PARTS_DIRNAME)
    kept = manifest.frames_done - len(manifest.skipped)
    records = read_records(d, at_least=kept)
    run.records.extend(_checkpoint_records(run, records, kept))
    if run.adapter is not None:
        _restore_adaptation(run)
    return manifest.frames_done


def _checkpoint_records(run: MappingRun, records: list, kept: int) -> list:
    """The records of the checkpoint the saved map holds.

    A checkpoint writes the poses and tables, then the map, then run.json. A run killed
    (SIGKILL, the OOM killer, a power cut) in the middle of one leaves the tables ahead of
    run.json: frames the map does not hold yet (killed before the map) are dropped, and
    where the map holds them too (killed before run.json) the run continues after them.
    Each checkpoint fuses every recorded frame's depth, so the map holds the frames whose
    ``fused`` flag is set.
    """
    from tsmap.core import OutputError

    held = run.tsdf.num_integrated
    fused = lambda rs: sum(r.fused for r in rs)  # noqa: E731
    if fused(records[:kept]) == held:
        return records[:kept]
    manifest = run.manifest
    if len(records) <= kept or fused(records) != held:
        raise OutputError(f"{run.run_dir}: tsdf.npz holds {held} frames, frames.csv "
                          f"{fused(records[:kept])} fused frames of the {kept} run.json says "
                          "are saved; the files are of different runs, cannot resume")
    planned = manifest.frames_planned
    done = planned.index(records[-1].position) + 1
    recorded = {r.position for r in records}
    skipped = {s["index"] for s in manifest.skipped}
    # Frames of the unsaved checkpoint that were skipped: their reasons went with run.json.
    manifest.skipped += [{"index": int(p), "reason": "could not be read (before the run was "
                          "killed; the reason was not saved)"}
                         for p in planned[:done] if p not in recorded and p not in skipped]
    run.console.print(f"warning: {run.run_dir}: the run was stopped after saving the map of "
                      f"frame {records[-1].position}, before run.json; continuing after it",
                      style="yellow", markup=False, highlight=False, soft_wrap=True)
    manifest.frames_done = done
    return records


def _restore_adaptation(run: MappingRun) -> None:
    """Continue from the adapted weights and the adapter's state the run saved."""
    import torch
    from tsmap.depth.checkpoint import load_checkpoint

    d = run.run_dir
    if not (d / ADAPTED_WEIGHTS).is_file() or not (d / ADAPT_STATE).is_file():
        return
    run.adapter.load_weights(load_checkpoint(d / ADAPTED_WEIGHTS))
    run.adapter.load_state(torch.load(d / ADAPT_STATE, map_location="cpu",
                                      weights_only=False))
    # The cadence continues from the frames saved (a stop mid-frame counted one more).
    run.adapter.frames_seen = len(run.records)
    run.estimator.model = run.adapter.inference_model
