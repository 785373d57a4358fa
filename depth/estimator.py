"""TemporalStereoEstimator: TemporalStereo on numpy StereoFrames, with its state kept between
calls.

Per frame: the pair is resized (default, as the authors' evaluation does; KITTI network
size 384 x 1248) or padded (bottom/right, edge values) to a multiple of 32; intrinsics follow
(``StereoCalib.resized`` / ``cropped``); the network runs under ``torch.inference_mode`` at
the configured precision (depth/precision.py: fp32, or bf16 autocast where the CPU or GPU
has native bf16; fp16 on CUDA on request); the disparity comes back at the frame's resolution
with values scaled by the width ratio (resize) or cropped (pad). Valid pixels have
0 < d < max_disp (scaled to the frame). The per-pixel confidence multiplies three terms:
the final stage's top-2 split, the left-right agreement with a second run on the mirrored,
swapped pair, and the spread of the disparity in the pixel's 5 x 5 neighbourhood. The
network's output is dense and smooth across object borders, so on real video its errors sit
where the two views disagree and where it blends a foreground into the background; fusion
weighs each pixel by this confidence, which on KITTI makes a far more precise map than the
top-2 term alone (docs/experiments/map-accuracy.md, "The network's confidence").

Temporal mode keeps the network's StereoState between calls; ``cur_from_prev=None`` with a
state (unknown motion) runs that frame as a single pair and restarts the state, as does a
change of frame size. ``reanchor(correction)`` applies a refined pose to the carried state.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.device import DeviceName, torch_device
from tsmap.core.errors import ConfigError
from tsmap.core.types import DepthFrame, StereoCalib, StereoFrame

from .base import DepthEstimatorBase

log = logging.getLogger(__name__)



@dataclass
class EstimatorConfig:
    """How TemporalStereoEstimator runs the network on frames."""

    # --- user settings
    mode: Literal["temporal", "single"] = "temporal"
    """'temporal' (state carried between frames) or 'single' (every frame a single pair)."""
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    """'auto' (bf16 on a CPU with AMX/AVX512-BF16 or a CUDA device with bf16, else fp32),
    'fp32', 'bf16', or 'fp16' (CUDA only). Weights the estimator loads are prepared for it
    (BatchNorm folded, channels-last, bf16 conv weights); a model passed in runs as it is,
    under autocast for bf16/fp16."""
    compile: bool = False
    """torch.compile the backbone of the weights the estimator loads (depth/precision.py):
    faster frames after minutes of compilation on the first ones, so for long sequences;
    falls back to eager mode when it cannot compile."""

    # --- advanced
    device: DeviceName = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda'."""
    weights: str | None = None
    """Checkpoint (ours or the authors' Lightning .ckpt); None = a built model is passed in."""
    config: str | None = None
    """Architecture the weights must have ('full', 'small', 'tiny'); None: whatever the
    checkpoint holds (the authors' files are 'full')."""
    network_size: tuple[int, int] | None = (384, 1248)
    """(height, width) the frames are resized to (multiples of 32); None = the frame size
    rounded up to a multiple of 32. Ignored when padding."""
    resize_mode: Literal["resize", "pad"] = "resize"
    """'resize' (the authors' evaluation) or 'pad' (bottom/right to a multiple of 32)."""
    max_disp: float = 192.0
    """Disparities at or above this (network px, scaled to the frame) are invalid."""
    lr_check: bool = True
    """Also run the mirrored, swapped pair (a second forward, single-pair) and scale the
    confidence by 1 / (1 + (e / lr_spread_px)^2), e the left-right disagreement (frame px;
    zero confidence where the pixel lands outside the right image)."""
    lr_spread_px: float = 0.5
    """Left-right disagreement (frame px) at which the confidence halves."""
    lr_scale: float = 0.5
    """The mirrored pair runs at this fraction of the network size (rounded up to multiples
    of 32): at 0.5 it costs far less than a full forward, and on KITTI 0009 the map it gives
    is as good as the full-size check's (docs/experiments/map-accuracy.md, "The network's
    confidence")."""
    lr_threshold: float | None = None
    """With lr_check, also invalidate pixels whose disagreement exceeds this (frame px);
    None keeps the disparity dense and lets the confidence carry the check."""
    confidence_spread_px: float | None = 0.5
    """Per-pixel confidence from the final top-2 candidates: 1 / (1 + (e / this)^2) with e
    the expected error of a split answer (frame px); None leaves this term out."""
    neighbourhood_spread_px: float | None = 0.5
    """Also scale the confidence by 1 / (1 + (s / this)^2), s the standard deviation of
    the disparity in the pixel's 5 x 5 neighbourhood (SGBM's spread confidence): high where
    the network blends two surfaces. None leaves this term out."""

    def __post_init__(self) -> None:
        check_literals(self)
        if self.network_size is not None:
            h, w = (int(v) for v in self.network_size)
            if h % 32 or w % 32 or h < 96 or w < 96:
                raise ConfigError.field("network_size", self.network_size,
                                        "multiples of 32, at least 96 x 96")
            self.network_size = (h, w)
        for name in ("confidence_spread_px", "neighbourhood_spread_px", "lr_threshold"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError.field(name, value, "a positive number of pixels or null")
        if not 0 < self.lr_scale <= 1:
            raise ConfigError.field("lr_scale", self.lr_scale, "a fraction in (0, 1]")
        if not self.lr_spread_px > 0:
            raise ConfigError.field("lr_spread_px", self.lr_spread_px,
                                    "a positive number of pixels")


def _ceil32(v: int) -> int:
    return max(96, -(-int(v) // 32) * 32)


class TemporalStereoEstimator(DepthEstimatorBase):
    """Numpy StereoFrame in, DepthFrame out; keeps the temporal state between calls.

    Give either ``model`` (a built TemporalStereo, e.g. randomly initialised by the app) or
    ``config.weights``.
    """

    name = "temporalstereo"
    stateful = True

    def __init__(self, config: EstimatorConfig | None = None, model=None):

        from .checkpoint import load_checkpoint
        from .precision import compile_backbone, prepare_for_inference, resolve_precision
        from .types import TemporalStereoConfig

        self.config = cfg = config or EstimatorConfig()
        self.device = torch_device(cfg.device, "depth.network.device")
        self.precision = resolve_precision(cfg.precision, self.device)
        """The precision the network runs at: 'fp32', 'bf16' or 'fp16' ('auto' resolved)."""
        if model is None:
            if cfg.weights is None:
                raise ConfigError("TemporalStereoEstimator needs a model or config.weights")
            expected = TemporalStereoConfig.named(cfg.config) if cfg.config else None
            model = load_checkpoint(cfg.weights, expected_config=expected)
            model = prepare_for_inference(model.to(self.device), self.precision)
            if cfg.compile:
                compile_backbone(model)
        self.model = model.to(self.device).eval()
        self._state = None
        self._size: tuple[int, int] | None = None
        self.adapter = None
        """An OnlineAdapter (depth/adapt.py) that learns from the frames, or None."""
        self.last_adapt = None
        """The AdaptRecord of the last call when it adapted, else None."""
        self.last_adapt_ms = 0.0
        """Milliseconds the last call spent adapting (warm-up, loss, backward, step)."""

    @property
    def weights(self) -> str:
        """The weights file the network was loaded from ("" for a model given directly)."""
        return str(self.config.weights or "")

    # ------------------------------------------------------------------ state control
    @property
    def state(self):
        """The carried StereoState (None before the first temporal frame or after reset)."""
        return self._state

    def reset(self) -> None:
        """Forget the temporal state (the next frame runs as a single pair)."""
        self._state = None

    def reanchor(self, correction: np.ndarray) -> None:
        """Apply a refined pose for the frame just processed.

        ``correction`` = cam_refined_from_cam_used (4x4): the local-map entries were
        reprojected into the camera the prior pose implied; they are warped by the correction
        into the refined camera (the one the current images were taken from). Content
        computed from the current images (previous disparity, past costs, shift caches) is
        already in the right camera and is left as is; the keyframe motion is updated.
        """
        import torch

        from .temporal import reanchor_local_map

        st = self._state
        corr = np.asarray(correction, dtype=np.float64)
        if corr.shape != (4, 4):
            raise ConfigError(f"reanchor correction has shape {corr.shape}; expected (4, 4)")
        if st is None or st.empty:
            return
        B = st.prev_disparity.shape[0]
        T = torch.as_tensor(corr, device=self.device).expand(B, 4, 4).clone()
        if st.local_map:
            with torch.inference_mode():
                st.local_map = reanchor_local_map(st, T)
        if st.key_from_prev is not None:
            st.key_from_prev = st.key_from_prev @ torch.linalg.inv(T)

    # ------------------------------------------------------------------ running
    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """(H, W) the network runs at for a frame of ``height`` x ``width``."""
        cfg = self.config
        if cfg.resize_mode == "pad":
            return _ceil32(height), _ceil32(width)
        if cfg.network_size is not None:
            return cfg.network_size
        return _ceil32(height), _ceil32(width)

    def _prepare(self, img: np.ndarray, size: tuple[int, int]):
        import torch
        import torch.nn.functional as F

        t = torch.from_numpy(np.ascontiguousarray(img)).to(self.device)
        t = t.permute(2, 0, 1).unsqueeze(0).float() / 255.0
        H, W = size
        h, w = img.shape[:2]
        if self.config.resize_mode == "pad":
            return F.pad(t, (0, W - w, 0, H - h), mode="replicate")
        if (h, w) != (H, W):
            t = F.interpolate(t, size=(H, W), mode="bilinear", align_corners=False)
        return t

    def _net_calib(self, calib: StereoCalib, size: tuple[int, int]) -> StereoCalib:
        H, W = size
        if self.config.resize_mode == "pad":
            return calib.cropped(0, 0, W, H)
        return calib.resized(W, H)

    def _back(self, disp, shape: tuple[int, int]) -> np.ndarray:
        import torch.nn.functional as F

        h, w = shape
        if self.config.resize_mode == "pad":
            d = disp[..., :h, :w]
        else:
            W = disp.shape[-1]
            d = disp
            if tuple(disp.shape[-2:]) != (h, w):
                d = F.interpolate(disp, size=(h, w), mode="bilinear",
                                  align_corners=False) * (w / W)
        return d[0, 0].float().cpu().numpy()

    def _run(self, left, right, state, T, K, b, adapting: bool = False):
        from .precision import autocast

        model = self.adapter.model if adapting else self.model
        extra = {"intermediate": True} if adapting else {}
        trunk = self.adapter.prepared_trunk() if adapting else contextlib.nullcontext()
        with autocast(self.device, self.precision), trunk:
            out = model(left, right, state, T, K, b, **extra)
        out.disparity = out.disparity.float()
        return out

    def lr_network_size(self, size: tuple[int, int]) -> tuple[int, int]:
        """(H, W) the mirrored pair of the left-right check runs at, for network size
        ``size``."""
        s = self.config.lr_scale
        return _ceil32(round(size[0] * s)), _ceil32(round(size[1] * s))

    def _mirrored(self, left, right, size: tuple[int, int]):
        """The right view's disparity (1x1xHxW at ``size``) from the mirrored, swapped
        pair, run single-pair at lr_network_size."""
        import torch.nn.functional as F

        small = self.lr_network_size(size)
        a, b = right.flip(-1), left.flip(-1)
        if small != tuple(size):
            a = F.interpolate(a, size=small, mode="bilinear", align_corners=False)
            b = F.interpolate(b, size=small, mode="bilinear", align_corners=False)
        d = self._run(a, b, None, None, None, None).disparity
        if small != tuple(size):
            d = F.interpolate(d, size=tuple(size), mode="bilinear",
                              align_corners=False) * (size[1] / small[1])
        return d.flip(-1)

    def _grad_mode(self, adapting: bool):
        import torch

        if adapting:
            return torch.enable_grad()
        # With an adapter, a frame's state feeds a later forward that keeps gradients:
        # no inference tensors then.
        return torch.no_grad() if self.adapter is not None else torch.inference_mode()

    def __call__(self, frame: StereoFrame, cur_from_prev: np.ndarray | None = None) -> DepthFrame:
        import torch
        from tsmap.core.geometry import disparity_to_depth

        cfg = self.config
        h, w = frame.shape
        size = self.network_size(h, w)
        if self._size != size:
            self._state = None
            self._size = size
        calib_n = self._net_calib(frame.calib, size)
        K = torch.as_tensor(calib_n.K, device=self.device)
        b = torch.tensor([frame.calib.baseline_m], dtype=torch.float64, device=self.device)
        temporal = cfg.mode == "temporal"
        state = self._state if temporal else None
        T = None
        if state is not None:
            if cur_from_prev is None:
                state = None
            else:
                T = torch.as_tensor(np.asarray(cur_from_prev, dtype=np.float64),
                                    device=self.device)
        adapting = self.adapter is not None and self.adapter.wants(frame.index)
        self.last_adapt = None
        self.last_adapt_ms = 0.0
        with self._grad_mode(adapting):
            left = self._prepare(frame.left, size)
            right = self._prepare(frame.right, size)
            if self.adapter is not None and not self.adapter.warmed_up:
                self.last_adapt_ms += self.adapter.warm_up(left, right, frame)
                self.model = self.adapter.inference_model
            # Adapting: the frame's own forward, with gradients, through the trained weights
            # (in temporal mode, with the state the frame was given).
            out = self._run(left, right, state, T, K, b, adapting)
            with torch.no_grad():
                disp = self._back(out.disparity.detach(), (h, w))
                lr = None
                if cfg.lr_check:
                    lr = self._back(self._mirrored(left, right, size), (h, w))
            if adapting:
                # The step comes after the frame's disparity: the map never takes depth from
                # weights fitted to the same frame.
                self.last_adapt = self.adapter.step(out, left, right, frame)
                self.last_adapt_ms += self.last_adapt.ms
                self.model = self.adapter.inference_model
        self._state = out.state if temporal else None

        scale = (w / size[1]) if cfg.resize_mode == "resize" else 1.0
        disp = disp.astype(np.float32)
        valid = np.isfinite(disp) & (disp > 0) & (disp < cfg.max_disp * scale)
        terms = [_top2_confidence(out.state, (h, w), scale, cfg.confidence_spread_px)]
        if lr is not None:
            e = lr_disagreement(disp, lr)
            if cfg.lr_threshold is not None:
                valid &= e <= cfg.lr_threshold
            terms.append(1.0 / (1.0 + (e / np.float32(cfg.lr_spread_px)) ** 2))
        if cfg.neighbourhood_spread_px is not None:
            from .sgbm import spread_confidence

            terms.append(spread_confidence(disp, valid, cfg.neighbourhood_spread_px))
        terms = [t for t in terms if t is not None]
        conf = None
        if terms:
            conf = np.where(valid, np.prod(terms, axis=0), 0.0).astype(np.float32)
        depth = disparity_to_depth(np.where(valid, disp, 0.0), frame.calib.fx,
                                   frame.calib.baseline_m)
        return DepthFrame(disparity=disp, depth_m=depth, valid=valid, confidence=conf)

    def with_config(self, **changes) -> TemporalStereoEstimator:
        """A new estimator sharing this model, with some config fields changed."""
        return TemporalStereoEstimator(replace(self.config, **changes), model=self.model)


def _top2_confidence(state, shape: tuple[int, int], scale: float,
                     spread_px: float | None) -> np.ndarray | None:
    """Per-pixel confidence from the final stage's two best candidates (HxW, or None).

    The network's disparity is p1 v1 + p2 v2 over its top-2 candidates. Two close
    candidates make a sharp answer whatever their probabilities; two far apart split the
    answer between two surfaces, wrong by about 2 p1 p2 |v1 - v2| on average if the
    probabilities are right. That expected error e (px of the frame) becomes
    1 / (1 + (e / spread_px)^2), the same scale SGBM's spread confidence uses.
    """
    import torch
    import torch.nn.functional as F

    if spread_px is None or state is None or state.past_candidates is None \
            or state.past_costs is None:
        return None
    v = state.past_candidates[:1].float()  # H/8 px
    p = torch.softmax(state.past_costs[:1].float(), dim=1)
    if v.shape[1] < 2:
        return None
    gap = (v[:, 0] - v[:, 1]).abs() * (8.0 * scale)
    err = 2.0 * p[:, 0] * p[:, 1] * gap
    conf = 1.0 / (1.0 + (err / float(spread_px)) ** 2)
    conf = F.interpolate(conf[:, None], size=shape, mode="bilinear", align_corners=False)
    return conf[0, 0].cpu().numpy().astype(np.float32)


def lr_disagreement(disp_left: np.ndarray, disp_right: np.ndarray) -> np.ndarray:
    """|d_L(x) - d_R(x - d_L(x))| per left pixel (d_R sampled linearly along the row; inf
    where x - d_L(x) falls outside the right image), float32."""
    h, w = disp_left.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - disp_left
    x0 = np.floor(xs).astype(np.int64)
    a = xs - x0
    inside = (x0 >= 0) & (x0 + 1 < w)
    x0c = np.clip(x0, 0, w - 2)
    rows = np.arange(h)[:, None]
    dr = (1 - a) * disp_right[rows, x0c] + a * disp_right[rows, x0c + 1]
    with np.errstate(invalid="ignore"):
        e = np.abs(disp_left - dr)
    return np.where(inside & np.isfinite(e), e, np.inf).astype(np.float32)
