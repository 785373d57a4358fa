"""Stereo VO before depth, KISS-ICP refinement after depth (``--pose vo+kiss``).

Per frame the pipeline calls ``update(frame, None)`` (StereoVO on the images: the depth network
gets VO's motion) and then ``update(frame, depth)`` (KISS-ICP on the back-projected depth,
started from VO's motion). The output trajectory is this source's own: VO's relative motion
since the previous frame is composed onto the previous *output* pose, so the ICP guess never
carries VO's accumulated drift and the two estimators can disagree globally without harm.
ICP that fails (too few points) or jumps away from VO's motion by more than the configured
bounds is discarded for that frame and VO's motion is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from tsmap.core.geometry import invert
from tsmap.core.types import DepthFrame, PoseEstimate, StereoFrame
from tsmap.pose.base import ConstantVelocityPrior, new_stats


@dataclass
class VoKissConfig:
    """How KISS-ICP refines the visual odometry."""

    max_deviation_m: float = 0.5
    """ICP ending farther than this from VO's pose for the frame (m) is discarded."""
    max_deviation_deg: float = 3.0
    """ICP ending rotated more than this from VO's pose for the frame (deg) is discarded."""
    icp_weight: float = 0.25
    """Fraction of ICP's translation correction applied to VO's pose (1: ICP's translation,
    0: VO's). The information-weighted mean of two estimates with per-frame errors s_vo and
    s_icp takes s_vo^2 / (s_vo^2 + s_icp^2), ~0.3 for KITTI's s_vo ~0.06-0.09 m and
    s_icp ~0.11-0.13 m; the map keeps pulling, so the output follows it with a lag instead of
    absorbing each frame's ICP noise. KITTI 0009 with SGBM: ATE 0.11 m at 0.25 vs 0.22 m at 1
    (VO alone 0.12 m)."""
    keep_vo_rotation: bool = True
    """Take the rotation from VO and only the translation from ICP. Feature bearings fix the
    rotation far better than ICP on noisy stereo points (KITTI 0009, SGBM: per-frame rotation
    error 0.02 deg for VO vs 0.2-0.3 deg for ICP), while ICP anchors translation to the map."""


class VoKissOdometry:
    """PoseSource: StereoVO (before depth) refined by KISS-ICP (after depth)."""

    name = "vo+kiss"
    before_depth = True
    needs_depth = True

    def __init__(self, config: VoKissConfig | None = None, *, vo_config=None,
                 kiss_config=None) -> None:
        from tsmap.pose.kiss import KissIcpConfig, KissIcpOdometry
        from tsmap.pose.stereo_vo import StereoVO, StereoVOConfig

        self.config = config or VoKissConfig()
        kcfg = kiss_config if kiss_config is not None else KissIcpConfig()
        # The ICP guess is VO's pose, so the divergence test of KISS-ICP is the VO jump test.
        kcfg = replace(kcfg, max_deviation_m=self.config.max_deviation_m,
                       max_deviation_deg=self.config.max_deviation_deg)
        self.vo = StereoVO(vo_config if vo_config is not None else StereoVOConfig())
        self.kiss = KissIcpOdometry(kcfg)
        self._prior = ConstantVelocityPrior()
        self._reset_state()

    def _reset_state(self) -> None:
        self._last_out: np.ndarray | None = None  # output world_from_cam of the previous frame
        self._vo_prev: np.ndarray | None = None  # VO world_from_cam of the previous frame
        self._pending: tuple[int, np.ndarray, PoseEstimate] | None = None
        self.stats = new_stats()
        self.stats.update(vo_invalid=0, icp_rejected=0, icp_used=0)

    def prior(self, index: int) -> np.ndarray:
        return self._prior.predict()

    def _vo_step(self, frame: StereoFrame) -> tuple[np.ndarray, PoseEstimate]:
        vo_est = self.vo.update(frame, None)
        if self._last_out is None or self._vo_prev is None:
            guess = np.eye(4)
        else:
            guess = self._last_out @ (invert(self._vo_prev) @ vo_est.world_from_cam)
        self._vo_prev = vo_est.world_from_cam.copy()
        if not vo_est.valid:
            self.stats["vo_invalid"] += 1
        return guess, vo_est

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        """``depth`` None: VO's pose for the frame; with depth: the ICP-refined pose."""
        if depth is None:
            guess, vo_est = self._vo_step(frame)
            self._pending = (frame.index, guess, vo_est)
            return PoseEstimate(world_from_cam=guess.copy(), valid=vo_est.valid,
                                source=self.name)
        if self._pending is None or self._pending[0] != frame.index:
            # Called after depth only: run VO now.
            guess, vo_est = self._vo_step(frame)
        else:
            _, guess, vo_est = self._pending
        self._pending = None
        icp = self.kiss.update(frame, depth, initial_guess=guess)
        self.stats["frames"] += 1
        if icp.valid:
            # ICP anchored to the map is a valid measurement even when VO lost track.
            pose, valid = icp.world_from_cam.copy(), True
            w = self.config.icp_weight
            pose[:3, 3] = guess[:3, 3] + w * (pose[:3, 3] - guess[:3, 3])
            if self.config.keep_vo_rotation:
                pose[:3, :3] = guess[:3, :3]
            self.stats["icp_used"] += 1
        else:
            pose, valid = guess, vo_est.valid
            if self._last_out is not None:
                self.stats["icp_rejected"] += 1
        if not valid:
            self.stats["invalid"] += 1
        self.stats["reinitialisations"] = self.vo.stats.get("reinitialisations", 0)
        self._last_out = pose.copy()
        self._prior.push(pose)
        return PoseEstimate(world_from_cam=pose.copy(), valid=bool(valid), source=self.name)

    def reset(self) -> None:
        self.vo.reset()
        self.kiss.reset()
        self._prior.reset()
        self._reset_state()
