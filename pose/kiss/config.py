"""KissIcpConfig: the settings of KISS-ICP on stereo depth (tsmap.pose.kiss)."""

from __future__ import annotations

from dataclasses import dataclass

from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError


@dataclass
class KissIcpConfig:
    """KISS-ICP on stereo depth: which points, which range, which map, how to register.

    The defaults are enough for a rectified pair at KITTI's resolution; the user settings
    adapt it to another camera or depth estimator.
    """

    # --- user settings
    stride: int = 3
    """Pixel stride of the back-projection (3: a ninth of the pixels, ~35k points at
    1242x375, before voxelisation; the voxels are coarser than the stride anyway)."""
    min_depth_m: float = 1.0
    """Points closer than this are dropped (bonnet, stereo blind zone)."""
    max_depth_m: float | None = None
    """Farthest depth used (m); None derives it from the stereo uncertainty
    (``max_depth_sigma_m``)."""
    disparity_sigma_px: float = 0.3
    """Disparity noise (px) of the depth: the range rule and every point's weight. SGBM's
    errors below 1 px have about this standard deviation against exact disparity."""
    estimate_disparity_offset: bool = True
    """Estimate the pair's disparity offset from the depth itself and register, map and
    report the depth with it. A wrong offset bends the scene: a surface seen from two places
    along a street comes out at two depths whose difference grows with its range, which no
    rigid motion explains. Registering against the map would not see it (the map bends with
    the same offset), so each frame is fitted to an earlier frame's own points with the
    offset as a seventh unknown (:mod:`tsmap.pose.kiss.offset`)."""
    disparity_offset_px: float = 0.0
    """Added to every disparity before back-projection (with ``estimate_disparity_offset``:
    where the estimate starts). A rectified pair whose disparities are short by a constant
    (KITTI raw's) makes every depth too long, more so far away, and the path too long;
    ``vo+kiss`` passes VO's estimate."""
    voxel_size_m: float | None = None
    """Map voxel size (m); None: 1 % of the maximum depth (KISS-ICP's rule) clamped to
    0.2..0.5 m (0.39 m on KITTI). A surfel needs a voxel wider than the depth noise of the
    surfaces it holds: below 0.2 m the room's surfels lose their normals."""

    # --- advanced
    lateral_sigma_px: float = 0.5
    """Image-plane noise of a point (px), sigma_x = z * this / fx."""
    max_depth_sigma_m: float = 1.2
    """Largest depth noise sigma_z = z^2 sigma_d / (fx b) kept (m) for the derived range: 39 m
    on KITTI (fx 721.5 px, b 0.533 m). Shorter windows lose the structure that fixes the
    forward motion; the far, noisy points weigh little."""
    max_depth_cap_m: float = 80.0
    """Upper bound of the derived maximum depth (m), for very wide baselines."""
    disparity_offset_pair_sigma_px: float = 0.15
    """Scale (px) of the Cauchy kernel that combines the views' offsets (each the median of
    its pairs') into the running estimate: about the spread of single pairs' offsets on SGBM
    depth from the true motion, far wider than their formal sigma because stereo errors come
    in patches. A view far outside it (a degenerate view, a moving object) hardly moves the
    estimate."""
    disparity_offset_gap: int = 10
    """Frames an earlier view serves as the first view of the pairs before the next replaces it."""
    disparity_offset_edge_px: float | None = 1.0
    """The offset is estimated from pixels away from disparity edges: a pixel whose 3 x 3
    neighbourhood spans more than this (px), and every pixel within
    ``disparity_offset_edge_margin_px`` of one, is left out (None: none is). A matcher
    smears the near side's disparity over the far side of an edge, and the farther view of a
    pair has more of that smear on each surface, which reads as an offset."""
    disparity_offset_edge_margin_px: int = 3
    """Pixels around a disparity edge also left out of the offset estimate."""
    disparity_offset_min_gap: int = 6
    """Fewest frames between the two views of a pair."""
    disparity_offset_min_views: int = 2
    """First views whose pairs the estimate needs before it can be applied: the pairs of one
    view share its errors."""
    disparity_offset_min_px: float = 0.3
    """The estimate is applied once it differs from ``disparity_offset_px`` by more than
    this, and followed from then on: on exactly rectified pairs it settles below this, and
    applying it there costs drift."""
    disparity_offset_replay_px: float = 0.1
    """The first frames (four ``disparity_offset_min_gap`` of them) are registered again each
    time the applied offset has moved by more than this since they last were."""
    disparity_offset_max_px: float = 3.0
    """The estimate stays within this many px of ``disparity_offset_px``."""
    source_voxel_factor: float = 1.0
    """Registration points: one per voxel of this multiple of the voxel size (KISS-ICP: 1.5;
    1.0 gives (1.5)^3 = 3.4x more points, which the per-point weights can use)."""
    max_correspondence_voxels: float = 2.5
    """Largest distance (in voxels) from a registration point to its surfel's mean."""
    min_sigma_m: float = 0.02
    """Floor of every residual's sigma (m): the surfaces are not exactly flat."""
    robust_sigmas: float = 1.5
    """Scale of the Cauchy kernel on residuals in units of their own sigma: the edges and
    speckles of stereo depth are outliers that a wider kernel (2.5) lets pull."""
    grids: int = 2
    """Surfel maps on voxel grids shifted by 1/grids of a voxel along every axis; each point
    gets a residual from each. With one grid the drift depends on where the voxel borders
    fall."""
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
    bootstrap_forward_m: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)
    """Camera-forward (z) motions tried as starts of the first registration when no velocity
    is known and no guess is given; the one with the most residuals inside 2 sigma on
    surfaces facing the camera wins (then the most inside 2 sigma). Along a street the road
    and the walls fit every start about equally, and on noisy depth the start at rest often
    has the most inliers overall. Empty: start at rest only, where a street's first step
    comes out short and the constant-velocity guess keeps the error."""
    bootstrap_iterations: int = 60
    """Gauss-Newton iterations that continue the winning start (0: none). Along a street the
    forward motion converges slowly: the candidates stop wherever the cap leaves them and the
    first step's error stays in the map."""
    min_points: int = 200
    """Fewer registration points than this: the frame keeps the initial guess, marked invalid."""
    min_inlier_fraction: float = 0.2
    """Fewer registration points than this fraction with a surfel inside 2 sigma: invalid."""
    max_deviation_m: float = 2.0
    """ICP result farther than this from the initial guess (m) counts as diverged."""
    max_deviation_deg: float = 10.0
    """ICP result rotated more than this from the initial guess (deg) counts as diverged."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name in ("stride", "max_iterations", "min_points", "min_surfel_points",
                     "disparity_offset_gap", "disparity_offset_min_gap",
                     "disparity_offset_min_views", "min_surfel_frames", "grids"):
            if getattr(self, name) < 1:
                raise ConfigError.field(name, getattr(self, name), "an integer >= 1")
        for name in ("bootstrap_iterations", "disparity_offset_edge_margin_px"):
            if getattr(self, name) < 0:
                raise ConfigError.field(name, getattr(self, name), "an integer >= 0")
        if not 0 <= self.disparity_offset_min_px <= self.disparity_offset_max_px:
            raise ConfigError.field("disparity_offset_min_px", self.disparity_offset_min_px,
                                    "px between 0 and disparity_offset_max_px "
                                    f"({self.disparity_offset_max_px})")
        for name in ("disparity_sigma_px", "lateral_sigma_px", "max_depth_sigma_m",
                     "source_voxel_factor", "max_correspondence_voxels", "robust_sigmas",
                     "min_sigma_m", "disparity_offset_pair_sigma_px",
                     "disparity_offset_replay_px"):
            if not getattr(self, name) > 0:
                raise ConfigError.field(name, getattr(self, name), "a number > 0")
        for name in ("voxel_size_m", "max_depth_m", "disparity_offset_edge_px"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError.field(name, value, "a number > 0 or null")
