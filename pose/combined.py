"""Stereo VO fused with KISS-ICP (``--pose vo+kiss``).

Per frame the pipeline calls ``update(frame, None)`` (StereoVO on the images: the depth network
gets VO's motion) and then ``update(frame, depth)``. The second call registers the
back-projected depth against the KISS-ICP map with VO's pose as a Gaussian prior: the result
is the maximum a posteriori pose of the two, each weighed by its measured uncertainty. ICP's
information is its Gauss-Newton information scaled down to its measured per-frame error; VO's
is set by how little VO drifts per metre (its per-frame errors cancel over its bundle
adjustment window), loosened when VO tracks few inliers, and VO's rotation is kept. A
consistency test then decides the frame:

- ``fused``: the fused position lies within ``gate_sigmas`` of VO's uncertainty from VO's: both
  agree, the fused pose is kept;
- ``vo``: ICP failed (too few points or inliers, a jump) or pulled the pose further than the
  test allows (a moving object, a map error): VO's pose is kept;
- ``kiss``: VO lost track; ICP alone, started from the constant-velocity guess, carries the
  frame; ``prior``: both failed, the constant-velocity guess (marked invalid).

The output trajectory is this source's own: VO's relative motion since the previous frame is
composed onto the previous output pose, so the prior never carries VO's accumulated drift.
The frame's decision is :meth:`VoKissOdometry.frame_label` (frames.csv's ``pose_source``; its
details in ``frame_info``); the map
always grows at the output pose. VO's running estimate of the pair's disparity offset is
handed to the ICP half, whose depth would otherwise be too long (KITTI raw's pairs are
short by about half a pixel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import axis_angle_from_rotation, invert
from tsmap.core.types import DepthFrame, PoseEstimate, StereoFrame
from tsmap.pose.base import ConstantVelocityPrior, PoseSourceBase, new_stats
from tsmap.pose.kiss import KissIcpConfig, KissIcpOdometry
from tsmap.pose.stereo_vo import StereoVO
from tsmap.pose.vo_config import StereoVOConfig

WINNERS = ("vo", "fused", "kiss", "prior")


@dataclass
class VoKissConfig:
    """How KISS-ICP and the visual odometry are weighed and when ICP's correction is refused."""

    # --- user settings
    gate_sigmas: float = 3.0
    """ICP's correction is refused when the fused pose lies further than this from VO's, in
    VO's sigmas (Mahalanobis over position and rotation)."""
    use_vo_disparity_offset: bool = True
    """Give the ICP half VO's running estimate of the disparity offset of the pair."""

    # --- advanced
    vo_sigma_per_m: float = 0.002
    """Uncertainty of VO's position for a frame, per metre VO moved in it (at
    ``vo_reference_inliers`` inliers), against which ICP's correction is weighed. Not VO's
    per-frame error: VO's errors largely cancel over its bundle adjustment window, ICP's do
    not, so VO's weight reflects its drift, which grows with the distance travelled. Larger
    values let ICP's per-frame errors into the path; a fixed sigma instead of one per metre
    holds a slow handheld camera too tight."""
    vo_sigma_min_m: float = 0.0002
    """Floor of VO's position uncertainty (m) for frames that barely move."""
    vo_sigma_deg: float | None = None
    """Rotation uncertainty of VO (deg); None keeps VO's rotation. Feature bearings fix the
    rotation far better than ICP on stereo points: weighing ICP's rotation in at all made
    the drift worse."""
    vo_reference_inliers: int = 300
    """VO's uncertainty grows as sqrt(this / the frame's tracked inliers) when fewer are
    tracked (blur, texture-poor views): ICP's weight grows where VO weakens."""
    icp_sigma_scale: float = 5.0
    """ICP's real per-frame error over the sigma of its Gauss-Newton covariance, which treats
    every point as independent while SGBM's errors come in patches."""
    max_deviation_m: float = 0.5
    """ICP ending farther than this from VO's pose for the frame (m) is refused outright."""
    max_deviation_deg: float = 3.0
    """ICP ending rotated more than this from VO's pose for the frame (deg) is refused."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name in ("vo_sigma_per_m", "vo_sigma_min_m", "icp_sigma_scale", "gate_sigmas",
                     "max_deviation_m", "max_deviation_deg", "vo_reference_inliers"):
            if not getattr(self, name) > 0:
                raise ConfigError.field(name, getattr(self, name), "a number > 0")
        if self.vo_sigma_deg is not None and not self.vo_sigma_deg > 0:
            raise ConfigError.field("vo_sigma_deg", self.vo_sigma_deg, "degrees > 0 or null")


class VoKissOdometry(PoseSourceBase):
    """PoseSource: StereoVO (before depth) fused with KISS-ICP (after depth)."""

    name = "vo+kiss"
    before_depth = True
    needs_depth = True

    def __init__(self, config: VoKissConfig | None = None, *,
                 vo_config: StereoVOConfig | None = None,
                 kiss_config: KissIcpConfig | None = None) -> None:
        self.config = config or VoKissConfig()
        kcfg = kiss_config if kiss_config is not None else KissIcpConfig()
        # The ICP guess is VO's pose, so KISS-ICP's divergence test is the VO jump test,
        # and the disparity offset is VO's (its bundle adjustment measures it from many views).
        kcfg = replace(kcfg, max_deviation_m=self.config.max_deviation_m,
                       max_deviation_deg=self.config.max_deviation_deg,
                       estimate_disparity_offset=False)
        self.vo = StereoVO(vo_config if vo_config is not None else StereoVOConfig())
        self.kiss = KissIcpOdometry(kcfg)
        self._prior = ConstantVelocityPrior()
        self._reset_state()

    def _reset_state(self) -> None:
        self._last_out: np.ndarray | None = None  # output world_from_cam of the previous frame
        self._vo_prev: np.ndarray | None = None  # VO world_from_cam of the previous frame
        self._pending: tuple[int, np.ndarray, PoseEstimate] | None = None
        self.frame_info: dict = {}
        self.stats = new_stats()
        self.stats.update({f"winner_{w}": 0 for w in WINNERS})
        self.stats.update(vo_invalid=0, icp_refused=0)

    @property
    def disparity_offset_px(self) -> float:
        """VO's running estimate of the pair's disparity offset (px)."""
        return self.vo.disparity_offset_px

    def prior(self, index: int) -> np.ndarray:
        return self._prior.predict()

    def continue_with_offset(self, offset_px: float) -> None:
        """The offset is VO's: a re-started source continues from the one the run reached."""
        self.vo.continue_with_offset(offset_px)

    def frame_label(self, estimate: PoseEstimate) -> str:
        """Which of the two carried the last frame: vo, fused, kiss or prior."""
        return str(self.frame_info.get("winner", estimate.source))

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

    def _vo_information(self, step_m: float) -> np.ndarray:
        """Information of VO's pose for a frame in which VO moved ``step_m`` (position,
        rotation; world axes)."""
        c = self.config
        state = self.vo.state
        tracked = len(state.track_uv) if state is not None else 0
        scale = max(1.0, c.vo_reference_inliers / max(tracked, 1))  # variance ratio
        sigma = max(c.vo_sigma_per_m * step_m, c.vo_sigma_min_m)
        rot = (math.radians(c.vo_sigma_deg) ** -2 / scale if c.vo_sigma_deg is not None
               else 1e12)  # None: VO's rotation stands
        return np.diag([sigma ** -2 / scale] * 3 + [rot] * 3)

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        """``depth`` None: VO's pose for the frame; with depth: the fused pose."""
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
        if self.config.use_vo_disparity_offset:
            self.kiss.disparity_offset_px = self.vo.disparity_offset_px
        pose, valid, info = self._decide(self.kiss.points(frame, depth), guess, vo_est)
        self.stats["frames"] += 1
        self.stats[f"winner_{info['winner']}"] += 1
        if not valid:
            self.stats["invalid"] += 1
        self.stats["reinitialisations"] = self.vo.stats.get("reinitialisations", 0)
        self.frame_info = info
        self._last_out = pose.copy()
        self._prior.push(pose)
        return PoseEstimate(world_from_cam=pose.copy(), valid=bool(valid), source=self.name)

    def _decide(self, points: np.ndarray, guess: np.ndarray, vo_est: PoseEstimate
                ) -> tuple[np.ndarray, bool, dict]:
        """(output pose, valid, frame_info) of one frame; adds the frame to the ICP map."""
        kiss, c = self.kiss, self.config
        if self._last_out is None:
            kiss.register(points, guess)  # the first frame starts the map at the origin
            return guess, vo_est.valid, {"winner": "vo"}
        if not vo_est.valid:
            start = self._prior.predict_world_from_cam()
            reg = kiss.align(points, start)
            if kiss.check(reg, start):
                kiss.commit(points, reg.world_from_cam)
                return reg.world_from_cam, True, {"winner": "kiss", "icp_inliers": reg.inliers}
            kiss.commit(points, start)
            return start, False, {"winner": "prior"}
        vo_info = self._vo_information(float(np.linalg.norm(guess[:3, 3]
                                                             - self._last_out[:3, 3])))
        reg = kiss.align(points, guess, prior_information=vo_info,
                         data_weight=c.icp_sigma_scale ** -2)
        info = {"winner": "vo", "icp_inliers": reg.inliers}
        pose = guess
        if kiss.check(reg, guess):
            delta = reg.world_from_cam
            e = np.r_[delta[:3, 3] - guess[:3, 3],
                      axis_angle_from_rotation(delta[:3, :3] @ guess[:3, :3].T)]
            sigmas = float(np.sqrt(e[:3] @ vo_info[:3, :3] @ e[:3]))
            info["correction_m"] = float(np.linalg.norm(e[:3]))
            info["correction_sigmas"] = sigmas
            if sigmas <= c.gate_sigmas:
                pose = reg.world_from_cam
                info["winner"] = "fused"
            else:
                self.stats["icp_refused"] += 1
        else:
            self.stats["icp_refused"] += 1
        kiss.commit(points, pose)
        return pose, True, info

    def reset(self) -> None:
        self.vo.reset()
        self.kiss.reset()
        self._prior.reset()
        self._reset_state()
