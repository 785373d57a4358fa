"""Pose sources that estimate nothing: ground truth, a trajectory file, identity.

They all answer before depth (``before_depth=True``) so the depth network gets the exact
cur_from_prev, and re-anchor their poses so the first frame they are asked for is identity.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tsmap.core.errors import ConfigError, SourceError
from tsmap.core.geometry import invert
from tsmap.core.types import DepthFrame, PoseEstimate, StereoFrame
from tsmap.pose.base import ConstantVelocityPrior, PoseSourceBase, new_stats
from tsmap.pose.trajectory import read_trajectory


class _AnchoredSource(PoseSourceBase):
    """Shared behaviour: anchoring at the first frame, the prior, counters."""

    name = "base"
    before_depth = True
    needs_depth = False

    def __init__(self) -> None:
        self._anchor_inv: np.ndarray | None = None
        self._prior = ConstantVelocityPrior()
        self.stats = new_stats()

    def prior(self, index: int) -> np.ndarray:
        return self._prior.predict()

    def reset(self) -> None:
        self._anchor_inv = None
        self._prior.reset()
        self.stats = new_stats()

    def _emit(self, world_from_source: np.ndarray, valid: bool) -> PoseEstimate:
        T = np.asarray(world_from_source, dtype=np.float64)
        if self._anchor_inv is None:
            self._anchor_inv = invert(T)
        pose = self._anchor_inv @ T
        self._prior.push(pose)
        self.stats["frames"] += 1
        if not valid:
            self.stats["invalid"] += 1
        return PoseEstimate(world_from_cam=pose, valid=bool(valid), source=self.name)


class GroundTruthPoses(_AnchoredSource):
    """The sequence's ground-truth poses (the frame's own ``gt_world_from_cam`` when it has
    one, else ``sequence.gt_poses()[frame.index]``), anchored at the first frame used."""

    name = "gt"

    def __init__(self, sequence=None) -> None:
        super().__init__()
        self._poses = None
        if sequence is not None:
            poses = sequence.gt_poses()
            if poses is None:
                raise ConfigError(
                    f"--pose gt: the sequence {getattr(sequence, 'format', '?')} has no "
                    "ground-truth poses; use vo, kiss, vo+kiss, identity or file:PATH"
                )
            self._poses = np.asarray(poses, dtype=np.float64)

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        if frame.gt_world_from_cam is not None:
            return self._emit(frame.gt_world_from_cam, True)
        if self._poses is not None and 0 <= frame.index < len(self._poses):
            return self._emit(self._poses[frame.index], True)
        raise SourceError(f"--pose gt: frame {frame.index} has no ground-truth pose")


class IdentityPoses(_AnchoredSource):
    """world_from_cam = identity on every frame: the "no pose" case (the camera is assumed
    still), to measure what temporal depth and fusion do without motion information."""

    name = "identity"

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        return self._emit(np.eye(4), True)


class FilePoses(_AnchoredSource):
    """Poses read from a KITTI (12 columns) or TUM (8 columns) trajectory file.

    KITTI lines are matched by frame index (line k = frame k). TUM lines are matched by
    timestamp: the line nearest to the frame's timestamp (``timestamps[frame.index]`` when
    ``timestamps`` is given, else ``frame.timestamp_s``), accepted within ``tolerance_s``.
    A frame the file does not cover gets the nearest pose with ``valid=False`` so a run keeps
    going and the metrics can leave it out. Poses are re-anchored so the first frame used is
    identity.
    """

    name = "file"

    def __init__(self, path, timestamps=None, tolerance_s: float = 0.02) -> None:
        super().__init__()
        self.path = Path(path)
        if not self.path.is_file():
            raise ConfigError(
                f"--pose file:{path}: no such file (expected a KITTI or TUM trajectory)")
        self._stamps, self._poses = read_trajectory(self.path)
        if self._stamps is not None:
            order = np.argsort(self._stamps, kind="stable")
            self._stamps, self._poses = self._stamps[order], self._poses[order]
        self._frame_stamps = (None if timestamps is None
                             else np.asarray(timestamps, dtype=np.float64))
        self.tolerance_s = float(tolerance_s)

    @property
    def format(self) -> str:
        return "kitti" if self._stamps is None else "tum"

    def __len__(self) -> int:
        return len(self._poses)

    def _lookup(self, frame: StereoFrame) -> tuple[np.ndarray, bool]:
        if self._stamps is None:
            k = int(np.clip(frame.index, 0, len(self._poses) - 1))
            return self._poses[k], k == frame.index
        if self._frame_stamps is not None and 0 <= frame.index < len(self._frame_stamps):
            t = float(self._frame_stamps[frame.index])
        else:
            t = float(frame.timestamp_s)
        k = int(np.searchsorted(self._stamps, t))
        cands = [c for c in (k - 1, k) if 0 <= c < len(self._stamps)]
        best = min(cands, key=lambda c: abs(self._stamps[c] - t))
        return self._poses[best], abs(self._stamps[best] - t) <= self.tolerance_s

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        pose, ok = self._lookup(frame)
        return self._emit(pose, ok)
