"""Building blocks of TemporalStereo: conv+norm+act layers, 3D aggregation, cost volumes,
disparity regression and upsampling.

Layer classes are named and nested so their state_dict names equal the released checkpoint's
(a conv owns its BatchNorm as ``.norm``; factorised convs are ``.conv.0`` / ``.conv.1``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "Conv2dNA", "Conv3dNA", "ConvTranspose2dNA", "ConvTranspose3dNA", "Factorised3d",
    "FactorisedTranspose3d", "Hourglass3d", "StatisticalFusion", "PredictionHeads",
    "ConvexUpsample", "difference_cost", "concat_cost", "groupwise_cost", "multi_level_cost",
    "warp_right", "topk_disparity",
]


def _act(name: str | None) -> nn.Module | None:
    if name is None:
        return None
    if name == "silu":
        return nn.SiLU(inplace=True)
    if name == "relu":
        return nn.ReLU(inplace=True)
    raise ValueError(f"activation {name!r}: expected 'silu', 'relu' or None")


class _NormAct:
    """Mixin: run the wrapped convolution, then its optional ``.norm`` and activation."""

    norm: nn.Module | None
    act: nn.Module | None

    def _setup(self, bn: type[nn.Module] | None, channels: int, act: str | None) -> None:
        self.norm = bn(channels) if bn is not None else None
        self.act = _act(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = super().forward(x)  # type: ignore[misc]
        if self.norm is not None:
            x = self.norm(x)
        if self.act is not None:
            x = self.act(x)
        return x


class Conv2dNA(_NormAct, nn.Conv2d):
    """Conv2d with an optional BatchNorm2d child ``.norm`` and activation."""

    def __init__(self, cin, cout, kernel_size, stride=1, padding=0, dilation=1, bias=False,
                 norm=True, act: str | None = "silu"):
        nn.Conv2d.__init__(self, cin, cout, kernel_size, stride, padding, dilation, bias=bias)
        self._setup(nn.BatchNorm2d if norm else None, cout, act)


def _planar(kernel: tuple[int, ...]) -> str | None:
    """'hw' for (1, k, k) kernels, 'd' for (k, 1, 1) ones, None otherwise."""
    if kernel[0] == 1:
        return "hw"
    if kernel[1] == 1 and kernel[2] == 1:
        return "d"
    return None


def _to_hw(x: torch.Tensor) -> torch.Tensor:
    b, c, d, h, w = x.shape
    return x.transpose(1, 2).reshape(b * d, c, h, w)


def _from_hw(y: torch.Tensor, b: int) -> torch.Tensor:
    bd, c, h, w = y.shape
    return y.reshape(b, bd // b, c, h, w).transpose(1, 2)


class Conv3dNA(_NormAct, nn.Conv3d):
    """Conv3d with an optional BatchNorm3d child ``.norm`` and activation.

    Every 3D conv of TemporalStereo is planar, (1, k, k) or (k, 1, 1): it runs as the
    equivalent 2D convolution (D folded into the batch, or H*W folded into the width), which
    uses the fast 2D kernels on CPU (PyTorch's 3D CPU paths are the slow reference ones in
    training) and gives identical results.
    """

    def __init__(self, cin, cout, kernel_size, stride=1, padding=0, dilation=1, bias=False,
                 norm=True, act: str | None = "silu"):
        nn.Conv3d.__init__(self, cin, cout, kernel_size, stride, padding, dilation, bias=bias)
        self._setup(nn.BatchNorm3d if norm else None, cout, act)

    def _conv_forward(self, x, weight, bias):
        plane = _planar(self.kernel_size) if self.padding_mode == "zeros" else None
        if plane == "hw" and self.stride[0] == 1 and self.padding[0] == 0:
            y = F.conv2d(_to_hw(x), weight[:, :, 0], bias, self.stride[1:], self.padding[1:],
                         self.dilation[1:], self.groups)
            return _from_hw(y, x.shape[0])
        if plane == "d" and self.stride[1:] == (1, 1) and self.padding[1:] == (0, 0):
            b, c, d, h, w = x.shape
            y = F.conv2d(x.reshape(b, c, d, h * w), weight[..., 0], bias,
                         (self.stride[0], 1), (self.padding[0], 0), (self.dilation[0], 1),
                         self.groups)
            return y.reshape(b, y.shape[1], y.shape[2], h, w)
        return super()._conv_forward(x, weight, bias)


class ConvTranspose2dNA(_NormAct, nn.ConvTranspose2d):
    """ConvTranspose2d with an optional BatchNorm2d child ``.norm`` and activation."""

    def __init__(self, cin, cout, kernel_size, stride=1, padding=0, output_padding=0,
                 bias=True, norm=True, act: str | None = "silu"):
        nn.ConvTranspose2d.__init__(self, cin, cout, kernel_size, stride, padding,
                                    output_padding, bias=bias)
        self._setup(nn.BatchNorm2d if norm else None, cout, act)


class ConvTranspose3dPlanar(nn.ConvTranspose3d):
    """ConvTranspose3d whose planar kernels run as the equivalent 2D transposed conv."""

    def planar_forward(self, x: torch.Tensor) -> torch.Tensor:
        plane = _planar(self.kernel_size)
        if plane == "hw" and self.stride[0] == 1 and self.padding[0] == 0 \
                and self.output_padding[0] == 0 and self.dilation == (1, 1, 1):
            y = F.conv_transpose2d(_to_hw(x), self.weight[:, :, 0], self.bias, self.stride[1:],
                                   self.padding[1:], self.output_padding[1:], self.groups)
            return _from_hw(y, x.shape[0])
        if plane == "d" and self.stride[1:] == (1, 1) and self.padding[1:] == (0, 0) \
                and self.output_padding[1:] == (0, 0) and self.dilation == (1, 1, 1):
            b, c, d, h, w = x.shape
            y = F.conv_transpose2d(x.reshape(b, c, d, h * w), self.weight[..., 0], self.bias,
                                   (self.stride[0], 1), (self.padding[0], 0),
                                   (self.output_padding[0], 0), self.groups)
            return y.reshape(b, y.shape[1], y.shape[2], h, w)
        return nn.ConvTranspose3d.forward(self, x)


class ConvTranspose3dNA(ConvTranspose3dPlanar):
    """ConvTranspose3d with an optional BatchNorm3d child ``.norm`` and activation."""

    def __init__(self, cin, cout, kernel_size, stride=1, padding=0, output_padding=0,
                 bias=False, norm=True, act: str | None = "silu"):
        nn.ConvTranspose3d.__init__(self, cin, cout, kernel_size, stride, padding,
                                    output_padding, bias=bias)
        self.norm = nn.BatchNorm3d(cout) if norm else None
        self.act = _act(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.planar_forward(x)
        if self.norm is not None:
            x = self.norm(x)
        if self.act is not None:
            x = self.act(x)
        return x


class Factorised3d(nn.Module):
    """A k^3 conv factorised as (1,k,k) then (k,1,1), each with BatchNorm3d + activation.

    Stride and dilation split the same way (spatial in the first, disparity in the second).
    """

    def __init__(self, cin, cout, k=3, stride=1, padding=1, dilation=1, bias=False,
                 act: str | None = "silu"):
        super().__init__()
        self.conv = nn.Sequential(
            Conv3dNA(cin, cout, (1, k, k), (1, stride, stride), (0, padding, padding),
                     (1, dilation, dilation), bias=bias, act=act),
            Conv3dNA(cout, cout, (k, 1, 1), (stride, 1, 1), (padding, 0, 0),
                     (dilation, 1, 1), bias=bias, act=act),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class FactorisedTranspose3d(nn.Module):
    """Transposed counterpart of Factorised3d (used for the hourglass' upsampling)."""

    def __init__(self, cin, cout, k=3, stride=2, padding=1, output_padding=1,
                 act: str | None = None):
        super().__init__()
        self.conv = nn.Sequential(
            ConvTranspose3dNA(cin, cout, (1, k, k), (1, stride, stride), (0, padding, padding),
                              (0, output_padding, output_padding), act=act),
            ConvTranspose3dNA(cout, cout, (k, 1, 1), (stride, 1, 1), (padding, 0, 0),
                              (output_padding, 0, 0), act=act),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Hourglass3d(nn.Module):
    """Two stride-2 factorised downsamplings (C -> 2C -> 2C) and two transposed ups back,
    each resized (trilinear, align_corners) to its skip's size, plus factorised shortcuts."""

    def __init__(self, c: int):
        super().__init__()
        c2 = 2 * c
        self.conv1 = Factorised3d(c, c2, stride=2)
        self.conv2 = Factorised3d(c2, c2)
        self.conv3 = Factorised3d(c2, c2, stride=2)
        self.conv4 = Factorised3d(c2, c2, act=None)
        self.conv5 = FactorisedTranspose3d(c2, c2)
        self.conv6 = FactorisedTranspose3d(c2, c)
        self.shortcut5 = Factorised3d(c2, c2, act=None)
        self.shortcut6 = Factorised3d(c, c, act=None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pre = self.conv2(self.conv1(x))
        out = F.silu(self.conv4(self.conv3(pre)))
        out = F.interpolate(self.conv5(out), size=pre.shape[-3:], mode="trilinear",
                            align_corners=True)
        out = F.silu(out + self.shortcut5(pre))
        out = F.interpolate(self.conv6(out), size=x.shape[-3:], mode="trilinear",
                            align_corners=True)
        return F.silu(out + self.shortcut6(x))


class StatisticalFusion(nn.Module):
    """concat[x, conv(5,1,1)(x), avgpool5^3(x), maxpool5^3(x)] -> factorised conv 4C -> C."""

    def __init__(self, c: int):
        super().__init__()
        self.conv_5x5 = Conv3dNA(c, c, (5, 1, 1), 1, (2, 0, 0))
        self.conv_fuse = Factorised3d(4 * c, c, act=None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv_fuse(torch.cat([
            x, self.conv_5x5(x),
            F.avg_pool3d(x, kernel_size=5, stride=1, padding=2),
            F.max_pool3d(x, kernel_size=5, stride=1, padding=2),
        ], dim=1))


class PredictionHeads(nn.Module):
    """Cost and offset heads: Conv3d (3,1,1)+BN+SiLU then Conv3d (1,3,3) C -> 1, no bias.

    Returns (score, offset), both B x D x H x W; score is the raw head output (higher =
    better), offset = tanh(x / 100) * delta, or zeros without the offset head.
    """

    def __init__(self, c: int, delta: float = 1.0, with_offset: bool = True):
        super().__init__()
        self.delta = float(delta)

        def head() -> nn.Sequential:
            return nn.Sequential(Conv3dNA(c, c, (3, 1, 1), 1, (1, 0, 0)),
                                 Conv3dNA(c, 1, (1, 3, 3), 1, (0, 1, 1), norm=False, act=None))

        self.cost_head = head()
        self.off_head = head() if with_offset else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        score = self.cost_head(x).squeeze(1)
        if self.off_head is None:
            return score, torch.zeros_like(score)
        off = torch.tanh(self.off_head(x).squeeze(1) / 100.0) * self.delta
        return score, off


class ConvexUpsample(nn.Module):
    """x2 convex upsampling: each fine pixel is a softmax-weighted mix of the 3x3 coarse
    neighbours (values x2); the weights come from the stage's left features."""

    def __init__(self, cin: int, factor: int = 2, window: int = 3):
        super().__init__()
        self.factor, self.window = factor, window
        self.mask = nn.Sequential(
            nn.Conv2d(cin, 64, 3, 1, 1, bias=True), nn.BatchNorm2d(64), nn.SiLU(inplace=True),
            nn.Conv2d(64, window * window * factor * factor, 1, 1, 0, bias=True),
        )

    def forward(self, feat: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
        return convex_combine(self.mask(feat), disp, self.factor, self.window)


def convex_combine(mask: torch.Tensor, disp: torch.Tensor, factor: int = 2,
                   window: int = 3) -> torch.Tensor:
    """Upsample ``disp`` (B x 1 x h x w) by ``factor`` with logits ``mask`` (B x w^2 f^2 x h x w,
    channel = neighbour * f^2 + row * f + col); values scale by ``factor``."""
    b, _, h, w = disp.shape
    m = torch.softmax(mask.view(b, 1, window * window, factor, factor, h, w), dim=2)
    nb = F.unfold(disp * factor, kernel_size=window, padding=window // 2)
    nb = nb.view(b, 1, window * window, 1, 1, h, w)
    up = (m * nb).sum(dim=2)  # b, 1, f, f, h, w
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 1, h * factor, w * factor)


# ----------------------------------------------------------------------------- cost volumes

def warp_right(right: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """Sample right features at x - d for every candidate: B x C x D x H x W.

    Bilinear, zero padding, pixel centres at integers (align_corners=True), as a single 2D
    grid_sample over a D*H-row grid (no D-fold copy of the input).
    """
    b, c, h, w = right.shape
    d = candidates.shape[1]
    # Sampling positions in float32 even under autocast: bf16 cannot address pixels of a
    # few-hundred-pixel-wide map.
    xs = torch.arange(w, device=right.device, dtype=torch.float32).view(1, 1, 1, w)
    ys = torch.arange(h, device=right.device, dtype=torch.float32).view(1, 1, h, 1)
    gx = (xs - candidates.float()) * (2.0 / max(w - 1, 1)) - 1.0
    gy = (ys * (2.0 / max(h - 1, 1)) - 1.0).expand(b, d, h, w)
    grid = torch.stack([gx, gy], dim=-1).view(b, d * h, w, 2)
    out = F.grid_sample(right.float(), grid, mode="bilinear", padding_mode="zeros",
                        align_corners=True)
    return out.view(b, c, d, h, w).to(right.dtype)


def shift_right(right: torch.Tensor, n: int) -> torch.Tensor:
    """Right features at x - d for integer d = 0..n-1 (zero outside): B x C x n x H x W."""
    b, c, h, w = right.shape
    out = right.new_zeros(b, c, n, h, w)
    for d in range(n):
        if d == 0:
            out[:, :, 0] = right
        elif d < w:
            out[:, :, d, :, d:] = right[:, :, :, :-d]
    return out


def groupwise_cost(left: torch.Tensor, right: torch.Tensor, group: int = 8) -> torch.Tensor:
    """-||l - r||^2 over groups of ``group`` channels: B x C/group x D x H x W."""
    b, c = left.shape[:2]
    diff = (left - right).pow(2)
    return -diff.view(b, c // group, group, *diff.shape[2:]).sum(dim=2)


def multi_level_cost(left5: torch.Tensor, right5: torch.Tensor, levels: int = 3,
                     group: int = 8) -> list[torch.Tensor]:
    """The multi-level group-wise term: at level s features are average-pooled over 2^s x 2^s
    (H, W) windows, compared group-wise and resized (trilinear) back: ``levels`` tensors of
    B x C/group x D x H x W. ``left5``/``right5`` are B x C x D x H x W."""
    d, h, w = left5.shape[-3:]
    out = []
    for s in range(levels):
        kh, kw = min(2 ** s, h), min(2 ** s, w)
        if kh == 1 and kw == 1:
            out.append(groupwise_cost(left5, right5, group))
            continue
        lp = F.avg_pool3d(left5, (1, kh, kw), (1, kh, kw))
        rp = F.avg_pool3d(right5, (1, kh, kw), (1, kh, kw))
        g = groupwise_cost(lp, rp, group)
        out.append(F.interpolate(g, size=(d, h, w), mode="trilinear", align_corners=True))
    return out


def difference_cost(left: torch.Tensor, right: torch.Tensor, n: int, levels: int = 3,
                    group: int = 8) -> torch.Tensor:
    """Coarse-stage cost for integer candidates 0..n-1: [-(fL - fR)^2 (C), group-wise terms]."""
    r5 = shift_right(right, n)
    l5 = left.unsqueeze(2).expand_as(r5)
    return torch.cat([-(l5 - r5).pow(2), *multi_level_cost(l5, r5, levels, group)], dim=1)


def concat_cost(left: torch.Tensor, right: torch.Tensor, candidates: torch.Tensor,
                levels: int = 3, group: int = 8) -> torch.Tensor:
    """Fine/precise cost for per-pixel candidates: [fL, fR(x - d)] (2C) + group-wise terms."""
    r5 = warp_right(right, candidates)
    l5 = left.unsqueeze(2).expand_as(r5)
    return torch.cat([l5, r5, *multi_level_cost(l5, r5, levels, group)], dim=1)


def topk_disparity(score: torch.Tensor, candidates: torch.Tensor, offset: torch.Tensor,
                   k: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Softmax over the k best-scoring candidates, summed with their (candidate + offset).

    Returns (disparity B x 1 x H x W, top-k values B x k x H x W, top-k scores B x k x H x W).
    """
    # float32 regression: candidate values (up to ~100 stage px) need more than bf16's 8 bits.
    score = score.float()
    top_score, idx = torch.topk(score, k=k, dim=1)
    values = torch.gather(candidates.float() + offset.float(), 1, idx)
    prob = torch.softmax(top_score, dim=1)
    return (prob * values).sum(dim=1, keepdim=True), values, top_score
