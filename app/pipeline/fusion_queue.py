"""Depths waiting to be fused.

While the pair's disparity offset is the pose source's running estimate, the estimate needs
the motion after a frame to be right for it: on KITTI 0009 it reads 0 px at frame 0 and
settles only some frames later. So a frame's depth waits ``pipeline.fuse_delay_frames``
frames (or, while the source says its estimate may still arrive, until it does) and is then
fused moved to the offset reached by then. Each integration's time is booked to its own
frame's fusion stage.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from dataclasses import dataclass

import numpy as np
from tsmap.core.geometry import with_disparity_offset

from .records import FrameRecord


@dataclass
class PendingFusion:
    """A frame's depth waiting to be fused."""

    image: np.ndarray
    calib: object
    world_from_cam: np.ndarray
    depth: object
    """The DepthFrame with ``offset_px`` applied (arrays copied when it waits: estimators
    may reuse theirs)."""
    offset_px: float
    dynamic: np.ndarray | None
    done_before: int
    """Frames done before this one: where a resume starts if its integration fails."""
    record: FrameRecord | None = None
    fused_offset_px: float | None = None
    frame_index: int = -1
    """The frame's own index (the map's frame store keys its inputs by it)."""
    odometry_world_from_cam: np.ndarray | None = None
    """The pose source's pose; ``world_from_cam`` is it corrected by loop closure."""


def detached(depth):
    """A DepthFrame whose arrays are its own (the estimator may overwrite its buffers)."""
    return dataclasses.replace(
        depth, disparity=depth.disparity.copy(), valid=depth.valid.copy(),
        depth_m=depth.depth_m.copy(),
        confidence=None if depth.confidence is None else depth.confidence.copy())


class FusionQueue:
    """The waiting depths, oldest first."""

    def __init__(self, fuse_confidence: bool) -> None:
        self.fuse_confidence = fuse_confidence
        """Scale each pixel's TSDF weight by the estimator's confidence."""
        self.items: collections.deque[PendingFusion] = collections.deque()

    def __len__(self) -> int:
        return len(self.items)

    @property
    def oldest(self) -> PendingFusion | None:
        return self.items[0] if self.items else None

    def push(self, item: PendingFusion) -> None:
        self.items.append(item)

    def clear(self) -> None:
        self.items.clear()

    def follow_revised_poses(self, revised: dict[int, np.ndarray]) -> None:
        """The waiting depths of frames whose records got revised poses take them."""
        for item in self.items:
            if item.record is not None and item.record.index in revised:
                item.world_from_cam = item.record.world_from_cam
                item.odometry_world_from_cam = item.record.odometry_world_from_cam

    def fuse(self, tsdf, offset_px: float, keep: int = 0) -> float:
        """Integrate the waiting depths into ``tsdf`` until ``keep`` are left, each moved to
        the offset of now (``offset_px``; a frame's own offset has seen only the motion up to
        it). An item whose integration fails stays first in the queue. Returns the ms spent
        on frames already recorded (their own fusion stage gets it)."""
        recorded_ms = 0.0
        while len(self.items) > keep:
            t0 = time.perf_counter()
            item = self.items[0]
            depth = with_disparity_offset(item.depth, offset_px - item.offset_px,
                                          item.calib.fx, item.calib.baseline_m)
            depth_m = np.where(depth.valid, depth.depth_m, 0.0).astype(np.float32)
            if item.dynamic is not None:
                depth_m[item.dynamic] = 0.0
            weight = depth.confidence if self.fuse_confidence else None
            tsdf.integrate(depth_m, item.image, item.calib, item.world_from_cam, weight=weight,
                           frame_index=item.frame_index)
            self.items.popleft()
            item.fused_offset_px = offset_px
            if item.record is not None:
                item.record.map_offset_px = offset_px
                ms = (time.perf_counter() - t0) * 1e3
                item.record.timings_ms["fusion"] += ms
                item.record.timings_ms["total"] += ms
                recorded_ms += ms
        return recorded_ms
