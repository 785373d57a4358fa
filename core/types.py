"""The types that flow between rooms. Plain dataclasses over numpy, no behaviour beyond checks."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class StereoCalib:
    """A rectified pinhole stereo pair; the left camera is the reference.

    Intrinsics are in pixels of an image of ``width`` x ``height``; the right camera sits at
    +``baseline_m`` along the left camera's x axis.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        """3x3 intrinsic matrix (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def fx_baseline(self) -> float:
        """fx * baseline: depth_m = fx_baseline / disparity_px."""
        return self.fx * self.baseline_m

    def scaled(self, sx: float, sy: float) -> StereoCalib:
        """The calibration of the image resized by (sx, sy) (new_size = old_size * s).

        Pixel centres map as u' = (u + 0.5) * sx - 0.5, which is what cv2.resize and
        ``align_corners=False`` interpolation do, so cx' = (cx + 0.5) * sx - 0.5.
        """
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(round(self.width * sx)),
            height=int(round(self.height * sy)),
        )

    def resized(self, width: int, height: int) -> StereoCalib:
        """The calibration of the image resized to exactly ``width`` x ``height``."""
        return replace(self.scaled(width / self.width, height / self.height), width=width,
                       height=height)

    def cropped(self, x0: int, y0: int, w: int, h: int) -> StereoCalib:
        """The calibration of the window [x0, x0 + w) x [y0, y0 + h) of the image.

        Negative x0/y0 or a window larger than the image describe padding on that side.
        """
        return replace(self, cx=self.cx - x0, cy=self.cy - y0, width=int(w), height=int(h))


@dataclass
class StereoFrame:
    """One rectified stereo pair, what every loader yields."""

    index: int
    timestamp_s: float
    left: np.ndarray  # HxWx3 uint8 RGB
    right: np.ndarray  # HxWx3 uint8 RGB
    calib: StereoCalib
    gt_world_from_cam: np.ndarray | None = None  # 4x4 float64, left camera
    gt_disparity: np.ndarray | None = None  # HxW float32 px, 0 = unknown
    gt_occlusion: np.ndarray | None = None  # HxW bool, left pixels not visible in the right view
    gt_dynamic: np.ndarray | None = None  # HxW bool, pixels of independently moving objects

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the pair."""
        return self.left.shape[0], self.left.shape[1]


@dataclass
class DepthFrame:
    """What every depth estimator returns, at the resolution of the input frame."""

    disparity: np.ndarray  # HxW float32, px
    depth_m: np.ndarray  # HxW float32, metres (0 where invalid)
    valid: np.ndarray  # HxW bool
    confidence: np.ndarray | None = None
    """HxW float32 in [0, 1]: how far the estimator trusts each valid pixel beyond the
    geometric depth error (the fusion scales the pixel's weight by it); None = unknown."""
    partial_search_columns: int = 0
    """The first this many columns were matched over only part of the disparity range (the
    rest lies outside the right image): usable for the map at low confidence, skipped by
    point-cloud registration, where a match cut short biases the pose."""
    disparity_offset_px: float = 0.0
    """Already added to ``disparity`` (and reflected in ``depth_m``): the rectified pair's
    disparity offset the run corrected for (core.geometry.with_disparity_offset)."""


@dataclass(frozen=True)
class PoseEstimate:
    """What every pose source returns for a frame."""

    world_from_cam: np.ndarray  # 4x4 float64
    valid: bool
    source: str
