"""Loop closure in the run: the closer sees each frame's odometry and depth, and a correction
moves the records, the depths waiting for fusion, the map and the viewer's path.

The odometry the pose source and the network work in is never changed: each record keeps
it (``odometry_world_from_cam``, written as ``poses_odometry_kitti.txt``) beside the
corrected pose (``world_from_cam``, ``poses_kitti.txt``), and the map is fused at the
corrected one.
"""

from __future__ import annotations

import logging
import time

import numpy as np

log = logging.getLogger("tsmap.app")

LOOP_FILE = "loop.json"
"""What the loop closure found and did (metrics.json's ``loop`` section is read from it)."""
ODOMETRY_POSES = "poses_odometry_kitti.txt"
"""With loop closure: the pose source's own trajectory, beside the corrected poses_kitti.txt."""

ODOMETRY_SOURCES = ("vo", "kiss", "vo+kiss")
"""Pose sources whose trajectory drifts: ``loop.mode`` auto closes loops for these."""


def loop_enabled(cfg) -> bool:
    """Whether the run closes loops (``loop.mode``, auto: for odometry pose sources)."""
    from tsmap.core import ConfigError

    mode = cfg.loop.mode
    odometry = cfg.pose.source in ODOMETRY_SOURCES
    if mode == "on" and not odometry:
        raise ConfigError(f"--loop on: pose source {cfg.pose.source!r} does not drift; loop "
                          f"closure corrects odometry ({', '.join(ODOMETRY_SOURCES)})")
    return mode == "on" or (mode == "auto" and odometry)


def make_closer(cfg, calib, console):
    """The run's LoopCloser, or None when loop closure is off. Under ``auto`` a missing
    GTSAM (the optional extra ``loop``) turns it off, and the run says so; ``on`` then
    fails with one line before the run starts."""
    if not loop_enabled(cfg):
        return None
    from tsmap.pose.loop.closer import LoopCloser
    from tsmap.pose.loop.graph import GTSAM_MISSING, gtsam_available

    if cfg.loop.mode == "auto" and not gtsam_available():
        console.print(f"loop closure off: {GTSAM_MISSING}", style="yellow", markup=False,
                      highlight=False, soft_wrap=True)
        return None

    return LoopCloser(cfg.loop, calib.K, calib.baseline_m)


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def observe(run, frame, depth, est, odom_pose: np.ndarray, fuse_allowed: bool,
            timings: dict) -> np.ndarray:
    """Show the closer the frame; apply a correction it finds. Returns the frame's
    corrected pose (its odometry pose while no loop was closed)."""
    closer = run.loop
    if closer is None:
        return odom_pose
    if fuse_allowed and depth is not None and est.valid:
        a = time.perf_counter()
        depth_m = np.where(depth.valid, depth.depth_m, 0.0).astype(np.float32)
        correction = closer.observe(int(frame.index), odom_pose, _gray(frame.left), depth_m)
        if correction is not None:
            apply_correction(run, correction)
        timings["loop"] = (time.perf_counter() - a) * 1e3
    return closer.corrected(int(frame.index), odom_pose)


def apply_correction(run, correction) -> None:
    """The graph moved the keyframes: every record and waiting depth takes its corrected
    pose, the map is rebuilt at them when a fused frame moved more than
    ``loop.rebuild_shift_m``, and the viewer draws the revised path and the loop edges."""
    closer = run.loop
    for rec in run.records:
        rec.world_from_cam = closer.corrected(rec.index, rec.odometry_world_from_cam)
    for item in run.fusion.items:
        item.world_from_cam = closer.corrected(item.frame_index, item.odometry_world_from_cam)
    a = time.perf_counter()
    rebuilt = remap(run, closer.config.rebuild_shift_m)
    book = closer.corrections[-1]
    book["map_ms"] = round((time.perf_counter() - a) * 1e3, 1)
    book["map_frames"] = rebuilt
    log.info("loop closed at frame %d with frame %d (%d inliers): keyframes moved up to "
             "%.2f m; %s", correction.loop["frame"], correction.loop["match_frame"],
             correction.loop["inliers"], correction.max_shift_m,
             f"map rebuilt from {rebuilt} frames" if rebuilt else "map kept")
    if run.viewer is not None:
        run.viewer.revise_trajectory([r.world_from_cam for r in run.records])
        run.viewer.log_loops(loop_segments(closer), correction.frame_index)
        if rebuilt and run.cfg.viewer.kind != "none":
            cloud = run.tsdf.extract_preview_cloud()
            run.viewer.log_map(cloud.points, cloud.colors, correction.frame_index)


def finish_map(run) -> None:
    """Before the export: the map rebuilt once more where the corrections since the last
    rebuild moved a fused frame more than ``loop.export_shift_m``."""
    a = time.perf_counter()
    frames = remap(run, run.loop.config.export_shift_m)
    run.loop.final_rebuild = {"frames": frames,
                              "ms": round((time.perf_counter() - a) * 1e3, 1)}


def remap(run, limit_m: float) -> int:
    """Rebuild the map at the corrected poses when a fused frame stands more than
    ``limit_m`` off the pose it was fused at; returns the frames re-integrated (0: the map
    was kept)."""
    fused = run.tsdf.frame_poses()
    if not fused:
        return 0
    by_index = {r.index: r for r in run.records}
    new = {}
    shift = 0.0
    for index, at in fused.items():
        rec = by_index.get(index)
        if rec is None:
            continue
        new[index] = rec.world_from_cam
        shift = max(shift, float(np.linalg.norm(rec.world_from_cam[:3, 3] - at[:3, 3])))
    if shift <= limit_m:
        return 0
    stats = run.tsdf.reintegrate(new)
    return int(stats["frames"])


def loop_segments(closer) -> np.ndarray:
    """(N, 2, 3): each accepted loop's two keyframes at their corrected positions."""
    segs = [(closer.kf_map[lp["match_keyframe"]][:3, 3], closer.kf_map[lp["keyframe"]][:3, 3])
            for lp in closer.loops]
    return np.asarray(segs, np.float64).reshape(-1, 2, 3)
