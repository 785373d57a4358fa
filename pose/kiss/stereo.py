"""What stereo depth is as a point cloud: its noise, its range, its offset and its edges.

A disparity error of sigma_d pixels moves a point along its viewing ray by
sigma_z = z^2 sigma_d / (fx b), and sideways by z sigma_px / fx: millimetres at 2 m,
decimetres at 20 m, a metre at 40 m on KITTI. A disparity offset of delta px moves the point
along its ray to fx b / (fx b / z + delta).
"""

from __future__ import annotations

import math

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import backproject
from tsmap.core.types import DepthFrame, StereoCalib, StereoFrame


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


def depth_at_offset(frame: StereoFrame, depth: DepthFrame, offset_px: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The frame's depth (m) with its disparities at ``offset_px`` (the DepthFrame's are at
    its ``disparity_offset_px``, 0 when null), and the pixels that may be used."""
    z = depth.depth_m
    valid = depth.valid
    applied = float(depth.disparity_offset_px or 0.0)
    if offset_px != applied:
        fb = frame.calib.fx * frame.calib.baseline_m
        d = (np.where(depth.valid, depth.disparity, 0.0).astype(np.float64)
             + (offset_px - applied))
        valid = depth.valid & (d > 0)
        z = np.where(valid, fb / np.maximum(d, 1e-6), 0.0)
    if depth.partial_search_columns:
        # A match cut short by the image border is biased far; ICP would follow it.
        valid = valid.copy()
        valid[:, :depth.partial_search_columns] = False
    return z, valid


def window_points(frame: StereoFrame, z: np.ndarray, valid: np.ndarray, min_depth_m: float,
                  max_depth_m: float, stride: int, reach_px: float | None = None) -> np.ndarray:
    """Camera-frame points (N x 3 float64) of the valid pixels on a ``stride`` grid inside
    the range window; ``reach_px``: out to the depth the window's far end reaches with that
    much less disparity."""
    if reach_px is not None:
        fb = frame.calib.fx * frame.calib.baseline_m
        far_d = fb / max_depth_m
        max_depth_m = fb / max(far_d - reach_px, 0.25 * far_d)
    pts, _ = backproject(z, frame.calib.K, valid=valid, max_depth=max_depth_m,
                         min_depth=min_depth_m, stride=stride)
    return np.ascontiguousarray(pts, dtype=np.float64)


def outer6(v: np.ndarray) -> np.ndarray:
    """Upper triangle (xx, yy, zz, xy, xz, yz) of v v^T for N x 3 vectors."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([x * x, y * y, z * z, x * y, x * z, y * z], axis=1)


class StereoNoise:
    """The noise, weight and offset derivative of camera-frame points from one stereo pair."""

    def __init__(self, calib: StereoCalib, disparity_sigma_px: float,
                 lateral_sigma_px: float) -> None:
        self.calib = calib
        self.disparity_sigma_px = float(disparity_sigma_px)
        self.lateral_sigma_px = float(lateral_sigma_px)

    def sigmas(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: the along-ray sigma per metre of range, and the lateral sigma (m)."""
        calib = self.calib
        z = np.maximum(pts[:, 2], 1e-6)
        along_per_m = z * self.disparity_sigma_px / (calib.fx * calib.baseline_m)
        lateral = z * self.lateral_sigma_px / calib.fx
        return along_per_m, lateral

    def statistics(self, pts: np.ndarray, R: np.ndarray):
        """Per camera-frame point its map weight (1 / its stereo variance), its noise
        covariance (N x 6) in the axes that ``R`` rotates into, and :meth:`sigmas`' two
        sigmas it comes from."""
        along_per_m, lateral = self.sigmas(pts)
        noise6 = outer6(pts @ R.T) * (along_per_m ** 2)[:, None]
        noise6[:, :3] += (lateral ** 2)[:, None]
        weights = 1.0 / ((along_per_m ** 2) * np.sum(pts ** 2, axis=1) + lateral ** 2)
        return weights, noise6, along_per_m, lateral

    def offset_gradient(self, pts: np.ndarray) -> np.ndarray:
        """d point / d offset for camera-frame points: z = fx b / d moves by -z^2 / (fx b)
        per px, along the point's ray."""
        fb = self.calib.fx * self.calib.baseline_m
        return -pts * (pts[:, 2:3] / fb)

    def rescaled(self, pts: np.ndarray, delta_px: float) -> np.ndarray:
        """Camera-frame points as they come out with ``delta_px`` more disparity offset."""
        if not delta_px:
            return pts
        fb = self.calib.fx * self.calib.baseline_m
        d = fb / np.maximum(pts[:, 2], 1e-9) + delta_px
        keep = d > 1e-6
        return pts[keep] * ((fb / d[keep]) / pts[keep, 2])[:, None]
