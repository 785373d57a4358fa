"""StereoVOConfig: the settings of the stereo visual odometry (tsmap.pose.stereo_vo)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError

PnpMethod = Literal["iterative", "sqpnp", "epnp", "ap3p"]


@dataclass
class StereoVOConfig:
    """Tuning of StereoVO; the defaults are measured on KITTI raw at 1242x375."""

    # --- user settings
    estimate_disparity_offset: bool = True
    """Estimate a constant disparity offset of the rectified pair inside bundle adjustment.
    KITTI raw's measured disparities are short of the metric ones by about half a pixel,
    which makes every depth and the whole path too long."""
    disparity_offset_px: float = 0.0
    """Disparity offset (px) added to every measured disparity; the starting value when it is
    estimated."""
    per_cell: int = 6
    """Most tracked corners per bucket of the detection grid; new corners only fill buckets
    below this."""
    ba_window: int = 5
    """Keyframes in the windowed bundle adjustment (the oldest is fixed); below 2 disables it."""
    max_disparity_px: float = 200.0
    """Largest disparity (px) accepted from stereo matching."""
    use_depth: bool = True
    """When ``update`` gets a DepthFrame, take its disparity for corners without a stereo match."""

    # --- advanced
    cell_px: int = 0
    """Bucket size (px) of the detection grid that spreads corners over the image; 0: the
    image width / 26 (48 px at KITTI's 1242), so the corner count does not depend on size."""
    min_distance_px: int = 0
    """Smallest distance between corners (px); 0: a fifth of the bucket size."""
    gftt_quality: float = 0.005
    """Shi-Tomasi quality level, relative to the strongest corner of the image."""
    detect_half_resolution: bool = True
    """Compute the corner response on the half-resolution image (4x cheaper detection)."""
    border_px: int = 12
    """No corners this close to the image border (KLT windows must fit)."""
    klt_win: int = 11
    """KLT window size (px) for temporal tracking."""
    klt_levels: int = 2
    """KLT pyramid levels above the full image for temporal tracking (the prior's seed leaves
    only the prediction error to find)."""
    klt_iterations: int = 10
    """Most KLT iterations per pyramid level (temporal and stereo)."""
    klt_fb_px: float = 1.0
    """Forward-backward tracking error (px) above which a temporal track is dropped."""
    stereo_win: int = 11
    """KLT window size (px) for left-to-right stereo matching: 11 agrees with SGBM at the
    corners and makes fewer gross errors than 21 on KITTI."""
    stereo_levels: int = 4
    """Pyramid levels for stereo matching of new corners (4 covers ~150 px without a seed)."""
    seeded_stereo_levels: int = 1
    """Pyramid levels for stereo matching of tracks, seeded by their landmark's disparity."""
    stereo_lr_px: float = 0.5
    """Left-right consistency: a right match must track back within this many px."""
    stereo_check_tracks: bool = False
    """Left-right check the stereo matches of tracks too; off, a track's right match is
    vetted by its reprojection error against the landmark instead (one KLT pass fewer)."""
    stereo_vertical_px: float = 1.0
    """Largest row difference (px) of a stereo match in the rectified pair."""
    min_disparity_px: float = 1.0
    """Smallest disparity (px) triangulated into a landmark (depth below fx*b/this)."""
    pnp_method: PnpMethod = "iterative"
    """Solver inside RANSAC: iterative (seeded by the prior), sqpnp, epnp or ap3p."""
    pnp_reprojection_px: float = 1.5
    """RANSAC inlier threshold (px)."""
    pnp_iterations: int = 100
    """RANSAC iterations."""
    inlier_px: float = 2.0
    """Reprojection error (px, left and right) of a track after refinement to stay a track."""
    refine_iterations: int = 4
    """Gauss-Newton iterations of the motion-only stereo refinement."""
    huber_px: float = 1.0
    """Huber threshold (px) of refinement and bundle adjustment."""
    min_inliers: int = 20
    """Fewer PnP inliers than this make the frame invalid."""
    keyframe_ratio: float = 0.6
    """A frame becomes a keyframe when its inlier tracks fall below this share of the last
    keyframe's tracks."""
    keyframe_min_tracks: int = 150
    """... or below this many tracks."""
    keyframe_max_gap: int = 2
    """... or this many frames have passed since the last keyframe (1: every frame; 2 was as
    accurate on KITTI as 1 and halves the bundle adjustments)."""
    ba_iterations: int = 3
    """Levenberg-Marquardt iterations per bundle adjustment."""
    ba_max_points: int = 300
    """Most landmarks in one bundle adjustment (those seen in the most keyframes first)."""
    disparity_offset_weight: float = 50.0
    """Weight (1/px^2) tying each bundle adjustment's offset to the running estimate."""
    disparity_offset_min_points: int = 150
    """The offset is only estimated by a bundle adjustment with at least this many stereo
    landmarks: with fewer it soaks up noise (it moves away from 0 on an exact synthetic pair)."""
    max_translation_m: float = 5.0
    """Largest plausible camera travel between consecutive frames (m)."""
    max_rotation_deg: float = 20.0
    """Largest plausible camera rotation between consecutive frames (degrees)."""
    max_prior_deviation_m: float = 2.0
    """Largest plausible difference (m) between the estimate and the constant-velocity prior,
    once the prior is established (two valid frames)."""
    max_prior_deviation_deg: float = 10.0
    """Largest plausible rotation (degrees) between estimate and prior, once established."""
    reinit_min_points: int = 40
    """A failed frame re-initialises the map from its own stereo pair only when the pair
    gives this many landmarks; otherwise (blank or blurred pair) the old map is kept."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name in ("per_cell", "klt_win", "stereo_win", "keyframe_max_gap", "pnp_iterations"):
            if getattr(self, name) < 1:
                raise ConfigError.field(name, getattr(self, name), "an integer >= 1")
        if self.min_inliers < 6:
            raise ConfigError.field("min_inliers", self.min_inliers,
                                    "an integer >= 6 (PnP needs six points)")
        if not self.min_disparity_px > 0:
            raise ConfigError.field("min_disparity_px", self.min_disparity_px, "px > 0")
        if not self.max_disparity_px > self.min_disparity_px:
            raise ConfigError.field("max_disparity_px", self.max_disparity_px,
                                    f"px > min_disparity_px ({self.min_disparity_px})")
