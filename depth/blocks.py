"""Building blocks of TemporalStereo: conv+norm+act layers, 3D aggregation, cost volumes,
disparity regression and upsampling.

Layer classes are named and nested so their state_dict names equal the released checkpoint's
(a conv owns its BatchNorm as ``.norm``; factorised convs are ``.conv.0`` / ``.conv.1``).

Memory layout: the 5D volumes (B x C x D x H x W) are built channels-last
(``torch.channels_last_3d``, i.e. stored B, D, H, W, C). Every 3D conv here is planar, so it
runs as a 2D conv over a view of the volume, and with that layout the view is a free,
channels-last 2D tensor: the layout oneDNN's fast (AMX / AVX-512) kernels want. Results do
not depend on the layout; only speed does.

Precision: under bf16 autocast the convolutions run in bf16; the layers whose outputs are
compared, exponentiated or turned into pixels (the heads' last convs, the convex-upsampling
mask logits) are ``Float32*`` classes that always run in float32, and sampling positions,
candidates and softmax weights stay float32.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "Conv2dNA", "Conv3dNA", "ConvTranspose2dNA", "ConvTranspose3dNA", "Factorised3d",
    "Float32Conv2d", "Float32Conv3dNA", "Float32ConvTranspose2d", "box_pool3d",
    "FactorisedTranspose3d", "Hourglass3d", "StatisticalFusion", "PredictionHeads",
    "ConvexUpsample", "difference_cost", "concat_cost", "concat_cost_conv", "groupwise_cost",
    "multi_level_cost",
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


def at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    """``t`` in float32, or as it is when already float32 / float64."""
    return t if t.dtype in (torch.float32, torch.float64) else t.float()


class _Float32:
    """Mixin: run the layer in float32 whatever the autocast state (input cast up first).

    Its weights are never cast down either (see depth/precision.py), so the layer computes
    exactly what it computes in an fp32 model (a float64 model stays float64).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return super().forward(at_least_fp32(x))  # type: ignore[misc]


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


class Float32Conv2d(_Float32, nn.Conv2d):
    """nn.Conv2d that always runs in float32 (logits whose small differences matter)."""


class Float32ConvTranspose2d(_Float32, nn.ConvTranspose2d):
    """nn.ConvTranspose2d that always runs in float32."""


class Float32Conv2dNA(_Float32, Conv2dNA):
    """Conv2dNA that always runs in float32: the convolutions that read the image. bf16
    keeps 8 bits of the normalised pixel (about one grey level of 255), and the matching
    costs downstream resolve less than that: in bf16 the trunk stem and the RGB UNet's first
    convolution make a large share of the disparity's difference from fp32, at under 0.5 % of
    the MACs (docs/experiments/network-speed.md)."""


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


class Float32Conv3dNA(_Float32, Conv3dNA):
    """Conv3dNA that always runs in float32 (the prediction heads' last convolution)."""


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
        x = as_volume_layout(x)
        pre = self.conv2(self.conv1(x))
        out = F.silu(self.conv4(self.conv3(pre)))
        out = _resize3d(self.conv5(out), pre.shape[-3:])
        out = F.silu(out + self.shortcut5(pre))
        out = _resize3d(self.conv6(out), x.shape[-3:])
        return F.silu(out + self.shortcut6(x))


def _resize3d(x: torch.Tensor, size) -> torch.Tensor:
    """Trilinear (align_corners) resize to ``size``; the identity when the size already fits
    (a transposed conv often lands exactly on its skip's size)."""
    if tuple(x.shape[-3:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="trilinear", align_corners=True)


def as_volume_layout(x: torch.Tensor) -> torch.Tensor:
    """``x`` (B x C x D x H x W) stored channels-last (a no-op when it already is)."""
    return x.contiguous(memory_format=torch.channels_last_3d)


def _ndhwc(x: torch.Tensor) -> torch.Tensor:
    """B x C x D x H x W -> B x D x H x W x C (a plain view of a channels-last volume)."""
    return x.permute(0, 2, 3, 4, 1)


def _ncdhw(x: torch.Tensor) -> torch.Tensor:
    """B x D x H x W x C -> B x C x D x H x W (channels-last when ``x`` is contiguous)."""
    return x.permute(0, 4, 1, 2, 3)


def box_pool3d(x: torch.Tensor, k: int, mode: str) -> torch.Tensor:
    """k x k x k box pooling, stride 1, padding k // 2, of a B x C x D x H x W volume.

    ``mode`` 'avg' equals ``F.avg_pool3d(x, k, 1, k // 2)`` (zero padding counted) and 'max'
    equals ``F.max_pool3d(x, k, 1, k // 2)``. Computed separably as k shifted slices per axis:
    a few vectorised passes instead of k^3 reads per output (PyTorch's 3D pooling on CPU is a
    scalar loop and has no bf16 average). Averages accumulate in float32.
    """
    if mode not in ("avg", "max"):
        raise ValueError(f"box_pool3d mode {mode!r}: expected 'avg' or 'max'")
    p = k // 2
    if mode == "max" and x.requires_grad and torch.is_grad_enabled():
        # Backward through the shifted maxima costs several times PyTorch's pooling (which
        # routes gradients by its argmax indices): training keeps F.max_pool3d, channels-last.
        return F.max_pool3d(as_volume_layout(x), k, 1, p)
    t = _ndhwc(x)
    if mode == "avg":
        t = at_least_fp32(t)
    fill = 0.0 if mode == "avg" else float("-inf")
    t = F.pad(t, (0, 0, p, p, p, p, p, p), value=fill)
    for dim in (1, 2, 3):
        n = t.shape[dim] - 2 * p
        parts = [t.narrow(dim, i, n) for i in range(k)]
        acc = parts[0]
        for part in parts[1:]:
            acc = acc + part if mode == "avg" else torch.maximum(acc, part)
        t = acc
    if mode == "avg":
        t = (t / float(k ** 3)).to(x.dtype)
    return _ncdhw(t.contiguous())


class StatisticalFusion(nn.Module):
    """concat[x, conv(5,1,1)(x), avgpool5^3(x), maxpool5^3(x)] -> factorised conv 4C -> C."""

    def __init__(self, c: int):
        super().__init__()
        self.conv_5x5 = Conv3dNA(c, c, (5, 1, 1), 1, (2, 0, 0))
        self.conv_fuse = Factorised3d(4 * c, c, act=None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = as_volume_layout(x)
        conv = self.conv_5x5(x)
        parts = [x, conv, box_pool3d(x, 5, "avg"), box_pool3d(x, 5, "max")]
        # Concatenated along C in the B, D, H, W, C storage, so the result stays
        # channels-last; under autocast the parts may differ in dtype (the conv's is bf16).
        dtype = conv.dtype
        return self.conv_fuse(_ncdhw(torch.cat([_ndhwc(p).to(dtype) for p in parts], dim=-1)))


class PredictionHeads(nn.Module):
    """Cost and offset heads: Conv3d (3,1,1)+BN+SiLU then Conv3d (1,3,3) C -> 1, no bias.

    Returns (score, offset), both B x D x H x W; score is the raw head output (higher =
    better), offset = tanh(x / 100) * delta, or zeros without the offset head.
    """

    def __init__(self, c: int, delta: float = 1.0, with_offset: bool = True):
        super().__init__()
        self.delta = float(delta)

        def head() -> nn.Sequential:
            # The last conv gives the scores the top-k softmax compares and the offsets added
            # to candidates: float32, as bf16's 8 bits would move the disparity.
            return nn.Sequential(Conv3dNA(c, c, (3, 1, 1), 1, (1, 0, 0)),
                                 Float32Conv3dNA(c, 1, (1, 3, 3), 1, (0, 1, 1), norm=False,
                                                 act=None))

        self.cost_head = head()
        self.off_head = head() if with_offset else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = as_volume_layout(x)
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
            Float32Conv2d(64, window * window * factor * factor, 1, 1, 0, bias=True),
        )

    def forward(self, feat: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
        return convex_combine(self.mask(feat), disp, self.factor, self.window)


def convex_combine(mask: torch.Tensor, disp: torch.Tensor, factor: int = 2,
                   window: int = 3) -> torch.Tensor:
    """Upsample ``disp`` (B x 1 x h x w) by ``factor`` with logits ``mask`` (B x w^2 f^2 x h x w,
    channel = neighbour * f^2 + row * f + col); values scale by ``factor``."""
    b, _, h, w = disp.shape
    m = torch.softmax(at_least_fp32(mask).reshape(b, 1, window * window, factor, factor, h, w),
                      dim=2)
    disp = at_least_fp32(disp)
    nb = F.unfold(disp * factor, kernel_size=window, padding=window // 2)
    nb = nb.view(b, 1, window * window, 1, 1, h, w)
    up = (m * nb).sum(dim=2)  # b, 1, f, f, h, w
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 1, h * factor, w * factor)


# ----------------------------------------------------------------------------- cost volumes
# The volumes are assembled in B, D, H, W, C storage (``_ndhwc`` views), so every term is
# written once, straight into the channels-last layout the 3D convs read.

def _right_nhwc(right: torch.Tensor) -> torch.Tensor:
    """B x C x H x W right features as B*H*W rows of C, plus one zero row at the end."""
    b, c, h, w = right.shape
    rows = right.permute(0, 2, 3, 1).reshape(b * h * w, c)
    return torch.cat([rows, rows.new_zeros(1, c)])


def _warp_rows(right: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """``warp_right`` as B x D x H x W x C (the storage order of its channels-last result)."""
    b, c, h, w = right.shape
    d = candidates.shape[1]
    # Sampling positions in float32 even under autocast: bf16 cannot address pixels of a
    # few-hundred-pixel-wide map.
    cand = at_least_fp32(candidates)
    x = torch.arange(w, device=right.device, dtype=cand.dtype) - cand
    x0 = torch.floor(x)
    frac = (x - x0).reshape(b * d * h * w, 1)
    x0 = x0.long()
    row = (torch.arange(b, device=right.device).view(b, 1, 1, 1) * h
           + torch.arange(h, device=right.device).view(1, 1, h, 1)) * w
    zero_row = b * h * w  # taps outside the image read the appended zero row
    i0 = torch.where((x0 >= 0) & (x0 < w), row + x0, zero_row).reshape(-1)
    i1 = torch.where((x0 >= -1) & (x0 < w - 1), row + x0 + 1, zero_row).reshape(-1)
    table = _right_nhwc(right)
    out = torch.lerp(table.index_select(0, i0), table.index_select(0, i1),
                     frac.to(table.dtype))
    return out.view(b, d, h, w, c)


def warp_right(right: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """Sample right features at x - d for every candidate: B x C x D x H x W.

    Linear along x between the two neighbouring columns, zero outside the image, pixel
    centres at integers: what ``grid_sample`` (bilinear, zeros, align_corners=True) gives
    for these purely horizontal, integer-row positions, computed as two row gathers and a
    lerp, written channels-last. Positions are float32; the features keep their dtype.
    """
    return _ncdhw(_warp_rows(right, candidates))


def _shift_rows(right: torch.Tensor, n: int) -> torch.Tensor:
    """``shift_right`` as B x n x H x W x C."""
    b, c, h, w = right.shape
    rt = right.permute(0, 2, 3, 1)
    out = rt.new_zeros(b, n, h, w, c)
    for d in range(min(n, w)):
        out[:, d, :, d:] = rt[:, :, :w - d]
    return out


def shift_right(right: torch.Tensor, n: int) -> torch.Tensor:
    """Right features at x - d for integer d = 0..n-1 (zero outside): B x C x n x H x W."""
    return _ncdhw(_shift_rows(right, n))


def _group_sum(sq: torch.Tensor, group: int) -> torch.Tensor:
    """Sum of B x D x H x W x C squared differences over groups of ``group`` channels."""
    return sq.unflatten(-1, (sq.shape[-1] // group, group)).sum(dim=-1)


def _pool_hw(t: torch.Tensor, kh: int, kw: int) -> torch.Tensor:
    """Average-pool B x D x H x W x C (or B x 1 x ...) over kh x kw windows of H, W."""
    b, d, h, w, c = t.shape
    planes = t.reshape(b * d, h, w, c).permute(0, 3, 1, 2)  # channels-last 2D view
    pooled = F.avg_pool2d(planes, (kh, kw), (kh, kw))
    return pooled.permute(0, 2, 3, 1).reshape(b, d, *pooled.shape[-2:], c)


def _resize_hw(t: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear (align_corners) resize of B x D x h x w x C over h, w: the trilinear resize
    of the volume when D does not change."""
    b, d, h, w, c = t.shape
    planes = t.reshape(b * d, h, w, c).permute(0, 3, 1, 2)
    up = F.interpolate(planes, size=size, mode="bilinear", align_corners=True)
    return up.permute(0, 2, 3, 1).reshape(b, d, *size, c)


def _level_terms(lt: torch.Tensor, rt: torch.Tensor, sq: torch.Tensor, levels: int,
                 group: int) -> list[torch.Tensor]:
    """The multi-level group-wise terms (B x D x H x W x C/group each, sign included) from
    B x {1|D} x H x W x C left rows ``lt``, right rows ``rt`` and their squared difference."""
    h, w = rt.shape[2:4]
    out = []
    for s in range(levels):
        kh, kw = min(2 ** s, h), min(2 ** s, w)
        if kh == 1 and kw == 1:
            out.append(-_group_sum(sq, group))
            continue
        # Pooling the D copies of an expanded left map equals expanding the pooled map.
        lp, rp = _pool_hw(lt, kh, kw), _pool_hw(rt, kh, kw)
        g = -_group_sum((lp - rp).pow(2), group)
        out.append(_resize_hw(g, (h, w)))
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
    lt, rt = _ndhwc(left5), _ndhwc(right5)
    return [_ncdhw(t) for t in _level_terms(lt, rt, (lt - rt).pow(2), levels, group)]


def difference_cost(left: torch.Tensor, right: torch.Tensor, n: int, levels: int = 3,
                    group: int = 8) -> torch.Tensor:
    """Coarse-stage cost for integer candidates 0..n-1: [-(fL - fR)^2 (C), group-wise terms]."""
    rt = _shift_rows(right, n)
    lt = left.permute(0, 2, 3, 1).unsqueeze(1)
    sq = (lt - rt).pow(2)
    terms = _level_terms(lt, rt, sq, levels, group)
    return _ncdhw(torch.cat([-sq, *terms], dim=-1))


def concat_cost(left: torch.Tensor, right: torch.Tensor, candidates: torch.Tensor,
                levels: int = 3, group: int = 8) -> torch.Tensor:
    """Fine/precise cost for per-pixel candidates: [fL, fR(x - d)] (2C) + group-wise terms."""
    rt = _warp_rows(right, candidates)
    lt = left.permute(0, 2, 3, 1).unsqueeze(1)
    terms = _level_terms(lt, rt, (lt - rt).pow(2), levels, group) if levels else []
    return _ncdhw(torch.cat([lt.expand_as(rt), rt, *terms], dim=-1))


def concat_cost_conv(conv: Conv3dNA, left: torch.Tensor, right: torch.Tensor,
                     candidates: torch.Tensor, levels: int = 3,
                     group: int = 8) -> torch.Tensor:
    """``conv(concat_cost(left, right, candidates, levels, group))`` without building the
    concatenated volume, for ``conv`` the (1, k, k) planar Conv3dNA that reads it.

    Over every candidate plane a convolution of the channel concatenation [fL, fR(x - d),
    terms] is the sum of each part convolved with its slice of the weights, and the fL part
    is the same on every plane: it is convolved once and broadcast over the candidates.
    That skips writing and reading the 2C + levels C / group channel volume (at H/4 of the
    full config 5 x 96 x 312 x 304 values) and 4/5 of the fL convolution. Falls back to the
    direct form for any other convolution.
    """
    c = left.shape[1]
    planar = (_planar(conv.kernel_size) == "hw" and conv.stride[0] == 1
              and conv.padding[0] == 0 and conv.groups == 1 and conv.padding_mode == "zeros")
    if not planar:
        return conv(concat_cost(left, right, candidates, levels, group))
    rt = _warp_rows(right, candidates)
    lt = left.permute(0, 2, 3, 1).unsqueeze(1)
    parts = [rt, *(_level_terms(lt, rt, (lt - rt).pow(2), levels, group) if levels else [])]
    b, d, h, w = rt.shape[:4]
    weight = conv.weight[:, :, 0]
    args = (conv.stride[1:], conv.padding[1:], conv.dilation[1:])
    y = None
    start = c
    for part in parts:  # B x D x H x W x n rows: (B D) x n x H x W channels-last planes
        n = part.shape[-1]
        planes = part.reshape(b * d, h, w, n).permute(0, 3, 1, 2)
        term = F.conv2d(planes, weight[:, start:start + n], conv.bias if y is None else None,
                        *args)
        # The partial sums in float32 (a single convolution accumulates in float32 too).
        y = at_least_fp32(term).clone() if y is None else y.add_(term)
        start += n
    shared = F.conv2d(left, weight[:, :c], None, *args)
    y = y.unflatten(0, (b, d)).add_(shared.unsqueeze(1)).flatten(0, 1).to(term.dtype)
    x = _from_hw(y, b)
    if conv.norm is not None:
        x = conv.norm(x)
    if conv.act is not None:
        x = conv.act(x)
    return x


def topk_disparity(score: torch.Tensor, candidates: torch.Tensor, offset: torch.Tensor,
                   k: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Softmax over the k best-scoring candidates, summed with their (candidate + offset).

    Returns (disparity B x 1 x H x W, top-k values B x k x H x W, top-k scores B x k x H x W).
    """
    # float32 regression: candidate values (up to ~100 stage px) need more than bf16's 8 bits.
    score = at_least_fp32(score)
    top_score, idx = torch.topk(score, k=k, dim=1)
    values = torch.gather(at_least_fp32(candidates) + at_least_fp32(offset), 1, idx)
    prob = torch.softmax(top_score, dim=1)
    return (prob * values).sum(dim=1, keepdim=True), values, top_score
