"""Classical baseline depth: OpenCV semi-global block matching with a left-right check.

The right view's disparity comes from running the same matcher on the mirrored pair (the
mirrored right image becomes the left one), since the contrib ``ximgproc`` right matcher is
not part of the headless OpenCV wheel. A left pixel keeps its disparity d_L(x) only when the
right disparity where it lands agrees: |d_L(x) - d_R(x - d_L(x))| <= ``lr_max_diff``.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np
from tsmap.core import ConfigError, DepthFrame, StereoFrame
from tsmap.core.config import check_literals
from tsmap.core.geometry import disparity_to_depth

from .base import DepthEstimatorBase


@dataclass
class SgbmConfig:
    """Parameters of :class:`SgbmEstimator` (OpenCV StereoSGBM on grey images)."""

    # --- user settings
    num_disparities: int = 192
    """Disparity search range at full resolution (px); a positive multiple of 16."""
    block_size: int = 5
    """Matching window side (odd, >= 1)."""

    # --- advanced
    downscale: float = 1.0
    """Match on images resized by this factor (<= 1, for speed); disparities are scaled back
    to full resolution (nearest upsampling, values / downscale)."""
    min_disparity: int = 0
    """Smallest disparity searched (px); results at or below it are invalid."""
    mode: Literal["sgbm", "hh", "sgbm_3way", "hh4"] = "sgbm_3way"
    """OpenCV mode: ``sgbm`` (5 paths), ``hh`` (8 paths, slow), ``sgbm_3way`` or ``hh4``."""
    p1: int | None = None
    """Smoothness penalty for disparity changes of 1 px; None = 8 * 3 * block_size^2."""
    p2: int | None = None
    """Penalty for larger disparity changes; None = 32 * 3 * block_size^2."""
    uniqueness_ratio: int = 10
    """Margin (%) by which the best cost must beat the second best."""
    speckle_window_size: int = 100
    """Largest connected region of similar disparities treated as noise (0 = no filter)."""
    speckle_range: int = 2
    """Largest disparity variation (px) inside one speckle region."""
    pre_filter_cap: int = 63
    """Clip of the x-derivative prefilter OpenCV applies to the images."""
    lr_check: bool = True
    """Invalidate pixels whose left and right disparities disagree (runs the matcher twice)."""
    lr_max_diff: float = 1.0
    """Largest allowed |d_L(x) - d_R(x - d_L(x))| (px at full resolution)."""
    fill_left_border: bool = True
    """Also match the left image's first num_disparities columns, which OpenCV leaves empty,
    over the part of the range the right image holds there. Their confidence falls with
    the square of that part (x / num_disparities), so the map takes them where nothing
    better sees the same surface (the first frames' left side)."""
    confidence_spread_px: float | None = 0.5
    """Per-pixel confidence from the spread of the valid disparities in the pixel's 5 x 5
    neighbourhood: 1 / (1 + (std / this)^2), so depth edges, mixed pixels and noisy
    patches weigh less in the fusion (fewer floaters on real KITTI;
    docs/experiments/map-accuracy.md, "What fusion does for the map"). None
    leaves the confidence unset (every valid pixel trusted alike)."""
    confidence_texture_grey: float | None = 1.0
    """Scale (grey levels per px) of the texture term of the confidence, t / (t + this^2)
    with t the mean squared horizontal gradient of the left image in the pixel's 7 x 7
    neighbourhood (:func:`texture_confidence`): where the epipolar line has no texture (a
    blown-out sky, a blank wall, a horizontal edge) SGBM still propagates a disparity into
    it, which the fusion then builds into planks. None: no texture term."""

    def __post_init__(self) -> None:
        check_literals(self)
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ConfigError.field("num_disparities", self.num_disparities,
                                    "a positive multiple of 16")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ConfigError.field("block_size", self.block_size, "an odd number >= 1")
        if not 0.0 < self.downscale <= 1.0:
            raise ConfigError.field("downscale", self.downscale, "0 < downscale <= 1")
        if self.lr_max_diff < 0:
            raise ConfigError.field("lr_max_diff", self.lr_max_diff, ">= 0")
        if self.confidence_spread_px is not None and not self.confidence_spread_px > 0:
            raise ConfigError.field("confidence_spread_px", self.confidence_spread_px,
                                    "a positive number of pixels or null")
        if self.confidence_texture_grey is not None and not self.confidence_texture_grey > 0:
            raise ConfigError.field("confidence_texture_grey", self.confidence_texture_grey,
                                    "a positive number of grey levels or null")


def _grey(rgb: np.ndarray) -> np.ndarray:
    import cv2

    if rgb.ndim == 2:
        return np.ascontiguousarray(rgb)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def lr_consistent(disp_left: np.ndarray, disp_right: np.ndarray, max_diff: float) -> np.ndarray:
    """Left pixels whose disparity agrees with the right view's where they land.

    ``disp_left`` (HxW, left view) and ``disp_right`` (HxW, right view, <= 0 = invalid);
    a left pixel x with d > 0 lands on the right pixel round(x - d), which must be inside the
    image, valid, and within ``max_diff`` of d.
    """
    H, W = disp_left.shape
    xs = np.arange(W, dtype=np.float32)[None, :]
    xr = np.rint(xs - disp_left).astype(np.int64)
    inside = (disp_left > 0) & (xr >= 0) & (xr < W)
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    dr = disp_right[rows, np.clip(xr, 0, W - 1)]
    return inside & (dr > 0) & (np.abs(disp_left - dr) <= max_diff)


def spread_confidence(disparity: np.ndarray, valid: np.ndarray, spread_px: float,
                      window: int = 5) -> np.ndarray:
    """1 / (1 + (s / spread_px)^2) with s the standard deviation of the valid disparities in
    each pixel's ``window`` x ``window`` neighbourhood (0 where invalid; float32)."""
    import cv2

    v = valid.astype(np.float32)
    d = np.where(valid, disparity, 0.0).astype(np.float32)
    k = (window, window)
    n = cv2.boxFilter(v, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s1 = cv2.boxFilter(d, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s2 = cv2.boxFilter(d * d, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n = np.maximum(n, 1.0)
    mean = s1 / n
    var = np.maximum(s2 / n - mean * mean, 0.0)
    conf = 1.0 / (1.0 + var / np.float32(spread_px * spread_px))
    return np.where(valid, conf, 0.0).astype(np.float32)


def texture_confidence(image: np.ndarray, texture_grey: float, window: int = 7) -> np.ndarray:
    """t / (t + texture_grey^2) per pixel, t the mean squared horizontal intensity gradient
    (grey levels per px, central differences) over its ``window`` x ``window``
    neighbourhood: a match is only as good as the texture along the epipolar line, and on
    a horizontal edge or a blank wall any disparity fits about as well (float32, HxW)."""
    import cv2

    g = _grey(image).astype(np.float32)
    gx = np.zeros_like(g)
    gx[:, 1:-1] = 0.5 * (g[:, 2:] - g[:, :-2])
    t = cv2.boxFilter(gx * gx, -1, (window, window), borderType=cv2.BORDER_REFLECT)
    return (t / (t + np.float32(texture_grey * texture_grey))).astype(np.float32)


class SgbmEstimator(DepthEstimatorBase):
    """Disparity of a stereo frame from OpenCV StereoSGBM; stateless across frames."""

    name = "sgbm"

    def __init__(self, config: SgbmConfig | None = None):
        self.config = config or SgbmConfig()
        # OpenCV's matcher keeps its scratch buffers in the object: one set per thread, so
        # threads making depth at once (the pipeline's depth workers) never share one.
        self._local = threading.local()

    def _matcher(self, num_disp: int):
        import cv2

        matchers = self._local.__dict__.setdefault("matchers", {})
        m = matchers.get(num_disp)
        if m is None:
            c = self.config
            modes = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
                     "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
                     "hh4": cv2.STEREO_SGBM_MODE_HH4}
            bs2 = c.block_size * c.block_size
            m = cv2.StereoSGBM_create(
                minDisparity=int(round(c.min_disparity * c.downscale)),
                numDisparities=num_disp,
                blockSize=c.block_size,
                P1=c.p1 if c.p1 is not None else 8 * 3 * bs2,
                P2=c.p2 if c.p2 is not None else 32 * 3 * bs2,
                disp12MaxDiff=-1,  # the check is done here, on the mirrored pair
                preFilterCap=c.pre_filter_cap,
                uniquenessRatio=c.uniqueness_ratio,
                speckleWindowSize=c.speckle_window_size,
                speckleRange=c.speckle_range,
                mode=modes[c.mode],
            )
            matchers[num_disp] = m
        return m

    def disparity(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(disparity HxW float32 px, 0 where invalid; valid HxW bool) of an RGB/grey pair."""
        import cv2

        c = self.config
        H, W = left.shape[:2]
        gl, gr = _grey(left), _grey(right)
        if c.downscale < 1.0:
            w, h = max(1, int(round(W * c.downscale))), max(1, int(round(H * c.downscale)))
            gl = cv2.resize(gl, (w, h), interpolation=cv2.INTER_AREA)
            gr = cv2.resize(gr, (w, h), interpolation=cv2.INTER_AREA)
        else:
            h, w = H, W
        num_disp = max(16, int(math.ceil(c.num_disparities * c.downscale / 16.0)) * 16)
        # OpenCV fails (or allocates nonsense) when the search range reaches the image width.
        num_disp = max(16, min(num_disp, ((w - 1) // 16) * 16))
        matcher = self._matcher(num_disp)
        min_d = int(round(c.min_disparity * c.downscale))
        if c.fill_left_border:
            # OpenCV leaves the first min_d + num_disp columns empty. Padded on the left, they
            # are matched over the part of the range that lies inside the right image; a
            # match that lands in the padding (d >= x) is dropped.
            pad = num_disp + min_d
            lp = cv2.copyMakeBorder(gl, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            rp = cv2.copyMakeBorder(gr, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            dl = matcher.compute(lp, rp).astype(np.float32)[:, pad:] / 16.0
            valid = np.isfinite(dl) & (dl > min_d) & (dl < np.arange(w, dtype=np.float32))
        else:
            dl = matcher.compute(gl, gr).astype(np.float32) / 16.0
            valid = np.isfinite(dl) & (dl > min_d)
        if c.lr_check:
            # Mirroring turns the right view into a left one. Pad its (mirrored) left side so
            # the right image's last columns, which the left view still sees, get disparities.
            pad = num_disp + min_d
            fr = cv2.copyMakeBorder(np.ascontiguousarray(gr[:, ::-1]), 0, 0, pad, 0,
                                    cv2.BORDER_REPLICATE)
            fl = cv2.copyMakeBorder(np.ascontiguousarray(gl[:, ::-1]), 0, 0, pad, 0,
                                    cv2.BORDER_REPLICATE)
            dr = matcher.compute(fr, fl).astype(np.float32)[:, pad:][:, ::-1] / 16.0
            dr = np.where(dr > min_d, dr, 0.0).astype(np.float32)
            valid &= lr_consistent(np.where(valid, dl, 0.0), dr, c.lr_max_diff * c.downscale)
        disp = np.where(valid, dl, 0.0).astype(np.float32)
        if (h, w) != (H, W):
            disp = cv2.resize(disp, (W, H), interpolation=cv2.INTER_NEAREST) * np.float32(W / w)
            valid = disp > 0
        return disp, valid

    def __call__(self, frame: StereoFrame, cur_from_prev: np.ndarray | None = None) -> DepthFrame:
        """Depth of ``frame``; ``cur_from_prev`` is ignored (SGBM has no temporal state)."""
        disp, valid = self.disparity(frame.left, frame.right)
        depth = disparity_to_depth(disp, frame.calib.fx, frame.calib.baseline_m)
        valid &= depth > 0
        c = self.config
        # Left of x = min + num disparities the search covered only x of them.
        partial = int(c.min_disparity + c.num_disparities) if c.fill_left_border else 0
        conf = None
        if c.confidence_spread_px is not None:
            conf = spread_confidence(disp, valid, c.confidence_spread_px)
            if partial:
                x = np.arange(disp.shape[1], dtype=np.float32)
                searched = np.clip(x / np.float32(partial), 0, 1)
                conf *= (searched * searched)[None, :]
        if c.confidence_texture_grey is not None:
            texture = texture_confidence(frame.left, c.confidence_texture_grey)
            # The spread term is already 0 where invalid; alone, the texture term is not.
            conf = (np.where(valid, texture, 0.0).astype(np.float32) if conf is None
                    else conf * texture)
        return DepthFrame(disparity=disp, depth_m=np.where(valid, depth, 0.0).astype(np.float32),
                          valid=valid, confidence=conf, partial_search_columns=partial)
