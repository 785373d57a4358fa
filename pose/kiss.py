"""KISS-ICP odometry on back-projected stereo depth.

Each frame's DepthFrame is back-projected (valid pixels, every ``stride``-th pixel, closer
than a maximum depth) into camera-frame points (x right, y down, z forward) and registered
against KISS-ICP's local voxel map. KISS-ICP is axis-agnostic: its pose output is
world_from_sensor = world_from_cam with world = the first camera.

Stereo is not LiDAR: depth noise grows with the square of depth,
sigma_z = z^2 * sigma_d / (fx * b), so the range is cut where sigma_z exceeds
``max_depth_sigma_m``: z_max = sqrt(max_depth_sigma_m * fx * b / disparity_sigma_px). On KITTI
(fx 721.5 px, b 0.533 m) with sigma_d 0.5 px and 2 m this gives 39.2 m (1 m would give
27.7 m). The 2 m bound is measured, not assumed: ICP needs structure along the road, and the
longer range won on both KITTI 0009 with SGBM depth (ATE 0.23 vs 0.36 m, same drift) and the
synthetic street (ATE 0.07 vs 0.20 m); the far, noisy points weigh little once voxelised. The
voxel size follows KISS-ICP's own rule (1 % of the range, its 1 m default for 100 m LiDAR)
clamped to 0.1..0.5 m: 0.39 m on KITTI, ~3x the depth noise at 10 m (0.13 m at 0.5 px), and
~2-4k registration points per frame.

The initial guess of every registration is ours, not KISS-ICP's internal constant-velocity
guess: :class:`KissIcpOdometry` drives KISS-ICP's components (voxelisation, adaptive
threshold, registration, local map) itself so that ``vo+kiss`` can start ICP from the
visual-odometry pose. Without an external guess it uses the same constant-velocity model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import (
    backproject,
    invert,
    make_pose,
    rotation_angle,
    transform_points,
    translation_norm,
)
from tsmap.core.types import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.pose.base import new_stats


@dataclass
class KissIcpConfig:
    """KISS-ICP on stereo depth: which points, which range, how to register."""

    stride: int = 3
    """Pixel stride of the back-projection (3: a ninth of the pixels, ~35k points at
    1242x375, before voxelisation; the map voxels are coarser than the stride anyway)."""
    min_depth_m: float = 1.0
    """Points closer than this are dropped (bonnet, stereo blind zone)."""
    max_depth_m: float | None = None
    """Farthest depth used (m); None derives it from the stereo uncertainty below."""
    disparity_sigma_px: float = 0.5
    """Assumed disparity noise (px) for the derived maximum depth."""
    max_depth_sigma_m: float = 2.0
    """Largest depth noise sigma_z = z^2 sigma_d / (fx b) accepted (m) for the derived range."""
    max_depth_cap_m: float = 80.0
    """Upper bound of the derived maximum depth (m), for very wide baselines."""
    voxel_size_m: float | None = None
    """Voxel size of KISS-ICP's map (m); None: 1 % of the maximum depth clamped to 0.1..0.5."""
    max_points_per_voxel: int = 2
    """Points kept per map voxel. KISS-ICP's LiDAR default is 20; every ICP iteration scans
    27 voxels x this many points per registration point, and dense stereo fills voxels at
    once, so 2 is ~5x faster per iteration and measured no less accurate on KITTI."""
    initial_threshold_m: float = 1.0
    """Correspondence threshold before the adaptive threshold has seen motion (m)."""
    min_motion_m: float = 0.1
    """Motion below which the adaptive threshold is not updated (KISS-ICP min_motion_th)."""
    fixed_threshold_m: float | None = None
    """A fixed correspondence threshold (m) instead of the adaptive one."""
    source_voxel_factor: float = 1.5
    """Registration points are voxelised at this multiple of the voxel size (KISS-ICP: 1.5)."""
    coarse_voxel_factor: float | None = 4.0
    """A first, cheap ICP pass on points voxelised at this multiple of the voxel size brings
    the guess near the optimum (stereo ICP converges slowly along the street), so the fine
    pass needs few iterations; None: one pass only."""
    coarse_iterations: int = 60
    """Iteration cap of the coarse pass."""
    max_iterations: int = 8
    """Iteration cap of the fine pass (~1 us per point and iteration). KISS-ICP's own budget
    (500 iterations, 20 points per voxel, one pass) was no more accurate on KITTI 0009 with
    SGBM depth (drift 2.8 vs 2.7 %, ATE 0.32 vs 0.23 m) at ~6x the time (245 vs 39 ms)."""
    convergence: float = 1e-4
    """ICP stops when the update's norm falls below this."""
    threads: int = 1
    """Threads for KISS-ICP's registration (0 = all cores). One keeps the ~45 ms per KITTI
    frame predictable while the depth network and fusion compete for the cores."""
    bootstrap_forward_m: tuple[float, ...] = (0.0, 0.4, 0.8, 1.2, 1.6, 2.0, 2.5)
    """Camera-forward (z) motions tried as initial guesses on the first registration, when no
    velocity is known yet and no external guess is given: stereo point clouds of streets slide
    along the road, so ICP started at rest stays at rest; the hypothesis whose result has the
    most points near the map wins. Empty: start at rest only."""
    min_points: int = 200
    """Fewer registration points than this: the frame keeps the initial guess, marked invalid."""
    max_deviation_m: float = 2.0
    """ICP result farther than this from the initial guess (m) counts as diverged."""
    max_deviation_deg: float = 10.0
    """ICP result rotated more than this from the initial guess (deg) counts as diverged."""


def stereo_max_depth(calib: StereoCalib, disparity_sigma_px: float, max_sigma_m: float) -> float:
    """Depth where stereo noise reaches ``max_sigma_m``: z = sqrt(max_sigma * fx * b / sigma_d)."""
    if disparity_sigma_px <= 0 or max_sigma_m <= 0:
        raise ConfigError(
            f"disparity_sigma_px ({disparity_sigma_px}) and max_depth_sigma_m ({max_sigma_m}) "
            "must be > 0"
        )
    return math.sqrt(max_sigma_m * calib.fx * calib.baseline_m / disparity_sigma_px)


def _downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """KISS-ICP's voxel filter (one point per voxel); empty input stays empty."""
    if len(points) == 0:
        return points
    from kiss_icp.voxelization import voxel_down_sample

    return np.asarray(voxel_down_sample(points, voxel), dtype=np.float64).reshape(-1, 3)


class KissIcpOdometry:
    """PoseSource: KISS-ICP registration of each frame's back-projected depth.

    The KISS-ICP pipeline is created on the first frame, when the calibration (and with it the
    range and voxel size) is known.
    """

    name = "kiss"
    before_depth = False
    needs_depth = True

    def __init__(self, config: KissIcpConfig | None = None) -> None:
        self.config = config or KissIcpConfig()
        if self.config.stride < 1:
            raise ConfigError(f"kiss stride must be >= 1, got {self.config.stride}")
        self._kiss = None
        self._coarse = None
        self.max_depth_m: float | None = None
        self.voxel_size_m: float | None = None
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)  # prev_from_cur of the last frame (KISS-ICP convention)
        self._frames = 0
        self._registered = 0  # frames added to the map
        self.stats = new_stats()
        self.stats.update(points=0, diverged=0, too_few_points=0)

    # -- setup ----------------------------------------------------------------------------
    def _setup(self, calib: StereoCalib) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        c = self.config
        if c.max_depth_m is not None:
            max_depth = float(c.max_depth_m)
        else:
            max_depth = min(stereo_max_depth(calib, c.disparity_sigma_px, c.max_depth_sigma_m),
                            c.max_depth_cap_m)
        if max_depth <= c.min_depth_m:
            raise ConfigError(
                f"kiss max depth {max_depth:.2f} m must exceed min depth {c.min_depth_m} m"
            )
        voxel = c.voxel_size_m if c.voxel_size_m is not None else min(max(max_depth / 100, 0.1),
                                                                       0.5)
        kcfg = KISSConfig()
        kcfg.data.max_range = max_depth
        kcfg.data.min_range = c.min_depth_m
        kcfg.data.deskew = False
        kcfg.mapping.voxel_size = voxel
        kcfg.mapping.max_points_per_voxel = c.max_points_per_voxel
        kcfg.adaptive_threshold.initial_threshold = c.initial_threshold_m
        kcfg.adaptive_threshold.min_motion_th = c.min_motion_m
        kcfg.adaptive_threshold.fixed_threshold = c.fixed_threshold_m
        kcfg.registration.max_num_iterations = c.max_iterations
        kcfg.registration.convergence_criterion = c.convergence
        kcfg.registration.max_num_threads = c.threads
        self._kiss = KissICP(kcfg)
        if c.coarse_voxel_factor is not None:
            from kiss_icp.registration import Registration

            self._coarse = Registration(c.coarse_iterations, c.convergence, c.threads)
        self.max_depth_m, self.voxel_size_m = max_depth, voxel

    # -- protocol ---------------------------------------------------------------------------
    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev by constant velocity: the inverse of the last prev_from_cur."""
        return invert(self.last_delta)

    def predicted_world_from_cam(self) -> np.ndarray:
        """KISS-ICP's own initial guess for the next frame: last_pose @ last_delta."""
        return self.last_pose @ self.last_delta

    def points(self, frame: StereoFrame, depth: DepthFrame) -> np.ndarray:
        """Camera-frame points (N x 3 float64) this source registers for ``frame``."""
        if self._kiss is None:
            self._setup(frame.calib)
        pts, _ = backproject(depth.depth_m, frame.calib.K, valid=depth.valid,
                             max_depth=self.max_depth_m, min_depth=self.config.min_depth_m,
                             stride=self.config.stride)
        return np.ascontiguousarray(pts, dtype=np.float64)

    def update(self, frame: StereoFrame, depth: DepthFrame | None,
               initial_guess: np.ndarray | None = None) -> PoseEstimate:
        """Register ``depth`` of ``frame``; ``initial_guess`` (world_from_cam) overrides the
        constant-velocity guess. Returns world_from_cam of the left camera."""
        if depth is None:
            raise ValueError("KissIcpOdometry.update needs the frame's depth (needs_depth=True)")
        return self.register(self.points(frame, depth), initial_guess)

    def register(self, points_cam: np.ndarray, initial_guess: np.ndarray | None = None
                 ) -> PoseEstimate:
        """Register camera-frame points against the local map, starting from ``initial_guess``
        (world_from_cam; None: constant velocity). On too few points or divergence the guess
        is returned with ``valid=False`` and the map is left untouched."""
        if self._kiss is None:
            raise RuntimeError("register() before the first update(): the range is not set")
        kiss = self._kiss
        guess = (self.predicted_world_from_cam() if initial_guess is None
                 else np.asarray(initial_guess, dtype=np.float64).reshape(4, 4))
        self.stats["frames"] += 1
        first = self._frames == 0
        self._frames += 1
        pts = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        frame_down = _downsample(pts, self.voxel_size_m * 0.5)
        source = _downsample(frame_down, self.voxel_size_m * self.config.source_voxel_factor)
        self.stats["points"] += int(len(source))
        if len(source) < self.config.min_points:
            self.stats["too_few_points"] += 1
            return self._fail(guess)
        if first or kiss.local_map.empty():
            new_pose = guess
        else:
            sigma = kiss.adaptive_threshold.get_threshold()
            # One frame in the map: no velocity is known yet.
            if self._registered == 1 and initial_guess is None and self.config.bootstrap_forward_m:
                guess = self._bootstrap(frame_down, source, guess, sigma)
            new_pose = self._align(frame_down, source, guess, sigma)
            deviation = invert(guess) @ new_pose
            if (not np.all(np.isfinite(new_pose))
                    or translation_norm(deviation) > self.config.max_deviation_m
                    or math.degrees(rotation_angle(deviation)) > self.config.max_deviation_deg):
                self.stats["diverged"] += 1
                return self._fail(guess)
            kiss.adaptive_threshold.update_model_deviation(deviation)
        kiss.local_map.update(frame_down, new_pose)
        self._registered += 1
        self._advance(new_pose)
        return PoseEstimate(world_from_cam=new_pose.copy(), valid=True, source=self.name)

    def _align(self, frame_down: np.ndarray, source: np.ndarray, guess: np.ndarray,
               sigma: float) -> np.ndarray:
        """Coarse pass (when configured) then KISS-ICP's fine pass, from ``guess``."""
        kiss = self._kiss
        start = guess
        if self._coarse is not None:
            coarse = _downsample(frame_down, self.voxel_size_m * self.config.coarse_voxel_factor)
            start = np.asarray(self._coarse.align_points_to_map(
                points=coarse, voxel_map=kiss.local_map, initial_guess=guess,
                max_correspondance_distance=3.0 * sigma, kernel=sigma), dtype=np.float64)
        return np.asarray(kiss.registration.align_points_to_map(
            points=source, voxel_map=kiss.local_map, initial_guess=start,
            max_correspondance_distance=3.0 * sigma, kernel=sigma), dtype=np.float64)

    def _bootstrap(self, frame_down: np.ndarray, source: np.ndarray, guess: np.ndarray,
                   sigma: float) -> np.ndarray:
        """The best start among forward-motion hypotheses (see ``bootstrap_forward_m``)."""
        from scipy.spatial import cKDTree

        tree = cKDTree(self._kiss.local_map.point_cloud())
        radius = self.voxel_size_m
        best, best_score = guess, -1.0
        for dz in self.config.bootstrap_forward_m:
            start = guess @ make_pose(translation=[0.0, 0.0, dz])
            pose = self._align(frame_down, source, start, sigma)
            if not np.all(np.isfinite(pose)):
                continue
            dist, _ = tree.query(transform_points(pose, source), distance_upper_bound=radius)
            score = float(np.mean(dist < radius))
            if score > best_score:
                best, best_score = pose, score
        self.stats["bootstrap_inliers"] = best_score
        return best

    def _advance(self, pose: np.ndarray) -> None:
        self.last_delta = invert(self.last_pose) @ pose
        self.last_pose = pose.copy()
        if self._kiss is not None:
            # Keep KISS-ICP's own state coherent for anyone calling its register_frame.
            self._kiss.last_pose = self.last_pose.copy()
            self._kiss.last_delta = self.last_delta.copy()

    def _fail(self, guess: np.ndarray) -> PoseEstimate:
        self.stats["invalid"] += 1
        self._advance(guess)
        return PoseEstimate(world_from_cam=guess.copy(), valid=False, source=self.name)

    def reset(self) -> None:
        """Drop the map, the motion model and the counters; the next frame is the new origin."""
        self.__init__(self.config)
