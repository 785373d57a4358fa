"""Online self-supervised adaptation of TemporalStereo while mapping (``tsmap run --adapt``).

A mapping run sees the very scene it maps, pair after pair. Every ``every``-th frame the
network's own forward pass for that frame (temporal mode, the state it was given) is run
with gradients, and one optimiser step is taken on a loss that needs no ground truth:

* photometric: the right image warped into the left view by each of the network's
  full-resolution disparities, alpha (1 - SSIM) / 2 + (1 - alpha) |L1| per pixel (alpha 0.85,
  3x3 SSIM), averaged over the pixels whose match is visible: inside the right image and
  not occluded, a pixel being occluded when a pixel to its right with a larger disparity
  lands at or left of its match;
* edge-aware smoothness of the mean-normalised disparity (gradients damped by the image's);
* SGBM's confident disparities (left-right checked, confidence at least
  ``proxy_confidence``) as sparse proxy labels (smooth L1), as Tonioni et al. (ICCV 2017)
  use classical stereo (``proxy``, on by default: without them the photometric optimum
  pulls trained weights away from what supervised training found).

The frame's disparity is the one computed before the step, so the map is never fed by
weights that saw the frame's own loss. ``train`` picks what is updated: only the cost
aggregation (the default: the trunk then needs no backward pass, as MADNet trains one module
at a time to keep the cost down), or the whole network.

Guard against collapse: the photometric loss is averaged over windows of ``guard_window``
adapted frames; the weights at the end of each window that did not rise more than
``guard_rise`` over the last good window are kept as the good ones. A window that rose
more restores them (and the optimiser's state), is logged, and is listed in
``fallbacks``; its level becomes the reference, so a scene that is simply harder is not
rejected forever.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import time
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError

log = logging.getLogger(__name__)

@dataclass
class AdaptConfig:
    """How ``--adapt`` updates the network while mapping."""

    # --- user settings
    enabled: bool = False
    """Adapt the network online (``tsmap run --adapt``)."""
    every: int = 6
    """Take a step on every ``every``-th frame (1 = every frame)."""
    lr: float = 3e-4
    """Adam learning rate, chosen for the aggregation with proxy labels, which 1e-3 adapted
    worse (docs/experiments/online-adaptation.md)."""
    train: Literal["all", "aggregation"] = "aggregation"
    """What is updated: 'all' or 'aggregation' (the cost-volume stages; no trunk backward).
    With proxy labels the aggregation adapts as well as the whole network at well under its
    time a frame."""

    # --- advanced
    ssim_alpha: float = 0.85
    """Weight of the SSIM term against the L1 term of the photometric loss."""
    smoothness: float = 0.05
    """Weight of the edge-aware smoothness of the mean-normalised disparity."""
    proxy: float = 1.0
    """Weight of SGBM's confident disparities as proxy labels (0: photometric only). With
    trained weights the photometric loss alone moves them away from what supervised training
    found; SGBM's confident pixels are sub-pixel precise where the network is not, and with
    them as labels adaptation helps (a larger weight does no better)."""
    proxy_confidence: float = 0.5
    """SGBM confidence a pixel needs to be a proxy label."""
    levels: int = 2
    """How many of the full-resolution disparities [final, precise, fine, coarse] the
    photometric loss and the proxy labels supervise: the precise stage beside the final one
    helps for little step time, all four hardly more at twice it."""
    warmup: int = 5
    """Steps taken on the first frame before its disparity is computed (test-time training:
    the run's first frames are then not left to the unadapted weights). 5 steps gain about
    what 10 do, and the steps are the larger part of the time on a short drive
    (docs/experiments/online-adaptation.md has each setting's measurement)."""
    compare: bool = True
    """On a source with ground truth (LiDAR, the synthetic world): also run the initial
    weights, frozen, on every frame, for the error before and after adaptation, frame by
    frame (metrics.json, the report). Timed apart from the run's stages."""
    guard_window: int = 5
    """Adapted frames per guard window."""
    guard_rise: float = 0.25
    """Relative rise of a window's mean photometric loss that restores the last good weights."""

    def __post_init__(self) -> None:
        check_literals(self)
        if int(self.warmup) < 0:
            raise ConfigError.field("warmup", self.warmup, "an integer >= 0")
        self.warmup = int(self.warmup)
        for name in ("every", "guard_window"):
            if int(getattr(self, name)) < 1:
                raise ConfigError.field(name, getattr(self, name), "an integer >= 1")
            setattr(self, name, int(getattr(self, name)))
        if not self.lr > 0:
            raise ConfigError.field("lr", self.lr, "a positive learning rate")
        for name in ("smoothness", "proxy", "guard_rise"):
            if not getattr(self, name) >= 0:
                raise ConfigError.field(name, getattr(self, name), ">= 0")
        if not 1 <= int(self.levels) <= 4:
            raise ConfigError.field("levels", self.levels, "1..4")
        self.levels = int(self.levels)
        if not 0 <= self.ssim_alpha <= 1:
            raise ConfigError.field("ssim_alpha", self.ssim_alpha, "0..1")


# ----------------------------------------------------------------------------- losses
def warp_right_to_left(right, disp):
    """The right image (Bx3xHxW) sampled at x - d for every left pixel (disp Bx1xHxW, px)."""
    import torch
    import torch.nn.functional as F

    B, _, H, W = right.shape
    xs = torch.arange(W, device=disp.device, dtype=disp.dtype).view(1, 1, W)
    ys = torch.arange(H, device=disp.device, dtype=disp.dtype).view(1, H, 1)
    x = xs - disp[:, 0]
    grid = torch.stack([(2 * x + 1) / W - 1, ((2 * ys + 1) / H - 1).expand_as(x)], dim=-1)
    return F.grid_sample(right, grid, mode="bilinear", padding_mode="border",
                         align_corners=False)


def visible_mask(disp, margin: float = 0.5):
    """Left pixels whose match x - d lies inside the right image and is not hidden by a
    pixel to their right landing within ``margin`` px of it or further left (Bx1xHxW bool,
    from a disparity the caller detached). A neighbour on a surface whose disparity grows
    by less than 1 - margin px per column does not hide a pixel."""
    import torch

    W = disp.shape[-1]
    xs = torch.arange(W, device=disp.device, dtype=disp.dtype).view(1, 1, 1, W)
    target = xs - disp
    # min over x' > x of x' - d(x'): a suffix minimum, shifted one pixel to exclude x itself.
    suffix = torch.flip(torch.cummin(torch.flip(target, [-1]), dim=-1).values, [-1])
    right_of = torch.cat([suffix[..., 1:], torch.full_like(suffix[..., :1], float("inf"))],
                         dim=-1)
    return (target >= 0) & (right_of >= target + margin)


def _box_mean(t):
    """Means over 3x3 windows of ``t`` (BxCxHxW) reflected at the border, as a depthwise
    convolution, which on the CPU is faster than avg_pool2d at stride 1, forward and backward
    (docs/experiments/online-adaptation.md)."""
    import torch.nn.functional as F

    C = t.shape[1]
    kernel = t.new_full((C, 1, 3, 3), 1.0 / 9.0)
    return F.conv2d(F.pad(t, (1, 1, 1, 1), mode="reflect"), kernel, groups=C)


def image_moments(a):
    """Local mean and variance of ``a`` over 3x3 windows (what SSIM needs of the left image,
    the same for every disparity it is compared with)."""
    import torch

    C = a.shape[1]
    m = _box_mean(torch.cat([a, a * a], dim=1))
    mu = m[:, :C]
    return mu, m[:, C:] - mu * mu


def ssim_distance(a, b, a_moments=None):
    """(1 - SSIM) / 2 per pixel over 3x3 windows (Bx3xHxW in, Bx3xHxW out, 0..1);
    ``a_moments``: ``image_moments(a)`` if already computed."""
    import torch

    c1, c2 = 0.01 ** 2, 0.03 ** 2
    C = a.shape[1]
    mu_a, var_a = a_moments if a_moments is not None else image_moments(a)
    m = _box_mean(torch.cat([b, b * b, a * b], dim=1))
    mu_b = m[:, :C]
    var_b = m[:, C:2 * C] - mu_b * mu_b
    cov = m[:, 2 * C:] - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * cov + c2)
    den = (mu_a * mu_a + mu_b * mu_b + c1) * (var_a + var_b + c2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_error(left, right, disp, alpha: float, left_moments=None):
    """Per-pixel alpha (1 - SSIM) / 2 + (1 - alpha) |L1| of ``left`` against the warped
    ``right`` (Bx1xHxW), images in 0..1; ``left_moments``: ``image_moments(left)``."""
    warped = warp_right_to_left(right, disp)
    l1 = (left - warped).abs().mean(1, keepdim=True)
    if alpha == 0:
        return l1
    return alpha * ssim_distance(left, warped, left_moments).mean(1, keepdim=True) + \
        (1 - alpha) * l1


def smoothness_loss(disp, image):
    """Edge-aware first-order smoothness of disp / mean(disp) (Monodepth's form)."""
    import torch

    d = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-3)
    dx = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy = (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def self_supervised_loss(disparities, left, right, cfg: AdaptConfig, proxy=None,
                         proxy_valid=None):
    """The adaptation loss over the full-resolution disparities [final, precise, fine,
    coarse] (each Bx1xHxW, px), and its parts as floats.

    Each disparity's photometric error is averaged over the pixels the final disparity
    shows visible, with the training loss's weights (2, 1, 0.7, 0.5) normalised to the
    final one. ``proxy``/``proxy_valid`` (Bx1xHxW) add smooth-L1 proxy labels on every
    disparity given, with the same weights.
    """
    import torch
    import torch.nn.functional as F

    from .losses import LossWeights

    weights = LossWeights().disparity
    with torch.no_grad():
        mask = visible_mask(disparities[0].detach().float()).float()
        moments = image_moments(left) if cfg.ssim_alpha > 0 else None
    denom = mask.sum().clamp_min(1.0)
    photo = left.new_zeros(())
    photo_final = None
    for w, d in zip(weights, disparities, strict=False):
        err = photometric_error(left, right, d.float(), cfg.ssim_alpha, moments)
        term = (err * mask).sum() / denom
        photo_final = term if photo_final is None else photo_final
        photo = photo + (w / weights[0]) * term
    smooth = smoothness_loss(disparities[0].float(), left)
    total = photo + cfg.smoothness * smooth
    parts = {"photometric": float(photo_final.detach()), "smoothness": float(smooth.detach())}
    if proxy is not None and cfg.proxy > 0 and proxy_valid is not None:
        m = proxy_valid.float()
        denom_p = m.sum().clamp_min(1.0)
        prox = left.new_zeros(())
        prox_final = None
        for w, d in zip(weights, disparities, strict=False):
            err = F.smooth_l1_loss(d.float(), proxy, reduction="none")
            term = (err * m).sum() / denom_p
            prox_final = term if prox_final is None else prox_final
            prox = prox + (w / weights[0]) * term
        total = total + cfg.proxy * prox
        parts["proxy"] = float(prox_final.detach())
    parts["total"] = float(total.detach())
    return total, parts


# ---------------------------------------------------------------------------- adapter
def _detach_state(state) -> None:
    """Cut a StereoState computed with gradients from its graph (in place)."""
    import torch

    if state is None:
        return
    for name, value in vars(state).items():
        if isinstance(value, torch.Tensor):
            setattr(state, name, value.detach())
        elif isinstance(value, list) and value and isinstance(value[0], torch.Tensor):
            setattr(state, name, [v.detach() for v in value])


@dataclass
class AdaptRecord:
    """One adapted frame."""

    index: int
    loss: dict
    ms: float


@dataclass
class _Guard:
    losses: list = field(default_factory=list)
    reference: float | None = None
    good_weights: dict | None = None
    good_optim: dict | None = None
    good_frame: int | None = None


class OnlineAdapter:
    """Learns from the pairs a run maps.

    ``model``: the network as loaded (eval mode, BatchNorm kept: its affine parameters keep
    the convolutions' weights on the scale Adam's steps suit; trained on folded weights the
    bundled network fell apart within its warm-up): the fp32 master weights the optimiser
    updates, and what ``save_checkpoint`` writes. ``inference_model``: the prepared copy the
    estimator runs (BatchNorm folded, convolution weights cast for bf16), refolded in place
    from the master after every step.
    """

    def __init__(self, model, config: AdaptConfig, device, precision: str, sgbm=None):
        import torch

        self.model = model.to(device).eval()
        self.config = cfg = config
        self.device = torch.device(device)
        self.precision = precision
        self.sgbm = sgbm if cfg.proxy > 0 else None
        for p in self.model.parameters():
            p.requires_grad_(False)
        part = self.model if cfg.train == "all" else self.model.aggregation
        self.params = [p for p in part.parameters() if p.is_floating_point()]
        for p in self.params:
            p.requires_grad_(True)
        self.optim = torch.optim.Adam(self.params, lr=cfg.lr)
        self.frames_seen = 0
        self.steps = 0
        self.warmed_up = config.warmup == 0
        self.paused = False
        self.records: list[AdaptRecord] = []
        self.fallbacks: list[dict] = []
        self.guard = _Guard()
        self._snapshot(None)
        self._folded: list = []
        self.inference_model = self._prepared(self._folded)
        self.initial_inference_model = self._prepared() if cfg.compare else None
        """The initial weights, prepared and never updated (the 'before' of a comparison)."""

    def _prepared(self, folded: list | None = None):
        """A copy of the master weights prepared for inference; ``folded`` receives what
        ``fold_batchnorm`` folded (for ``refold``)."""
        import torch

        from .precision import PREPARED_ATTR, _cast_conv_weights, fold_batchnorm, to_channels_last

        m = copy.deepcopy(self.model)
        for p in m.parameters():
            p.requires_grad_(False)
        if fold_batchnorm(m, folded):
            raise ValueError("some BatchNorm layers could not be folded")
        to_channels_last(m)
        if self.precision != "fp32":
            _cast_conv_weights(m, torch.bfloat16 if self.precision == "bf16" else torch.float16)
        setattr(m, PREPARED_ATTR, self.precision)
        return m

    def _refresh(self) -> None:
        """The master's weights into ``inference_model`` (refolded, cast; no rebuild)."""
        from .precision import refold

        refold(self.inference_model, self.model, self._folded)

    def load_weights(self, model) -> None:
        """Continue from ``model``'s weights (the same architecture, e.g. the ``adapted.pt``
        of an earlier part of the run)."""
        import torch

        with torch.no_grad():
            for name, t in model.state_dict().items():
                self.model.state_dict()[name].copy_(t)
        self._refresh()

    def wants(self, index: int | None = None) -> bool:
        """Whether the frame about to be processed is adapted on (counts it). Never while
        ``paused`` (a resumed run re-reading its last saved frame), nor for a frame with
        ``index`` already stepped on (a run that stopped after that frame's step and before
        the frame was saved, then resumed)."""
        if self.paused:
            return False
        position = self.frames_seen
        self.frames_seen += 1
        if index is not None and any(r.index == index for r in self.records[-2:]):
            return False
        return position % self.config.every == 0

    def _proxy(self, frame, size):
        """SGBM's confident disparities at network resolution (1x1xHxW, 0 = none), or None."""
        import torch
        import torch.nn.functional as F

        if self.sgbm is None:
            return None
        pd = self.sgbm(frame)
        if pd is None:
            return None
        keep = pd.valid
        if pd.confidence is not None:
            keep = keep & (pd.confidence >= self.config.proxy_confidence)
        d = torch.from_numpy(np.where(keep, pd.disparity, 0).astype(np.float32))
        d = d.to(self.device)[None, None]
        H, W = size
        h, w = d.shape[-2:]
        if (h, w) != (H, W):
            # Nearest keeps holes as holes; the values follow the width ratio.
            d = F.interpolate(d, size=(H, W), mode="nearest") * (W / w)
        return d

    @contextlib.contextmanager
    def prepared_trunk(self, once: bool = False):
        """While only the aggregation is trained, the master runs the prepared trunk
        (BatchNorm folded, weights cast: the features every other frame gets; the master's
        own trunk under autocast costs about twice as much and no gradient reaches it).
        ``once``: its features computed once (the warm-up steps see one pair). A trunk
        being trained runs as it is."""
        trunk = self.model.backbone
        if any(p.requires_grad for p in trunk.parameters()):
            yield
            return
        prepared = self.inference_model.backbone
        memo: list = []

        def forward(x, caches=None):
            if not once:
                return prepared(x, caches)
            if not memo:
                memo.append(prepared(x, caches))
            return memo[0]

        trunk.forward = forward
        try:
            yield
        finally:
            trunk.__dict__.pop("forward", None)

    def warm_up(self, left, right, frame) -> float:
        """``warmup`` steps on the single pair ``left``/``right`` (the run's first frame,
        before its disparity is computed); returns the milliseconds spent."""
        import torch

        from .precision import autocast

        t0 = time.perf_counter()
        proxy = self._proxy(frame, tuple(left.shape[-2:]))  # one pair: SGBM once
        with self.prepared_trunk(once=True):
            for _ in range(self.config.warmup):
                with torch.enable_grad():
                    with autocast(self.device, self.precision):
                        out = self.model(left, right, intermediate=True)
                    self._update(out, left, right, proxy)
        self._refresh()
        self.warmed_up = True
        return (time.perf_counter() - t0) * 1e3

    def _update(self, out, left, right, proxy) -> dict:
        """One optimiser step; ``proxy``: the labels of ``_proxy`` (or None)."""
        import torch

        disps = [d.float() for d in out.disparities[:self.config.levels]]
        total, parts = self_supervised_loss(disps, left, right, self.config, proxy,
                                            None if proxy is None else proxy > 0)
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        out.disparities = out.stages = None
        _detach_state(out.state)
        finite = all(torch.isfinite(p.grad).all() for p in self.params if p.grad is not None)
        if finite and np.isfinite(parts["total"]):
            self.optim.step()
        else:
            parts["skipped"] = 1.0
        self.steps += 1
        return parts

    # ----------------------------------------------------------------- one step
    def step(self, out, left, right, frame) -> AdaptRecord:
        """One optimiser step on the self-supervised loss of ``out``, the frame's forward
        through ``model`` with gradients and intermediate outputs (``left``/``right``: the
        network inputs, 1x3xHxW in 0..1). The state in ``out`` is cut from the graph."""
        t0 = time.perf_counter()
        parts = self._update(out, left, right, self._proxy(frame, tuple(left.shape[-2:])))
        rec = AdaptRecord(index=int(frame.index), loss=parts, ms=0.0)
        self.records.append(rec)
        self._guard(rec)
        self._refresh()
        rec.ms = (time.perf_counter() - t0) * 1e3
        return rec

    # ----------------------------------------------------------------- collapse guard
    def _snapshot(self, frame: int | None) -> None:
        g = self.guard
        g.good_weights = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        g.good_optim = copy.deepcopy(self.optim.state_dict())
        g.good_frame = frame

    def _guard(self, rec: AdaptRecord) -> None:
        g = self.guard
        g.losses.append(rec.loss["photometric"])
        if len(g.losses) < self.config.guard_window:
            return
        mean = float(np.mean(g.losses))
        first, last = self.records[-len(g.losses)].index, rec.index
        g.losses = []
        if g.reference is not None and mean > g.reference * (1 + self.config.guard_rise):
            self.model.load_state_dict(g.good_weights)
            self.optim.load_state_dict(g.good_optim)
            back = "the initial weights" if g.good_frame is None else \
                f"the weights after frame {g.good_frame}"
            msg = (f"adapt: photometric loss rose from {g.reference:.4f} to {mean:.4f} over "
                   f"frames {first}-{last}; restored {back}")
            log.warning(msg)
            self.fallbacks.append({"frames": [first, last], "from": g.reference, "to": mean,
                                   "restored_frame": g.good_frame, "message": msg})
            g.reference = mean
            return
        g.reference = mean
        self._snapshot(last)

    # ----------------------------------------------------------------- summary, state
    def summary(self) -> dict:
        """What metrics.json records about the adaptation."""
        recs = self.records
        photo = [r.loss["photometric"] for r in recs]
        return {
            "config": {f.name: getattr(self.config, f.name) for f in fields(self.config)},
            "frames_adapted": len(recs),
            "ms_per_step_median": float(np.median([r.ms for r in recs])) if recs else None,
            "photometric_first": photo[0] if photo else None,
            "photometric_last": photo[-1] if photo else None,
            "photometric_first_window": float(np.mean(photo[:5])) if photo else None,
            "photometric_last_window": float(np.mean(photo[-5:])) if photo else None,
            "fallbacks": self.fallbacks,
            "parameters_trained": int(sum(p.numel() for p in self.params)),
        }

    def state(self) -> dict:
        """Everything a resume needs beyond the weights file."""
        g = self.guard
        return {"optim": self.optim.state_dict(), "frames_seen": self.frames_seen,
                "steps": self.steps,
                "records": [(r.index, r.loss, r.ms) for r in self.records],
                "fallbacks": self.fallbacks, "guard_losses": g.losses,
                "guard_reference": g.reference, "good_frame": g.good_frame}

    def load_state(self, state: dict) -> None:
        """Continue from ``state()`` of an earlier run (the model already holds its weights)."""
        self.optim.load_state_dict(state["optim"])
        self.frames_seen = int(state["frames_seen"])
        self.steps = int(state["steps"])
        self.records = [AdaptRecord(int(i), dict(loss), float(ms))
                        for i, loss, ms in state["records"]]
        self.fallbacks = list(state["fallbacks"])
        g = self.guard
        g.losses = list(state["guard_losses"])
        g.reference = state["guard_reference"]
        self._snapshot(state["good_frame"])
