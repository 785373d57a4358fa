"""Helpers of the viewer tests: synthetic frames built by hand, and an .rrd reader."""

from __future__ import annotations

import numpy as np
from tsmap.core import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.core.geometry import make_pose, rotation_from_axis_angle


def make_calib(width: int = 96, height: int = 32) -> StereoCalib:
    """A KITTI-like calibration scaled to a small image."""
    s = width / 1242.0
    return StereoCalib(fx=721.5 * s, fy=721.5 * s, cx=609.6 * s, cy=172.9 * s,
                       baseline_m=0.54, width=width, height=height)


def make_frame(index: int, calib: StereoCalib, color=(255, 0, 255), with_gt: bool = False
               ) -> tuple[StereoFrame, DepthFrame, PoseEstimate]:
    """Frame ``index``: a flat-coloured pair, a ramp disparity, a camera moving 1 m/frame in z
    with a growing yaw, and (optionally) a ground truth offset by 0.1 m in x."""
    h, w = calib.height, calib.width
    left = np.empty((h, w, 3), np.uint8)
    left[:] = color
    right = left.copy()
    disparity = np.tile(np.linspace(1.0, 40.0, w, dtype=np.float32), (h, 1))
    valid = np.ones((h, w), bool)
    valid[:, : w // 8] = False
    depth_m = np.where(valid, calib.fx_baseline / disparity, 0.0).astype(np.float32)
    rot = rotation_from_axis_angle(np.array([0.0, 1.0, 0.0]) * 0.05 * index)
    world_from_cam = make_pose(rot, np.array([0.0, 0.0, float(index)]))
    gt = None
    if with_gt:
        gt = world_from_cam.copy()
        gt[0, 3] += 0.1
    frame = StereoFrame(index=index, timestamp_s=0.1 * index, left=left, right=right, calib=calib,
                        gt_world_from_cam=gt)
    depth = DepthFrame(disparity=disparity, depth_m=depth_m, valid=valid)
    pose = PoseEstimate(world_from_cam=world_from_cam, valid=index != 1, source="test")
    return frame, depth, pose


def read_rrd(path) -> dict[str, list[dict]]:
    """Every row of the first recording in ``path``, read back with Rerun's own reader:
    {entity path without the leading '/': [row dict, ...]} sorted by the "frame" timeline
    (static rows first)."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(str(path)).stream():
        table = chunk.to_record_batch().to_pylist()
        entity = chunk.entity_path.lstrip("/")
        for row in table:
            row["_static"] = chunk.is_static
        rows.setdefault(entity, []).extend(table)
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: (not r["_static"], r.get("frame") or -1))
    return rows
