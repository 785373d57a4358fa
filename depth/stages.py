"""The three matching stages of TemporalStereo: coarse (H/16), fine (H/8), precise (H/4)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import (
    Conv2dNA,
    Conv3dNA,
    ConvexUpsample,
    ConvTranspose2dNA,
    Factorised3d,
    Float32Conv2dNA,
    Float32ConvTranspose2d,
    Hourglass3d,
    PredictionHeads,
    StatisticalFusion,
    concat_cost_conv,
    difference_cost,
    topk_disparity,
)
from .types import StageOutput


def init_weights(module: nn.Module) -> None:
    """He-normal convs (fan = k * out), unit/zero norms; transposed convs keep the default."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            n = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def truncated_normal_offsets(n: int, sigma: float, radius: float) -> tuple[float, ...]:
    """Inverse transform sampling of N(0, sigma) truncated to [-radius, radius] at the
    quantiles (i + 0.5) / n (the paper's candidate generation, deterministic)."""
    def cdf(x: float) -> float:
        return 0.5 * (1.0 + math.erf(x / (sigma * math.sqrt(2.0))))

    lo, hi = cdf(-radius), cdf(radius)
    qs = torch.tensor([lo + (i + 0.5) / n * (hi - lo) for i in range(n)], dtype=torch.float64)
    return tuple(float(v) for v in (torch.special.ndtri(qs) * sigma))


def _init3d(cost_ch: int, c: int) -> nn.Sequential:
    return nn.Sequential(Factorised3d(cost_ch, c, bias=True), Hourglass3d(c),
                         Factorised3d(c, c, padding=2, dilation=2))


def _append_sorted(volume: torch.Tensor, candidates: torch.Tensor, extra_volume: torch.Tensor,
                   extra_candidates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Append candidates (and their feature volumes) along D and sort by candidate value."""
    cand = torch.cat([candidates, extra_candidates], dim=1)
    vol = torch.cat([volume, extra_volume], dim=2)
    # Stable, so equal candidates (e.g. the zero past ones) keep a deterministic order.
    cand, idx = torch.sort(cand, dim=1, stable=True)
    idx = idx.unsqueeze(1).expand(-1, vol.shape[1], -1, -1, -1)
    return torch.gather(vol, 2, idx), cand


class _Candidates(nn.Module):
    """Per-pixel candidates around a disparity, formed the way the released code forms them.

    With lo/hi the smallest/largest offset: ``|hi' - lo'| * (offsets - lo) / (hi - lo) +
    min(lo', hi')`` where lo' = d + lo, hi' = d + hi. Equal to d + offsets up to rounding, but
    the rounding matters: where d is within rounding of 0 the middle candidate is exactly 0.0
    and ties with the zero past candidates, and the sort along D then orders the volume like
    the released code does.
    """

    def __init__(self, offsets: tuple[float, ...]):
        super().__init__()
        lo, hi = min(offsets), max(offsets)
        span = hi - lo
        frac = [(o - lo) / span if span else 0.0 for o in offsets]
        self.lo, self.hi = float(lo), float(hi)
        self.register_buffer("fractions", torch.tensor(frac, dtype=torch.float32).view(
            1, -1, 1, 1), persistent=False)

    def forward(self, disp: torch.Tensor) -> torch.Tensor:
        d = disp.float()
        low, high = d + self.lo, d + self.hi
        return (high - low).abs() * self.fractions + torch.minimum(low, high)


class _MatchingStage(nn.Module):
    """Shared pieces: past-cost embedding, fusion, heads."""

    def _past_volume(self, past_cand: torch.Tensor | None, past_score: torch.Tensor | None,
                     like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, _, h, w = like.shape
        if past_cand is None or past_score is None:
            # No past: k candidates at disparity 0 carrying past_conv(0).
            past_cand = like.new_zeros(b, self.topk, h, w)
            past_score = like.new_zeros(b, self.topk, h, w)
        return self.past_conv(past_score.unsqueeze(1).to(like.dtype)), past_cand.to(like.dtype)

    def _decide(self, left, vol, cand, past: tuple[torch.Tensor, torch.Tensor], scale: int):
        """The past candidates appended and sorted in, then fusion, the heads, the top-k
        disparity and its convex upsampling: (upsampled disparity, the stage's output)."""
        vol, cand = _append_sorted(vol, cand, *past)
        if self.fuse is not None:
            vol = self.fuse(vol)
        score, off = self.pred_heads(vol)
        disp, _, _ = topk_disparity(score, cand, off, self.topk)
        up = self.convex_upsample(left, disp)
        return up, StageOutput(cost=-score, offset=off, candidates=cand, scale=scale)


class CoarseStage(_MatchingStage):
    """Stage 1 at H/16: integer candidates 0..n-1 with the difference cost, k past
    candidates appended, sorted; fusion, heads, top-k, convex upsampling to H/8."""

    def __init__(self, in_ch: int, c: int, n_candidates: int, topk: int = 2,
                 levels: int = 3, group: int = 8, fusion: bool = True,
                 adaptive: bool = True, delta: float = 1.0):
        super().__init__()
        self.n, self.topk, self.levels, self.group, self.c = n_candidates, topk, levels, group, c
        self.init3d = _init3d(in_ch + levels * in_ch // group, c)
        self.past_conv = Conv3dNA(1, c, 1, 1, 0)
        self.fuse = StatisticalFusion(c) if fusion else None
        self.pred_heads = PredictionHeads(c, delta, with_offset=adaptive)
        self.convex_upsample = ConvexUpsample(in_ch)
        init_weights(self)

    def forward(self, left, right, past_cand=None, past_score=None):
        b, _, h, w = left.shape
        vol = self.init3d(difference_cost(left, right, self.n, self.levels, self.group))
        cand = torch.arange(self.n, device=left.device, dtype=torch.float32)
        cand = cand.view(1, self.n, 1, 1).expand(b, self.n, h, w)
        return self._decide(left, vol, cand, self._past_volume(past_cand, past_score, cand), 16)


class FineStage(_MatchingStage):
    """Stage 2 at H/8: d + offsets, local-map disparities and k past candidates, sorted;
    concatenation cost; fusion, heads, top-k, convex upsampling to H/4."""

    def __init__(self, in_ch: int, c: int, offsets: tuple[float, ...], topk: int = 2,
                 levels: int = 3, group: int = 8, fusion: bool = True,
                 adaptive: bool = True, delta: float = 1.0):
        super().__init__()
        self.topk, self.levels, self.group, self.c = topk, levels, group, c
        self.candidates = _Candidates(offsets)
        # In the released checkpoints but never used by their forward pass.
        self.register_buffer("phi", torch.zeros(1))
        self.init3d = _init3d(2 * in_ch + levels * in_ch // group, c)
        self.past_conv = Conv3dNA(1, c, 1, 1, 0)
        self.fuse = StatisticalFusion(c) if fusion else None
        self.pred_heads = PredictionHeads(c, delta, with_offset=adaptive)
        self.convex_upsample = ConvexUpsample(in_ch)
        init_weights(self)

    def forward(self, left, right, disp_up, local_map=(), past_cand=None, past_score=None):
        cand = self.candidates(disp_up)
        if len(local_map):
            h, w = cand.shape[-2:]
            # The released rescale (m * w) / w_m moves values by an ulp even at equal sizes;
            # kept so that the sort along D sees the same candidates.
            lm = [F.interpolate(m.float() * w / m.shape[-1], size=(h, w), mode="bilinear",
                                align_corners=True) for m in local_map]
            cand = torch.cat([*lm, cand], dim=1)
        first = self.init3d[0].conv
        vol = first[1](concat_cost_conv(first[0], left, right, cand, self.levels, self.group))
        vol = self.init3d[1:](vol)
        past = self._past_volume(past_cand, past_score, cand[:, :1])
        return self._decide(left, vol, cand, past, 8)


class RGBUNet(nn.Module):
    """The precise stage's image UNet ("superpixel" upsampling, ReLU throughout).

    encode: 3 -> c (stride 2, ``spx2``) -> cout (stride 2, ``spx4``);
    decode: fuse(128 = FPN + spx4) -> c -> c, deconv x2, concat spx2, conv, deconv x2 -> 9
    logits at full resolution; the H/4 disparity's 3x3 neighbourhoods, resized x4 with values
    x4, are mixed by softmax over those 9.
    """

    def __init__(self, c: int = 32, cout: int = 64):
        super().__init__()
        self.conv2 = nn.Sequential(Float32Conv2dNA(3, c, 3, 2, 1, act="relu"),  # the image
                                   Conv2dNA(c, c, 3, 1, 1, act="relu"))
        self.conv4 = nn.Sequential(Conv2dNA(c, cout, 3, 2, 1, act="relu"),
                                   Conv2dNA(cout, cout, 3, 1, 1, act="relu"))
        self.fuse = nn.Sequential(Conv2dNA(2 * cout, c, 3, 1, 1, act="relu"),
                                  Conv2dNA(c, c, 3, 1, 1, act="relu"))
        self.deconv4 = ConvTranspose2dNA(c, c, 4, 2, 1, bias=True, act="relu")
        self.concat = Conv2dNA(2 * c, c, 3, 1, 1, act="relu")
        self.deconv2 = Float32ConvTranspose2d(c, 9, 4, 2, 1)  # softmax logits: float32

    def encode(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        spx2 = self.conv2(img)
        return spx2, self.conv4(spx2)

    def decode(self, disp: torch.Tensor, feat: torch.Tensor, spx2: torch.Tensor) -> torch.Tensor:
        f = self.deconv4(self.fuse(feat))
        mask = torch.softmax(self.deconv2(self.concat(torch.cat([f, spx2], dim=1))), dim=1)
        b, _, h, w = mask.shape
        dh, dw = disp.shape[-2:]
        nb = F.unfold(disp, kernel_size=3, padding=1).view(b, 9, dh, dw)
        nb = F.interpolate(nb * (w / dw), size=(h, w), mode="bilinear", align_corners=True)
        return (nb * mask).sum(dim=1, keepdim=True)


class PreciseStage(nn.Module):
    """Stage 3 at H/4: features concat(FPN, spx4); d + offsets; concatenation cost; heads,
    top-k; superpixel upsampling to full resolution. No fusion, past costs or local map."""

    def __init__(self, in_ch: int, c: int, offsets: tuple[float, ...], unet_channels: int = 32,
                 topk: int = 2, levels: int = 3, group: int = 8, adaptive: bool = True,
                 delta: float = 1.0):
        super().__init__()
        self.topk, self.levels, self.group = topk, levels, group
        self.candidates = _Candidates(offsets)
        feat = 2 * in_ch
        self.init3d = _init3d(2 * feat + levels * feat // group, c)
        self.pred_heads = PredictionHeads(c, delta, with_offset=adaptive)
        self.refinement = RGBUNet(unet_channels, in_ch)
        init_weights(self)

    def forward(self, left, right, disp_up, left_img, right_img):
        spx2l, spx4l = self.refinement.encode(left_img)
        _, spx4r = self.refinement.encode(right_img)
        left = torch.cat([left, spx4l], dim=1)
        right = torch.cat([right, spx4r], dim=1)
        cand = self.candidates(disp_up)
        first = self.init3d[0].conv
        vol = first[1](concat_cost_conv(first[0], left, right, cand, self.levels, self.group))
        vol = self.init3d[1:](vol)
        score, off = self.pred_heads(vol)
        disp, top_vals, top_score = topk_disparity(score, cand, off, self.topk)
        full = self.refinement.decode(disp, left, spx2l)
        stage = StageOutput(cost=-score, offset=off, candidates=cand, scale=4)
        return full, disp, stage, top_vals, top_score
