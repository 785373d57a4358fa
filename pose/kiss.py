"""KISS-ICP odometry on back-projected stereo depth, made fit for stereo noise.

Each frame's DepthFrame is back-projected (valid pixels on a ``stride`` grid, inside a range
window) into camera-frame points (x right, y down, z forward) and registered against a local
map of the frames before it; the pose is world_from_cam with world = the first camera.

Stereo clouds are not LiDAR clouds. A disparity error of sigma_d pixels moves a point along
its viewing ray by sigma_z = z^2 sigma_d / (fx b): millimetres at 2 m, decimetres at 20 m, a
metre at 40 m on KITTI. Two parts of the ``kiss_icp`` package fail on such clouds, measured
on the synthetic street (exact depth plus 0.3 px of Gaussian disparity noise, 40 frames):

- Its registration is point-to-point with one isotropic kernel: nearest neighbours inside
  clouds that are thick along the rays hold the estimate near its start, and the forward
  motion along a street, which only a few surfaces facing the camera constrain, comes out
  13 % short (drift 13.6 %, with the package's voxel map, threshold and registration).
- Its voxel map keeps the first points that reach a voxel. For a surface ahead these are the
  farthest, noisiest observations, and where the range window cuts them they are biased
  towards the camera; better views as the camera approaches are dropped. Even with a
  point-to-plane registration against that map, exact frames against the noisy map drift
  3.4 %, the noisy frames against a noise-free map 0.4 %.

So ``registration="stereo"`` (the default) keeps what serves from ``kiss_icp`` (its voxel
filter for the registration points) and replaces the two parts by hand:

- :class:`StereoSurfelMap`: per voxel the information-weighted moments of every point that
  fell into it (each point weighs 1 / its stereo variance), so the nearest views dominate;
  the voxel's mean, normal and thickness come from them. A voxel is used once it was seen in
  two frames (a car driving along leaves single-frame voxels behind it), and a point enters
  the map only when it agrees with the surface already there (3 sigma) or falls where there
  is none (SGBM's streaks and moving objects do not).
- Point-to-plane Gauss-Newton where each residual is weighed by its own variance: the
  source point's stereo covariance (sigma_z along its ray, sigma_px laterally) projected on
  the surface normal, plus the surfel's own thickness, under a Cauchy kernel.

``registration="kiss"`` runs the package's own pipeline (``kiss_icp.kiss_icp.KissICP``, its
defaults except the range window, the voxel size and deskewing), for comparison.

The pair's disparity offset (``estimate_disparity_offset``): disparities short by a constant
(KITTI raw's, ~0.6-0.8 px) make every depth too long, the more so the farther, and the path
too long (3.5 % on KITTI 0009). Each frame 6-9 frames after the current first view is
fitted to that view's own surfels (on the map's shifted grids), motion and offset together,
both from their pixels away from disparity edges, where a matcher smears the near side over
the far one, more so in the farther view; each view's median pair offset goes into a Cauchy
mean; once two views put it over 0.3 px from the configured value it is applied:
the map moves with it (each voxel keeps its points' mean derivative by the offset), the
frames before it are registered again with it, and from then on the offset follows the
estimate. The pipeline takes it as it takes VO's (``depth.disparity_offset_px`` null).

Shared by both: the range window from the stereo uncertainty (points whose sigma_z exceeds
``max_depth_sigma_m`` are dropped: 39 m on KITTI), no motion compensation (deskewing models a
spinning LiDAR's sweep; a stereo pair exposes both images at once), a constant-velocity guess
of the next pose, and on the first registration, where no velocity is known yet, a search
over forward motions (a stereo street cloud slides along the road, so ICP started at rest
stays at rest).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import (
    axis_angle_from_rotation,
    backproject,
    invert,
    make_pose,
    orthonormalize,
    rotation_angle,
    rotation_from_axis_angle,
    translation_norm,
)
from tsmap.core.types import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.pose.base import new_stats

REGISTRATIONS = ("stereo", "kiss")
SOURCE_POINTS = ("first", "random")


@dataclass
class KissIcpConfig:
    """KISS-ICP on stereo depth: which points, which range, which map, how to register."""

    registration: str = "stereo"
    """``stereo``: the stereo-weighted point-to-plane registration against the surfel map (see
    the module docstring); ``kiss``: the ``kiss_icp`` package's own pipeline."""
    stride: int = 3
    """Pixel stride of the back-projection (3: a ninth of the pixels, ~35k points at
    1242x375, before voxelisation; the voxels are coarser than the stride anyway)."""
    min_depth_m: float = 1.0
    """Points closer than this are dropped (bonnet, stereo blind zone)."""
    max_depth_m: float | None = None
    """Farthest depth used (m); None derives it from the stereo uncertainty below."""
    disparity_sigma_px: float = 0.3
    """Disparity noise (px) of the depth: the range rule and every point's weight. Measured
    for SGBM against exact disparity: 0.28-0.32 px standard deviation of the errors below
    1 px on the synthetic street and room."""
    lateral_sigma_px: float = 0.5
    """Image-plane noise of a point (px), sigma_x = z * this / fx."""
    max_depth_sigma_m: float = 1.2
    """Largest depth noise sigma_z = z^2 sigma_d / (fx b) kept (m) for the derived range: 39 m
    on KITTI (fx 721.5 px, b 0.533 m). Shorter windows lose the structure that fixes the
    forward motion (measured with point-to-point ICP on the synthetic street: 8.6 % drift at
    20 m against 4.8 % at 39 m); the far, noisy points weigh little."""
    max_depth_cap_m: float = 80.0
    """Upper bound of the derived maximum depth (m), for very wide baselines."""
    disparity_offset_px: float = 0.0
    """Added to every disparity before back-projection (with ``estimate_disparity_offset``:
    where the estimate starts). A rectified pair whose disparities are short by a constant
    (KITTI raw 0009: 0.5-0.9 px by VO's and this estimate) makes every depth too long, more
    so far away, and the path too long; ``vo+kiss`` passes VO's estimate."""
    estimate_disparity_offset: bool = True
    """Estimate the pair's disparity offset from the depth itself and register, map and
    report the depth with it (see the module docstring). A wrong offset bends the scene: a
    surface seen from two places along a street comes out at two depths whose difference
    grows with its range, which no rigid motion explains. Registering against the map would
    not see it (the map bends with the same offset), so each frame is fitted to an earlier
    frame's own points 6-10 frames back with the offset as a seventh unknown
    (:meth:`KissIcpOdometry.estimate_offset`)."""
    disparity_offset_pair_sigma_px: float = 0.15
    """Scale (px) of the Cauchy kernel that combines the views' offsets (each the median of
    its pairs') into the running estimate: the spread of single pairs' offsets measured on
    SGBM depth of a synthetic street from the true motion (-0.27..+0.18 px, where their
    formal sigma is ~0.015 px: stereo errors come in patches). A view far outside it (a
    degenerate view, a moving object) hardly moves the estimate."""
    disparity_offset_gap: int = 10
    """Frames an earlier view serves as the first view of the pairs before the next replaces it."""
    disparity_offset_edge_px: float | None = 1.0
    """The offset is estimated from pixels away from disparity edges: a pixel whose 3 x 3
    neighbourhood spans more than this (px), and every pixel within
    ``disparity_offset_edge_margin_px`` of one, is left out (None: none is). A matcher
    smears the near side's disparity over the far side of an edge, and the farther view of a
    pair has more of that smear on each surface: on held-out street 90000000 (SGBM depth,
    true offset 0) the estimate read 0.17-0.19 px with those pixels and 0.06-0.07 px
    without; on KITTI 0009 it ends at 0.65-0.71 px over 6 draws, where it ended anywhere
    from 0.75 to 1.04 px."""
    disparity_offset_edge_margin_px: int = 3
    """Pixels around a disparity edge also left out of the offset estimate."""
    disparity_offset_min_gap: int = 6
    """Fewest frames between the two views of a pair."""
    disparity_offset_min_views: int = 2
    """First views whose pairs the estimate needs before it can be applied: the pairs of one
    view share its errors (on a synthetic street three pairs of one view put it at 0.3 px)."""
    disparity_offset_min_px: float = 0.3
    """The estimate is applied once it differs from ``disparity_offset_px`` by more than
    this, and followed from then on: on exactly rectified pairs (the synthetic streets, SGBM
    depth) it settles at 0.1-0.25 px, and applying that costs 0.3-0.7 points of drift."""
    disparity_offset_replay_px: float = 0.1
    """The first frames (four ``disparity_offset_min_gap`` of them) are registered again each
    time the applied offset has moved by more than this since they last were."""
    disparity_offset_max_px: float = 3.0
    """The estimate stays within this many px of ``disparity_offset_px``."""
    voxel_size_m: float | None = None
    """Map voxel size (m); None: 1 % of the maximum depth (KISS-ICP's rule) clamped to
    0.2..0.5 m (0.39 m on KITTI). A surfel needs a voxel wider than the depth noise of the
    surfaces it holds; below 0.2 m the room's surfels (sigma_z 0.1 m at 4 m) lose their
    normals."""
    source_voxel_factor: float = 1.0
    """Registration points: one per voxel of this multiple of the voxel size (KISS-ICP: 1.5;
    1.0 gives (1.5)^3 = 3.4x more points, which the per-point weights can use)."""
    source_points: str = "first"
    """Which point of a voxel of the frame is registered: "first", the first in pixel order
    (KISS-ICP's voxel filter); "random", one drawn at random. Which noisy points fall into a
    voxel depends on their noise, and the first in pixel order is the one farthest left: on
    exact disparity plus 0.3 px of Gaussian noise against a noise-free map, "first" turns the
    registration by up to +0.07 deg a frame, "random" by at most +0.035 (bench/kiss_kitti.py
    --bias-noise 0.3 --bias-exact-map, README). On SGBM depth "first" stays: "random" drifts
    1.04 +- 0.33 % over KITTI 0009's 12 draws, against 0.72 +- 0.17 % (the path 0.7 m short)."""
    surfel_support_voxels: int = 0
    """A surfel's plane (normal, offset, thickness) comes from the moments of its voxel and
    of the used voxels within this many voxels of it; its mean is its own voxel's, moved
    onto that plane. A voxel keeps the part of a surface's noisy points that fell inside it,
    whose mean is pulled off the surface towards the voxel's centre; on exact disparity plus
    0.3 px of Gaussian noise 1 voxel of support takes the registration's yaw bias on the
    streets from 0.037 to 0.025 deg a frame (RMS over their thirds). 0 stays: on SGBM depth
    1 pushes every frame 40-77 mm ahead on the streets (2.0-2.7 % drift) and KITTI 0009's
    offset estimate to 0.93 px (2.1 %)."""
    max_correspondence_voxels: float = 2.5
    """Largest distance (in voxels) from a registration point to its surfel's mean."""
    min_sigma_m: float = 0.02
    """Floor of every residual's sigma (m): the surfaces are not exactly flat."""
    robust_sigmas: float = 1.5
    """Scale of the Cauchy kernel on residuals in units of their own sigma. Measured on SGBM
    depth (bench/kiss_kitti.py): 2.5 -> 1.5 took the held-out streets from 0.62 / 0.81 /
    1.21 % drift to 0.62 / 0.55 / 0.79 % and KITTI 0009 from 3.7 to 3.2 % (edges and
    speckles of stereo depth are outliers the wider kernel lets pull)."""
    grids: int = 2
    """Surfel maps on voxel grids shifted by 1/grids of a voxel along every axis; each point
    gets a residual from each. One grid makes the drift depend on where the voxel borders
    fall (voxel 0.38 vs 0.40 m moved the synthetic streets' drift by up to 2 points)."""
    min_surfel_points: int = 3
    """Points a voxel needs before its surfel is used."""
    min_surfel_frames: int = 2
    """Frames a voxel must have been seen in before its surfel is used (from the third frame
    on): an object moving along leaves voxels seen once."""
    max_planarity: float = 0.3
    """A surfel is used when its smallest covariance eigenvalue is below this fraction of the
    middle one (flat enough to have a normal)."""
    map_gate_sigmas: float = 3.0
    """A point enters the map only if it lies within this many sigma of the surfel it falls
    on, or has none near it; 0: every point enters."""
    max_iterations: int = 15
    """Gauss-Newton iterations per registration."""
    convergence: float = 1e-5
    """Iterations stop when the update (m and rad) is smaller than this."""
    motion_prior_m: float | None = None
    """Standard deviation (m) of a Gaussian prior of each camera position around the
    constant-velocity guess; None: no prior. Measured with one grid: 0.01 m and 0.1 deg took
    the room from 61 % to 22 % drift but KITTI 0009 (offset given) from 0.8 % to 1.9 % (its
    speed changes), so it is off for ``kiss``; ``vo+kiss`` uses VO's uncertainty instead."""
    motion_prior_deg: float | None = None
    """Standard deviation (deg) of the rotation prior around the guess; None: no prior.
    Either prior works without the other (the other half then gets no information)."""
    bootstrap_forward_m: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)
    """Camera-forward (z) motions tried as starts of the first registration when no velocity
    is known and no guess is given; the one with the most residuals inside 2 sigma on
    surfaces facing the camera wins (then the most inside 2 sigma). Along a street the
    road and the walls fit every start about equally, and on noisy depth the start at rest
    often has the most inliers overall: with that rule the noisy street of the tests went
    77 % off at 0.2 px of noise (now 3 %). Empty: start at rest only. Without any the first
    step on the synthetic street came out 0.9 m short and the constant-velocity guess kept
    the error."""
    bootstrap_iterations: int = 60
    """Gauss-Newton iterations that continue the winning start (0: none). Along a street
    the forward motion converges slowly (steps of 1 cm per iteration after 15): the
    candidates stop wherever the cap leaves them and the first step's error stays in the
    map."""
    min_points: int = 200
    """Fewer registration points than this: the frame keeps the initial guess, marked invalid."""
    min_inlier_fraction: float = 0.2
    """Fewer registration points than this fraction with a surfel inside 2 sigma: invalid."""
    max_deviation_m: float = 2.0
    """ICP result farther than this from the initial guess (m) counts as diverged."""
    max_deviation_deg: float = 10.0
    """ICP result rotated more than this from the initial guess (deg) counts as diverged."""
    kiss_max_points_per_voxel: int = 20
    """``registration="kiss"``: KISS-ICP's points per map voxel (its default)."""
    kiss_max_iterations: int = 500
    """``registration="kiss"``: KISS-ICP's ICP iteration cap (its default)."""
    threads: int = 1
    """``registration="kiss"``: KISS-ICP's registration threads (0 = all cores). One keeps the
    time predictable while the depth network and fusion compete for the cores."""

    def check(self) -> None:
        """ConfigError naming the field when a value cannot work."""
        if self.registration not in REGISTRATIONS:
            raise ConfigError(f"KissIcpConfig.registration={self.registration!r}; expected one of "
                              f"{', '.join(REGISTRATIONS)}")
        for name in ("stride", "max_iterations", "min_points", "min_surfel_points",
                     "disparity_offset_gap", "disparity_offset_min_gap",
                     "disparity_offset_min_views",
                     "min_surfel_frames", "kiss_max_points_per_voxel", "kiss_max_iterations"):
            if getattr(self, name) < 1:
                raise ConfigError(f"KissIcpConfig.{name}={getattr(self, name)}; expected >= 1")
        if not 0 <= self.disparity_offset_min_px <= self.disparity_offset_max_px:
            raise ConfigError(f"KissIcpConfig.disparity_offset_min_px="
                              f"{self.disparity_offset_min_px} and disparity_offset_max_px="
                              f"{self.disparity_offset_max_px}; expected 0 <= min <= max")
        if self.source_points not in SOURCE_POINTS:
            raise ConfigError(f"KissIcpConfig.source_points={self.source_points!r}; expected one "
                              f"of {', '.join(SOURCE_POINTS)}")
        if self.surfel_support_voxels < 0:
            raise ConfigError(f"KissIcpConfig.surfel_support_voxels={self.surfel_support_voxels}"
                              "; expected >= 0")
        if self.bootstrap_iterations < 0:
            raise ConfigError(f"KissIcpConfig.bootstrap_iterations={self.bootstrap_iterations}; "
                              "expected >= 0")
        for name in ("disparity_sigma_px", "lateral_sigma_px", "max_depth_sigma_m",
                     "source_voxel_factor", "max_correspondence_voxels", "robust_sigmas",
                     "min_sigma_m", "disparity_offset_pair_sigma_px",
                     "disparity_offset_replay_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"KissIcpConfig.{name}={getattr(self, name)}; expected > 0")
        if self.disparity_offset_edge_margin_px < 0:
            raise ConfigError(f"KissIcpConfig.disparity_offset_edge_margin_px="
                              f"{self.disparity_offset_edge_margin_px}; expected >= 0")
        for name in ("voxel_size_m", "max_depth_m", "motion_prior_m", "motion_prior_deg",
                     "disparity_offset_edge_px"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ConfigError(f"KissIcpConfig.{name}={v}; expected > 0 or null")


def stereo_max_depth(calib: StereoCalib, disparity_sigma_px: float, max_sigma_m: float) -> float:
    """Depth where stereo noise reaches ``max_sigma_m``: z = sqrt(max_sigma * fx * b / sigma_d)."""
    if disparity_sigma_px <= 0 or max_sigma_m <= 0:
        raise ConfigError(
            f"disparity_sigma_px ({disparity_sigma_px}) and max_depth_sigma_m ({max_sigma_m}) "
            "must be > 0"
        )
    return math.sqrt(max_sigma_m * calib.fx * calib.baseline_m / disparity_sigma_px)


def disparity_edges(disparity: np.ndarray, valid: np.ndarray, jump_px: float,
                    margin_px: int) -> np.ndarray:
    """HxW bool: pixels whose 3 x 3 neighbourhood of valid disparities spans more than
    ``jump_px``, grown by ``margin_px``."""
    import cv2

    d = np.where(valid, disparity, 0.0).astype(np.float32)
    hi = cv2.dilate(d, np.ones((3, 3), np.uint8))
    lo = -cv2.dilate(np.where(valid, -d, -np.float32(1e6)), np.ones((3, 3), np.uint8))
    edge = ((hi - lo) > jump_px).astype(np.uint8)
    if margin_px:
        edge = cv2.dilate(edge, np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8))
    return edge.astype(bool)


def robust_mean(values, scale: float, iterations: int = 20) -> float:
    """The Cauchy M-estimate of a location (iteratively reweighted from the median): values
    many ``scale`` away from the bulk count little."""
    v = np.asarray(values, dtype=np.float64)
    m = float(np.median(v))
    for _ in range(iterations):
        w = 1.0 / (1.0 + ((v - m) / scale) ** 2)
        m_new = float(np.sum(w * v) / np.sum(w))
        if abs(m_new - m) < 1e-6:
            return m_new
        m = m_new
    return m


def _pack_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per integer voxel coordinate triple (each within +-2^20)."""
    c = cells.astype(np.int64) + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def _downsample(points: np.ndarray, voxel: float, how: str = "first") -> np.ndarray:
    """One point per voxel by KISS-ICP's voxel filter (the first it meets), the points in
    their order ("first") or shuffled ("random", the same shuffle for the same number of
    points, so that runs repeat); see ``KissIcpConfig.source_points``. Empty input stays
    empty."""
    if len(points) == 0:
        return points
    from kiss_icp.voxelization import voxel_down_sample

    if how == "random":
        points = points[np.random.default_rng(len(points)).permutation(len(points))]
    return np.asarray(voxel_down_sample(points, voxel), dtype=np.float64).reshape(-1, 3)


def _outer6(v: np.ndarray) -> np.ndarray:
    """Upper triangle (xx, yy, zz, xy, xz, yz) of v v^T for N x 3 vectors."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([x * x, y * y, z * z, x * y, x * z, y * z], axis=1)


def _full3(a: np.ndarray) -> np.ndarray:
    """N x 3 x 3 symmetric matrices from their N x 6 upper triangles."""
    m = np.empty((len(a), 3, 3))
    m[:, 0, 0], m[:, 1, 1], m[:, 2, 2] = a[:, 0], a[:, 1], a[:, 2]
    m[:, 0, 1] = m[:, 1, 0] = a[:, 3]
    m[:, 0, 2] = m[:, 2, 0] = a[:, 4]
    m[:, 1, 2] = m[:, 2, 1] = a[:, 5]
    return m


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class _View(NamedTuple):
    """The first view of the offset pairs: an earlier frame's own points."""

    points: np.ndarray
    """Camera-frame points, the range window's far margin cut off."""
    offset: float
    """The disparity offset they are at."""
    world_from_cam: np.ndarray
    frame: int
    """Its number among the committed frames."""


@dataclass
class Surfels:
    """The usable surfels of a :class:`StereoSurfelMap`, with a k-d tree of their means."""

    mean: np.ndarray
    """M x 3 weighted means (world)."""
    normal: np.ndarray
    """M x 3 unit normals (eigenvector of the smallest covariance eigenvalue)."""
    variance: np.ndarray
    """M variances along the normal (m^2): the surfel's thickness plus its mean's noise."""
    mean_grad: np.ndarray | None = None
    """M x 3 derivatives of the means by the disparity offset (m / px), where the map holds
    them (see :meth:`StereoSurfelMap.add`)."""
    tree: object = field(repr=False, default=None)
    """scipy cKDTree over ``mean``."""

    def __len__(self) -> int:
        return len(self.mean)


class StereoSurfelMap:
    """Voxel map of information-weighted point moments (see the module docstring).

    Each voxel accumulates, over every point that fell into it, the weight sum, the weighted
    first and second moments of the positions and the weighted sum of the points' own noise
    covariances, the point count and the number of frames that reached it; and the weighted
    sum of each point's derivative by the disparity offset, so that the map can follow a new
    estimate of it (:meth:`shift`).
    """

    def __init__(self, voxel_size_m: float, offset: float = 0.0) -> None:
        if not voxel_size_m > 0:
            raise ConfigError(f"surfel map voxel size must be > 0, got {voxel_size_m}")
        self.voxel = float(voxel_size_m)
        self.offset = float(offset)
        self.keys = np.zeros(0, np.int64)  # sorted
        self.w = np.zeros(0)
        self.m1 = np.zeros((0, 3))
        self.m2 = np.zeros((0, 6))
        self.noise = np.zeros((0, 6))
        self.count = np.zeros(0)
        self.frames = np.zeros(0)
        self.mg = np.zeros((0, 3))

    _FIELDS = ("w", "m1", "m2", "noise", "count", "frames", "mg")

    def __len__(self) -> int:
        return len(self.keys)

    def _keys(self, points: np.ndarray) -> np.ndarray:
        return _pack_keys(np.floor((points + self.offset) / self.voxel))

    def add(self, points: np.ndarray, weights: np.ndarray, noise6: np.ndarray,
            grad: np.ndarray | None = None) -> None:
        """Accumulate world points with their weights, noise covariances (N x 6) and
        derivatives by the disparity offset (N x 3, m / px; None: zero)."""
        if len(points) == 0:
            return
        k = self._keys(points)
        uk, inv = np.unique(k, return_inverse=True)
        n = len(uk)

        def acc(values: np.ndarray) -> np.ndarray:
            if values.ndim == 1:
                return np.bincount(inv, weights=values, minlength=n)
            return np.stack([np.bincount(inv, weights=values[:, j], minlength=n)
                             for j in range(values.shape[1])], axis=1)

        w = weights
        parts = (acc(w), acc(w[:, None] * points), acc(w[:, None] * _outer6(points)),
                 acc(w[:, None] * noise6), np.bincount(inv, minlength=n).astype(np.float64),
                 np.ones(n), np.zeros((n, 3)) if grad is None else acc(w[:, None] * grad))
        pos = np.searchsorted(self.keys, uk)
        hit = np.zeros(n, dtype=bool)
        inside = pos < len(self.keys)
        hit[inside] = self.keys[pos[inside]] == uk[inside]
        names = self._FIELDS
        at = pos[hit]
        for name, part in zip(names, parts, strict=True):
            getattr(self, name)[at] += part[hit]
        if (~hit).any():
            keys = np.concatenate([self.keys, uk[~hit]])
            order = np.argsort(keys, kind="stable")
            self.keys = keys[order]
            for name, part in zip(names, parts, strict=True):
                setattr(self, name, np.concatenate([getattr(self, name), part[~hit]])[order])

    def remove_far(self, origin: np.ndarray, radius: float) -> None:
        """Drop voxels whose mean is farther than ``radius`` from ``origin`` (KISS-ICP keeps
        its local map the same way)."""
        if len(self.keys) == 0:
            return
        mean = self.m1 / self.w[:, None]
        keep = np.linalg.norm(mean - np.asarray(origin)[None, :3], axis=1) <= radius
        for name in ("keys", *self._FIELDS):
            setattr(self, name, getattr(self, name)[keep])

    def shift(self, delta_px: float) -> None:
        """Move every voxel as its points move when the disparity offset grows by
        ``delta_px``: its mean by its mean derivative times ``delta_px``, its spread kept."""
        if len(self.keys) == 0 or not delta_px:
            return
        mean = self.m1 / self.w[:, None]
        step = self.mg / self.w[:, None] * delta_px
        moved = mean + step
        self.m2 += self.w[:, None] * (_outer6(moved) - _outer6(mean))
        self.m1 += self.w[:, None] * step

    def _support(self, use: np.ndarray, radius: int) -> np.ndarray:
        """Per used voxel the sums of (w, m1, m2, noise, count, mg) over the used voxels
        within ``radius`` voxels of it (N x 20)."""
        keys = self.keys[use]
        moments = np.concatenate([self.w[use, None], self.m1[use], self.m2[use],
                                  self.noise[use], self.count[use, None], self.mg[use]], axis=1)
        total = np.zeros_like(moments)
        steps = range(-radius, radius + 1)
        for dx in steps:
            for dy in steps:
                for dz in steps:
                    near = keys + ((dx << 42) + (dy << 21) + dz)  # _pack_keys' layout
                    pos = np.minimum(np.searchsorted(keys, near), len(keys) - 1)
                    hit = keys[pos] == near
                    total[hit] += moments[pos[hit]]
        return total

    def surfels(self, min_points: int, min_frames: int, max_planarity: float,
                support_voxels: int = 0) -> Surfels:
        """The voxels with enough points and frames that are flat enough to have a normal;
        ``support_voxels``: see ``KissIcpConfig.surfel_support_voxels``."""
        from scipy.spatial import cKDTree

        use = (self.count >= min_points) & (self.frames >= min_frames)
        w, m1, m2, noise6, count, mg = (self.w[use], self.m1[use], self.m2[use],
                                        self.noise[use], self.count[use], self.mg[use])
        own = None
        if support_voxels and use.any():
            own = m1 / w[:, None]
            s = self._support(use, support_voxels)
            w, m1, m2, noise6, count, mg = (s[:, 0], s[:, 1:4], s[:, 4:10], s[:, 10:16],
                                            s[:, 16], s[:, 17:20])
        mean = m1 / w[:, None]
        cov = _full3(m2 / w[:, None] - _outer6(mean))
        evals, evecs = np.linalg.eigh(cov)
        flat = evals[:, 0] < max_planarity * evals[:, 1]
        normal = evecs[flat, :, 0]
        # The mean's own noise along the normal: the points' mean noise / their count.
        noise = _full3(noise6[flat] / w[flat, None])
        mean_var = np.einsum("ni,nij,nj->n", normal, noise, normal) / count[flat]
        variance = np.maximum(evals[flat, 0], 0.0) + mean_var
        mean = mean[flat]
        if own is not None:
            # The voxel's own place on the supporting plane: residuals and pairing stay local.
            own = own[flat]
            mean = own - normal * np.einsum("ni,ni->n", normal, own - mean)[:, None]
        mean_grad = mg[flat] / w[flat, None]
        return Surfels(mean=mean, normal=normal, variance=variance, mean_grad=mean_grad,
                       tree=cKDTree(mean) if len(mean) else None)


@dataclass
class Registration:
    """The outcome of one stereo registration (see :meth:`KissIcpOdometry.align`)."""

    world_from_cam: np.ndarray
    """The registered pose."""
    inliers: int
    """Registration points with a surfel whose residual is inside 2 sigma."""
    points: int
    """Registration points used."""
    information: np.ndarray
    """6 x 6 Gauss-Newton information of the map residuals in the final iteration, over the
    left perturbation (translation, rotation) of world_from_cam (excluding any prior)."""
    iterations: int
    forward_inliers: int = 0
    """Inliers whose surfel faces along the camera's viewing axis (normal within 60 deg of
    it): the residuals that observe forward motion, which a street's road and walls do not."""


class KissIcpOdometry:
    """PoseSource: KISS-ICP registration of each frame's back-projected depth.

    The map and the range are set up on the first frame, when the calibration is known.
    """

    name = "kiss"
    before_depth = False
    needs_depth = True

    def __init__(self, config: KissIcpConfig | None = None) -> None:
        self.config = config or KissIcpConfig()
        self.config.check()
        self.disparity_offset_px = float(self.config.disparity_offset_px)
        """The offset this source registers with: the configured one, the one ``vo+kiss``
        gives, or the running estimate; the pipeline adds it to the depth when
        ``depth.disparity_offset_px`` is null."""
        self._points_offset = self.disparity_offset_px  # the offset of the last points()
        self._previous_view: _View | None = None
        # The first frames' points and offsets, and where the first began (None: no longer
        # held), and the offset they were last registered again with.
        self._replay_frames: list[tuple[np.ndarray, float, int | None]] | None = []
        self._frame_index: int | None = None  # the frame update() registers (None: register())
        self._revised: dict[int, np.ndarray] = {}  # see take_revised_poses
        self._replay_start = np.eye(4)
        self._replay_offset: float | None = None
        self._replaying = False
        self.offset_estimate: float | None = None  # the running estimate, applied or not
        self._continued_views: list[float] = []  # see continue_with_offset
        self._view_pairs: dict[int, list[float]] = {}  # first view's frame -> its pairs' offsets
        self._view_medians: dict[int, float] = {}
        self._offset_applied = False
        self._calib: StereoCalib | None = None
        self._kiss = None
        self.maps: list[StereoSurfelMap] = []
        self.max_depth_m: float | None = None
        self.voxel_size_m: float | None = None
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)  # prev_from_cur of the last frame (KISS-ICP convention)
        self.last_registration: Registration | None = None
        self._committed = 0  # frames added to the map
        self._surfels: list[Surfels] = []
        self.stats = new_stats()
        self.stats.update(points=0, diverged=0, too_few_points=0, too_few_inliers=0,
                          map_rejected_points=0)

    # -- setup ----------------------------------------------------------------------------
    def _setup(self, calib: StereoCalib) -> None:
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
        voxel = (c.voxel_size_m if c.voxel_size_m is not None
                 else min(max(max_depth / 100.0, 0.2), 0.5))
        self.max_depth_m, self.voxel_size_m, self._calib = max_depth, voxel, calib
        if c.registration == "kiss":
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP

            kcfg = KISSConfig()
            kcfg.data.max_range = max_depth
            kcfg.data.min_range = c.min_depth_m
            kcfg.data.deskew = False
            kcfg.mapping.voxel_size = voxel
            kcfg.mapping.max_points_per_voxel = c.kiss_max_points_per_voxel
            kcfg.registration.max_num_iterations = c.kiss_max_iterations
            kcfg.registration.max_num_threads = c.threads
            self._kiss = KissICP(kcfg)
        else:
            self.maps = self._new_maps()

    def _new_maps(self) -> list[StereoSurfelMap]:
        voxel, grids = self.voxel_size_m, self.config.grids
        return [StereoSurfelMap(voxel, voxel * k / grids) for k in range(grids)]

    # -- protocol ---------------------------------------------------------------------------
    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev by constant velocity: the inverse of the last prev_from_cur."""
        return invert(self.last_delta)

    def predicted_world_from_cam(self) -> np.ndarray:
        """The constant-velocity guess for the next frame: last_pose @ last_delta."""
        return self.last_pose @ self.last_delta

    def points(self, frame: StereoFrame, depth: DepthFrame, *,
               away_from_edges: bool = False) -> np.ndarray:
        """Camera-frame points (N x 3 float64) this source registers for ``frame``;
        ``away_from_edges``: only those the offset is estimated from (see
        ``disparity_offset_edge_px``)."""
        z, valid = self._range_input(frame, depth)
        if away_from_edges:
            valid = valid & ~self._edges(depth)
        return self._backproject(frame, z, valid)

    def _range_input(self, frame: StereoFrame, depth: DepthFrame
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The depth at the offset this source registers with, and the pixels it may use."""
        if self._calib is None:
            self._setup(frame.calib)
        z = depth.depth_m
        valid = depth.valid
        applied = float(depth.disparity_offset_px or 0.0)
        if self._estimating():
            target = self.disparity_offset_px
        else:
            # Depth the pipeline corrected already (DepthFrame.disparity_offset_px) is kept.
            target = applied if applied else self.disparity_offset_px
        if target != applied:
            fb = frame.calib.fx * frame.calib.baseline_m
            d = (np.where(depth.valid, depth.disparity, 0.0).astype(np.float64)
                 + (target - applied))
            valid = depth.valid & (d > 0)
            z = np.where(valid, fb / np.maximum(d, 1e-6), 0.0)
        self._points_offset = target
        if depth.partial_search_columns:
            # A match cut short by the image border is biased far; ICP would follow it (6-frame
            # synthetic street: ATE 0.18 m with those columns, 0.05 m without).
            valid = valid.copy()
            valid[:, :depth.partial_search_columns] = False
        return z, valid

    def _edges(self, depth: DepthFrame) -> np.ndarray:
        """The pixels left out of the offset estimate (``disparity_offset_edge_px``)."""
        c = self.config
        if c.disparity_offset_edge_px is None:
            return np.zeros_like(depth.valid)
        return disparity_edges(depth.disparity, depth.valid, c.disparity_offset_edge_px,
                               c.disparity_offset_edge_margin_px)

    def _backproject(self, frame: StereoFrame, z: np.ndarray, valid: np.ndarray,
                     wide: bool = False) -> np.ndarray:
        """Points of the valid pixels inside the range window (``wide``: out to the depth
        the window's far end reaches with ``disparity_offset_max_px`` less disparity)."""
        c = self.config
        max_depth = self.max_depth_m
        if wide:
            fb = frame.calib.fx * frame.calib.baseline_m
            far_d = fb / max_depth
            max_depth = fb / max(far_d - c.disparity_offset_max_px, 0.25 * far_d)
        pts, _ = backproject(z, frame.calib.K, valid=valid, max_depth=max_depth,
                             min_depth=c.min_depth_m, stride=c.stride)
        return np.ascontiguousarray(pts, dtype=np.float64)

    def _window(self, pts: np.ndarray) -> np.ndarray:
        """The points inside the range window."""
        z = pts[:, 2]
        return pts[(z > self.config.min_depth_m) & (z <= self.max_depth_m)]

    def _windowed(self, held: np.ndarray, held_opts: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Both point sets inside the range window; the second is the first when it was."""
        pts = self._window(held)
        return pts, (pts if held_opts is held else self._window(held_opts))

    def update(self, frame: StereoFrame, depth: DepthFrame | None,
               initial_guess: np.ndarray | None = None) -> PoseEstimate:
        """Register ``depth`` of ``frame``; ``initial_guess`` (world_from_cam) overrides the
        constant-velocity guess. Returns world_from_cam of the left camera."""
        if depth is None:
            raise ValueError("KissIcpOdometry.update needs the frame's depth (needs_depth=True)")
        # One range input for both point sets; the offset's only differs where edges are cut.
        z, valid = self._range_input(frame, depth)
        # While the offset is estimated the points reach past the range window (register()
        # applies it): a frame's points are rescaled when the offset moves, and those the
        # window cut at the old offset would be missing at the new one.
        wide = self._estimating()
        offset_points = None
        if wide and self.config.disparity_offset_edge_px is not None:
            offset_points = self._backproject(frame, z, valid & ~self._edges(depth), wide)
        self._frame_index = int(frame.index)
        try:
            return self.register(self._backproject(frame, z, valid, wide), initial_guess,
                                 offset_points)
        finally:
            self._frame_index = None

    def register(self, points_cam: np.ndarray, initial_guess: np.ndarray | None = None,
                 offset_points: np.ndarray | None = None) -> PoseEstimate:
        """Register camera-frame points against the local map, starting from ``initial_guess``
        (world_from_cam; None: constant velocity), and add them to the map. On too few points,
        too few inliers or divergence the guess is returned with ``valid=False`` and the map
        is left untouched. ``offset_points``: the frame's points the disparity offset is
        estimated from (None: ``points_cam``). Points outside the range window are not
        registered, mapped or fitted; they are held with the frame, to be rescaled when the
        offset moves."""
        if self._calib is None:
            raise RuntimeError("register() before the first update(): the range is not set")
        if self.config.registration == "kiss":
            return self._register_kiss(points_cam, initial_guess)
        guess = (self.predicted_world_from_cam() if initial_guess is None
                 else np.asarray(initial_guess, dtype=np.float64).reshape(4, 4))
        # held: the points as given, kept to be rescaled when the offset moves; the range
        # window is applied to what is registered, mapped and fitted.
        held = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        held_opts = (held if offset_points is None
                     else np.ascontiguousarray(offset_points, dtype=np.float64).reshape(-1, 3))
        pts, opts = self._windowed(held, held_opts)
        if self._committed == 0:
            self.stats["frames"] += 1
            if len(_downsample(pts, self.voxel_size_m)) < self.config.min_points:
                self.stats["too_few_points"] += 1
                return self._fail(guess)
            self.commit(pts, guess)
            self._remember_view(opts)
            self._keep_for_replay(held)
            return PoseEstimate(world_from_cam=guess.copy(), valid=True, source=self.name)
        bootstrap = (self._committed == 1 and initial_guess is None
                     and bool(self.config.bootstrap_forward_m))
        reg = self.align(pts, guess, bootstrap=bootstrap)
        valid = self.check(reg, guess)
        if not valid:
            return self._fail(guess)
        view = self._previous_view
        if (self._estimating() and view is not None
                and self._committed - view.frame >= self.config.disparity_offset_min_gap):
            delta = self._follow_offset(opts, invert(view.world_from_cam) @ reg.world_from_cam)
            if delta:
                same = held_opts is held
                held = self._rescaled(held, delta)
                held_opts = held if same else self._rescaled(held_opts, delta)
                pts, opts = self._windowed(held, held_opts)
            if (self._offset_applied and self._replay_frames
                    and (self._replay_offset is None or abs(self.disparity_offset_px
                                                            - self._replay_offset)
                         > self.config.disparity_offset_replay_px)):
                return self._replay(held)
        self.commit(pts, reg.world_from_cam)
        self._remember_view(opts)
        self._keep_for_replay(held)
        return PoseEstimate(world_from_cam=reg.world_from_cam.copy(), valid=True,
                            source=self.name)

    def reset(self) -> None:
        """Drop the map, the motion model and the counters; the next frame is the new origin."""
        self.__init__(self.config)

    def continue_with_offset(self, offset_px: float) -> None:
        """Start from an offset applied before (a resumed run): registered with from the
        first frame, followed by the estimate from the first pair on."""
        if not self._estimating():
            return
        self.disparity_offset_px = self._points_offset = float(offset_px)
        self._replay_offset = float(offset_px)
        self._offset_applied = True
        # It counts as the two views that had it applied, so that one new pair, which can be
        # 0.6 px off (seen after a resume on KITTI 0009), does not move it alone.
        self._continued_views = [float(offset_px)] * self.config.disparity_offset_min_views

    def take_revised_poses(self) -> dict[int, np.ndarray]:
        """{frame index: world_from_cam} of earlier frames registered again since the last
        call (the first frames, once the estimated offset is applied), and forget them. Only
        frames given to :meth:`update` have an index; a caller that keeps poses (the
        pipeline: its records, the depths waiting to be fused) replaces theirs with these."""
        revised, self._revised = self._revised, {}
        return revised

    # -- the pair's disparity offset ---------------------------------------------------------
    @property
    def offset_pending(self) -> bool:
        """True while the offset estimate may still be applied to the first frames (it is
        estimated, not applied yet, and those frames are still held for registering again):
        depth corrected with today's offset would miss it (the pipeline holds it back)."""
        return (self._estimating() and not self._offset_applied
                and self._replay_frames is not None)

    def _estimates_offset(self) -> bool:
        return self.config.estimate_disparity_offset and self.config.registration == "stereo"

    def _estimating(self) -> bool:
        return self._estimates_offset() and not self._replaying

    def _keep_for_replay(self, pts: np.ndarray) -> None:
        """Hold the first frames (four pair gaps of them) to register them again when the
        applied offset changes."""
        if not self._estimating() or self._replay_frames is None:
            return
        if not self._replay_frames:
            self._replay_start = self.last_pose.copy()
        if len(self._replay_frames) >= 4 * self.config.disparity_offset_min_gap:
            self._replay_frames = None  # the first frames stay as they were registered
            return
        self._replay_frames.append((pts, self._points_offset, self._frame_index))

    def _replay(self, points_cam: np.ndarray) -> PoseEstimate:
        """Register the held frames and then this one again from where the first began, with
        the offset now applied: the motion of those frames, measured with depths that were
        too long or too short, would otherwise stay in every later pose. This frame's pose is
        the first of the new chain; the held frames' new poses wait for
        :meth:`take_revised_poses` (the estimates already returned are not changed)."""
        frames = self._replay_frames
        kept = (self.stats, self._previous_view)
        current = self._frame_index
        revised = {}
        self.stats = new_stats()
        self.stats.update(kept[0])
        self.maps, self._surfels, self._committed = self._new_maps(), [], 0
        self.last_pose, self.last_delta = self._replay_start.copy(), np.eye(4)
        self._replaying = True
        try:
            for pts, offset, index in frames:
                self._frame_index = index
                again = self.register(self._rescaled(pts, self._points_offset - offset))
                if again.valid and index is not None:
                    revised[index] = again.world_from_cam.copy()
            estimate = self.register(points_cam)
        finally:
            self._replaying = False
            self._frame_index = current
            self.stats, self._previous_view = kept
        self._revised.update(revised)
        self.stats["revised_poses"] = self.stats.get("revised_poses", 0) + len(revised)
        self._replay_offset = self._points_offset
        self.stats["replays"] = self.stats.get("replays", 0) + 1
        self.stats["replayed_frames"] = self.stats.get("replayed_frames", 0) + len(frames)
        if estimate.valid:
            self._keep_for_replay(np.ascontiguousarray(points_cam, dtype=np.float64))
        return estimate

    def _offset_gradient(self, pts: np.ndarray) -> np.ndarray:
        """d point / d offset for camera-frame points: z = fx b / d moves by -z^2 / (fx b)
        per px, along the point's ray."""
        fb = self._calib.fx * self._calib.baseline_m
        return -pts * (pts[:, 2:3] / fb)

    def _rescaled(self, pts: np.ndarray, delta_px: float) -> np.ndarray:
        """Camera-frame points as they come out with ``delta_px`` more disparity offset."""
        if not delta_px:
            return pts
        fb = self._calib.fx * self._calib.baseline_m
        d = fb / np.maximum(pts[:, 2], 1e-9) + delta_px
        keep = d > 1e-6
        return pts[keep] * ((fb / d[keep]) / pts[keep, 2])[:, None]

    def _remember_view(self, pts: np.ndarray) -> None:
        """Make the frame just committed the first view of the next pairs, once the current
        one has served ``disparity_offset_gap`` frames."""
        if not self._estimating():
            return
        view = self._previous_view
        if view is not None and self._committed - 1 - view.frame < self.config.disparity_offset_gap:
            return
        c, calib = self.config, self._calib
        # The range window cuts the noisy far points unevenly: near the cut only those that
        # noise brought nearer remain, which a larger offset would explain. The view keeps
        # the surfaces 3 sigma_z inside it (35 m on KITTI).
        margin = 3.0 * self.max_depth_m ** 2 * c.disparity_sigma_px / (calib.fx * calib.baseline_m)
        pts = pts[pts[:, 2] <= self.max_depth_m - margin]
        self._previous_view = _View(pts, self._points_offset, self.last_pose.copy(),
                                    self._committed - 1)

    def _view_surfels(self, offset: float) -> list[Surfels]:
        """The held view's own surfels (its camera frame) with its depths at ``offset``, one
        set per grid of ``grids``, shifted as the map's are: on one grid a pair's offset
        depended on where the voxel borders fell (the same pair fitted from 0.4, 0.8 and
        1.2 px ended up to 0.4 px apart on KITTI 0009)."""
        view = self._previous_view
        pts = self._rescaled(view.points, offset - view.offset)
        weights, noise6, _, _ = self._point_statistics(pts, np.eye(3))
        grad = self._offset_gradient(pts)
        c = self.config
        out = []
        for grid in self._new_maps():
            grid.add(pts, weights, noise6, grad)
            out.append(grid.surfels(c.min_surfel_points, 1, c.max_planarity,
                                    c.surfel_support_voxels))
        return out

    def estimate_offset(self, points_cam: np.ndarray, prev_from_cur: np.ndarray
                        ) -> tuple[float, float, np.ndarray] | None:
        """The disparity offset that best fits this frame's points to the held earlier view.

        Both views' depths are taken with one common offset and fitted together with their
        relative motion: Gauss-Newton over 7 unknowns from ``prev_from_cur`` (earlier view
        from this frame), point-to-plane against the earlier view's own surfels, which move
        with the offset by their points' mean derivative, each residual under the stereo
        variance and the Cauchy kernel of the registration. The surfels are rebuilt at the
        new offset and the fit repeated while it moves by more than 0.02 px (their normals
        and voxels are those of the offset they were built at). Returns (offset px, its
        information 1/px^2 with the motion marginalised, the refined prev_from_cur), or None
        when too few points pair up or the fit runs off (beyond ``disparity_offset_max_px``,
        a px from where a pass began, or moving the pair's motion by over 10 % + 0.1 m).
        """
        c = self.config
        source = _downsample(np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3),
                             self.voxel_size_m * c.source_voxel_factor, c.source_points)
        if len(source) < c.min_points:
            return None
        base = self._points_offset
        offset = base
        T = np.asarray(prev_from_cur, dtype=np.float64).copy()
        for _ in range(3):
            start = offset
            surf = self._view_surfels(start)
            if any(x.tree is None or len(x) < c.min_points // 4 for x in surf):
                return None
            found = self._fit_pair(source, base, surf, start, T)
            if found is None:
                return None
            offset, H, T = found
            if abs(offset - base) > 1.0:
                return None  # a px away from where the fit began: a fit that runs off
            if abs(offset - start) < 0.02:
                break
        c0 = np.asarray(prev_from_cur, dtype=np.float64)[:3, 3]
        if (abs(offset - c.disparity_offset_px) > c.disparity_offset_max_px
                or np.linalg.norm(T[:3, 3] - c0) > 0.1 * np.linalg.norm(c0) + 0.1):
            return None  # a fit that ran off: the view holds too little to fix the offset
        Hxx, Hxd = H[:6, :6], H[:6, 6]
        try:
            information = float(H[6, 6] - Hxd @ np.linalg.solve(Hxx + 1e-9 * np.eye(6), Hxd))
        except np.linalg.LinAlgError:
            return None
        return offset, max(information, 0.0), T

    def _fit_pair(self, source: np.ndarray, base: float, surfs: list[Surfels],
                  surf_offset: float, T: np.ndarray
                  ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """One Gauss-Newton fit of (prev_from_cur, offset); ``source`` holds this frame's
        points at offset ``base``, ``surfs`` the earlier view's surfels (one set per grid) at
        ``surf_offset``. Returns (offset, the 7 x 7 information, prev_from_cur)."""
        from scipy.spatial import cKDTree

        c = self.config
        offset = surf_offset
        T = T.copy()
        trees = [(surf.tree, surf_offset) for surf in surfs]
        share = 1.0 / len(surfs)  # every grid gives each point one residual
        H = np.zeros((7, 7))
        for _ in range(c.max_iterations):
            pts = self._rescaled(source, offset - base)
            grad = self._offset_gradient(pts)
            along_per_m, lateral = self._noise(pts)
            R, t = T[:3, :3], T[:3, 3]
            world = pts @ R.T + t
            ray = pts @ R.T
            H, g = np.zeros((7, 7)), np.zeros(7)
            for k, surf in enumerate(surfs):
                mean = surf.mean + surf.mean_grad * (offset - surf_offset)
                tree, tree_offset = trees[k]
                if abs(offset - tree_offset) > 0.05:
                    tree = cKDTree(mean)
                    trees[k] = (tree, offset)
                moved = Surfels(mean=mean, normal=surf.normal, variance=surf.variance, tree=tree)
                ok, j, n, r, var = self._residuals(moved, world, ray, along_per_m, lateral)
                if len(ok) < c.min_points // 4:
                    return None
                z = r / np.sqrt(var)
                w = share / (var * (1.0 + (z / c.robust_sigmas) ** 2))
                dr = (np.einsum("ni,ni->n", n, grad[ok] @ R.T)
                      - np.einsum("ni,ni->n", n, surf.mean_grad[j]))
                J = np.concatenate([n, np.cross(world[ok], n), dr[:, None]], axis=1)
                Jw = J * w[:, None]
                H += Jw.T @ J
                g += Jw.T @ r
            try:
                step = -np.linalg.solve(H + 1e-9 * np.eye(7), g)
            except np.linalg.LinAlgError:
                return None
            T = make_pose(rotation_from_axis_angle(step[3:6]), step[:3]) @ T
            T[:3, :3] = orthonormalize(T[:3, :3])
            offset += float(step[6])
            if abs(offset - surf_offset) > 0.5:
                # The surfels move by their linearised derivative: far from where they were
                # built, end the pass and let them be rebuilt here.
                break
            if np.linalg.norm(step) < c.convergence:
                break
        return offset, H, T

    def _follow_offset(self, offset_pts: np.ndarray, prev_from_cur: np.ndarray) -> float:
        """Fold this pair's offset (fitted on ``offset_pts``) into the running estimate; when
        the estimate moves, move the map with it. Returns how far the applied offset moved
        (px; the frame's points are to be rescaled by it)."""
        c = self.config
        found = self.estimate_offset(offset_pts, prev_from_cur)
        if found is None:
            return 0.0
        offset = found[0]
        view = self._previous_view.frame
        # One value per first view (the median of its pairs): its pairs share its errors.
        pairs = self._view_pairs.setdefault(view, [])
        pairs.append(offset)
        self._view_medians[view] = float(np.median(pairs))
        views = self._view_medians
        per_view = [*views.values(), *self._continued_views]
        new = float(np.clip(robust_mean(per_view, c.disparity_offset_pair_sigma_px),
                            c.disparity_offset_px - c.disparity_offset_max_px,
                            c.disparity_offset_px + c.disparity_offset_max_px))
        self.offset_estimate = new
        self.stats["disparity_offset_estimate_px"] = new
        if not self._offset_applied:
            if (len(views) < c.disparity_offset_min_views
                    or abs(new - c.disparity_offset_px) <= c.disparity_offset_min_px):
                return 0.0
            self._offset_applied = True
        delta = new - self._points_offset
        self.disparity_offset_px = new
        if delta:
            for grid in self.maps:
                grid.shift(delta)
            self._points_offset = new
        return delta

    # -- the stereo registration -------------------------------------------------------------
    def _point_statistics(self, pts: np.ndarray, R: np.ndarray):
        """Per camera-frame point its map weight (1 / its stereo variance), its noise
        covariance (N x 6) in the axes that ``R`` rotates into, and :meth:`_noise`'s two
        sigmas it comes from."""
        along_per_m, lateral = self._noise(pts)
        noise6 = _outer6(pts @ R.T) * (along_per_m ** 2)[:, None]
        noise6[:, :3] += (lateral ** 2)[:, None]
        weights = 1.0 / ((along_per_m ** 2) * np.sum(pts ** 2, axis=1) + lateral ** 2)
        return weights, noise6, along_per_m, lateral

    def _noise(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: the along-ray sigma per metre of range, and the lateral sigma (m)."""
        c, calib = self.config, self._calib
        z = np.maximum(pts[:, 2], 1e-6)
        along_per_m = z * c.disparity_sigma_px / (calib.fx * calib.baseline_m)
        lateral = z * c.lateral_sigma_px / calib.fx
        return along_per_m, lateral

    def align(self, points_cam: np.ndarray, guess: np.ndarray, *, bootstrap: bool = False,
              prior_information: np.ndarray | None = None,
              data_weight: float = 1.0) -> Registration:
        """Register points against the map from ``guess`` without changing the map.

        ``prior_information`` (6 x 6, over the camera position and rotation in world axes)
        adds a Gaussian prior around ``guess``; None uses the configured motion prior (if
        any). ``data_weight`` scales the information of the map residuals against it (1 /
        the square of how much larger ICP's real errors are than its formal ones).
        ``bootstrap`` tries the forward starts of ``bootstrap_forward_m``.
        """
        if not self.maps:
            raise RuntimeError("align() needs registration='stereo' and a first frame")
        self.stats["frames"] += 1
        source = _downsample(np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3),
                             self.voxel_size_m * self.config.source_voxel_factor,
                             self.config.source_points)
        self.stats["points"] += int(len(source))
        c = self.config
        self._surfels = [m.surfels(c.min_surfel_points, min(c.min_surfel_frames, self._committed),
                                   c.max_planarity, c.surfel_support_voxels) for m in self.maps]
        if (prior_information is None and self._committed >= 2
                and (c.motion_prior_m is not None or c.motion_prior_deg is not None)):
            # Either half alone: the other gets no information.
            pos = 0.0 if c.motion_prior_m is None else c.motion_prior_m ** -2
            rot = 0.0 if c.motion_prior_deg is None else math.radians(c.motion_prior_deg) ** -2
            prior_information = np.diag([pos] * 3 + [rot] * 3)
        if len(source) < c.min_points or min(map(len, self._surfels)) < c.min_points // 4:
            return Registration(guess.copy(), 0, int(len(source)), np.zeros((6, 6)), 0)
        if not bootstrap:
            return self._gauss_newton(source, guess, prior_information, data_weight)
        best, best_key = None, None
        for dz in c.bootstrap_forward_m:
            start = guess @ make_pose(translation=[0.0, 0.0, float(dz)])
            reg = self._gauss_newton(source, start, None, data_weight)
            # Along a street every start fits the road and the walls about equally well
            # (noisy depth: the start at rest often has the most inliers); the surfaces
            # facing the camera are the ones that tell how far it moved.
            key = (reg.forward_inliers, reg.inliers)
            if best_key is None or key > best_key:
                best, best_key = reg, key
        if c.bootstrap_iterations:
            best = self._gauss_newton(source, best.world_from_cam, None, data_weight,
                                      max_iterations=c.bootstrap_iterations)
        return best

    def _residuals(self, surf: Surfels, world: np.ndarray, ray: np.ndarray,
                   along_per_m: np.ndarray, lateral: np.ndarray):
        """Point-to-plane residuals of world points against their nearest surfel.

        Returns (index of the points with a surfel, the index of that surfel, its normal, the
        residuals, their variances).
        ``ray`` is each point's viewing ray (|p| long) in world axes.
        """
        c = self.config
        dist, idx = surf.tree.query(world, k=1,
                                    distance_upper_bound=c.max_correspondence_voxels
                                    * self.voxel_size_m)
        ok = np.flatnonzero(np.isfinite(dist))
        j = idx[ok]
        n = surf.normal[j]
        r = np.einsum("ni,ni->n", n, world[ok] - surf.mean[j])
        var = ((along_per_m[ok] * np.einsum("ni,ni->n", n, ray[ok])) ** 2 + lateral[ok] ** 2
               + surf.variance[j] + c.min_sigma_m ** 2)
        return ok, j, n, r, var

    def _gauss_newton(self, source: np.ndarray, guess: np.ndarray,
                      prior_information: np.ndarray | None,
                      data_weight: float = 1.0, max_iterations: int | None = None) -> Registration:
        c = self.config
        along_per_m, lateral = self._noise(source)
        share = data_weight / len(self._surfels)  # every grid gives each point one residual
        T = guess.copy()
        info = np.zeros((6, 6))
        inliers = forward_inliers = 0
        it = 0
        for it in range(1, (max_iterations or c.max_iterations) + 1):  # noqa: B007
            R, t = T[:3, :3], T[:3, 3]
            world = source @ R.T + t
            ray = source @ R.T
            H, g = np.zeros((6, 6)), np.zeros(6)
            close = np.zeros(len(source))
            facing = np.zeros(len(source))
            forward = R[:, 2]
            for surf in self._surfels:
                ok, _, n, r, var = self._residuals(surf, world, ray, along_per_m, lateral)
                z = r / np.sqrt(var)
                w = share / (var * (1.0 + (z / c.robust_sigmas) ** 2))
                J = np.concatenate([n, np.cross(world[ok], n)], axis=1)  # d r / d(t, rotation)
                Jw = J * w[:, None]
                H += Jw.T @ J
                g += Jw.T @ r
                inside = np.abs(z) < 2.0
                close[ok] += inside / len(self._surfels)
                facing[ok] += (inside & (np.abs(n @ forward) > 0.5)) / len(self._surfels)
            info = H.copy()
            inliers = int(np.sum(close >= 0.5))
            forward_inliers = int(np.sum(facing >= 0.5))
            if inliers < 6:
                break
            if prior_information is not None:
                # Prior on the camera position and rotation around the guess (world axes).
                Jp = np.zeros((6, 6))
                Jp[:3, :3] = np.eye(3)
                Jp[:3, 3:] = -_skew(t)
                Jp[3:, 3:] = np.eye(3)
                e = np.r_[t - guess[:3, 3], axis_angle_from_rotation(R @ guess[:3, :3].T)]
                H += Jp.T @ prior_information @ Jp
                g += Jp.T @ prior_information @ e
            try:
                step = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                break
            T = make_pose(rotation_from_axis_angle(step[3:]), step[:3]) @ T
            T[:3, :3] = orthonormalize(T[:3, :3])
            if np.linalg.norm(step) < c.convergence:
                break
        return Registration(world_from_cam=T, inliers=inliers, points=int(len(source)),
                            information=info, iterations=it, forward_inliers=forward_inliers)

    def check(self, reg: Registration, guess: np.ndarray) -> bool:
        """Whether a registration is usable; counts the reason when it is not."""
        c = self.config
        if reg.points < c.min_points:
            self.stats["too_few_points"] += 1
            return False
        if reg.inliers < c.min_inlier_fraction * reg.points:
            self.stats["too_few_inliers"] += 1
            return False
        deviation = invert(guess) @ reg.world_from_cam
        if (not np.all(np.isfinite(reg.world_from_cam))
                or translation_norm(deviation) > c.max_deviation_m
                or math.degrees(rotation_angle(deviation)) > c.max_deviation_deg):
            self.stats["diverged"] += 1
            return False
        self.last_registration = reg
        return True

    def commit(self, points_cam: np.ndarray, world_from_cam: np.ndarray) -> None:
        """Add a frame's points to the map at ``world_from_cam`` and make it the last pose."""
        c = self.config
        # Every point enters the moments (not one per voxel): the surfels' statistics need them.
        pts = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
        world = pts @ R.T + t
        ray = pts @ R.T  # the viewing ray, |p| long, in world axes
        weights, noise6, along_per_m, lateral = self._point_statistics(pts, R)
        # Frames registered again keep their derivative too: the offset moves on after.
        grad = self._offset_gradient(pts) @ R.T if self._estimates_offset() else None
        gate = c.map_gate_sigmas > 0 and len(self._surfels) == len(self.maps)
        for k, grid in enumerate(self.maps):
            keep = np.ones(len(pts), dtype=bool)
            if gate and len(self._surfels[k]):
                ok, _, _, r, var = self._residuals(self._surfels[k], world, ray, along_per_m,
                                                   lateral)
                keep[ok] = np.abs(r) <= c.map_gate_sigmas * np.sqrt(var)
                self.stats["map_rejected_points"] += int((~keep).sum())
            grid.add(world[keep], weights[keep], noise6[keep],
                     None if grad is None else grad[keep])
            grid.remove_far(t, 1.2 * self.max_depth_m)
        self._committed += 1
        self._advance(world_from_cam)

    # -- the kiss_icp package's own pipeline --------------------------------------------------
    def _register_kiss(self, points_cam: np.ndarray, initial_guess: np.ndarray | None
                       ) -> PoseEstimate:
        kiss = self._kiss
        self.stats["frames"] += 1
        guess = (self.predicted_world_from_cam() if initial_guess is None
                 else np.asarray(initial_guess, dtype=np.float64).reshape(4, 4))
        pts = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if len(_downsample(pts, 1.5 * self.voxel_size_m)) < self.config.min_points:
            self.stats["too_few_points"] += 1
            return self._fail(guess)
        # KISS-ICP predicts last_pose @ last_delta: make that our guess.
        kiss.last_pose = self.last_pose.copy()
        kiss.last_delta = invert(self.last_pose) @ guess
        kiss.register_frame(pts, np.zeros(len(pts)))
        pose = np.asarray(kiss.last_pose, dtype=np.float64)
        deviation = invert(guess) @ pose
        valid = bool(np.all(np.isfinite(pose))
                     and translation_norm(deviation) <= self.config.max_deviation_m
                     and math.degrees(rotation_angle(deviation)) <= self.config.max_deviation_deg)
        if not valid:
            # KISS-ICP has already added the frame to its map; only the pose is withheld.
            self.stats["diverged"] += 1
            return self._fail(guess)
        self._committed += 1
        self._advance(pose)
        return PoseEstimate(world_from_cam=pose.copy(), valid=True, source=self.name)

    # -- shared -----------------------------------------------------------------------------
    def _advance(self, pose: np.ndarray) -> None:
        self.last_delta = invert(self.last_pose) @ pose
        self.last_pose = pose.copy()

    def _fail(self, guess: np.ndarray) -> PoseEstimate:
        self.stats["invalid"] += 1
        self._advance(guess)
        return PoseEstimate(world_from_cam=guess.copy(), valid=False, source=self.name)
