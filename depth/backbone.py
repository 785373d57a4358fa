"""Feature extraction: EfficientNetV2 trunk (timm) with residual temporal shift, plus the FPN.

Module names equal the released checkpoint's ``backbone.*`` names: the trunk's timm stages are
regrouped as ``block0 = [blocks[0]]``, ``block1 = [blocks[1]]``, ``block2 = [blocks[2]]``,
``block3 = [blocks[3], blocks[4]]``, ``block4 = [blocks[5]]`` (each an nn.Sequential of
stages, so ``blocks.4.2.*`` is ``block3.1.2.*``); the FPN is ``conv32``, ``deconv32_16``,
``deconv16_8``, ``deconv8_4``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import Conv2dNA, Float32Conv2d

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _make_trunk(name: str, channel_multiplier: float, depth_multiplier: float) -> nn.Module:
    import timm

    kwargs = {}
    if channel_multiplier != 1.0:
        kwargs["channel_multiplier"] = channel_multiplier
    if depth_multiplier != 1.0:
        kwargs["depth_multiplier"] = depth_multiplier
    return timm.create_model(name, pretrained=False, **kwargs)


def _out_channels(stage: nn.Module) -> int:
    convs = [m for m in stage.modules() if isinstance(m, nn.Conv2d)]
    return convs[-1].out_channels


def _is_shift_block(block: nn.Module) -> bool:
    from timm.models._efficientnet_blocks import InvertedResidual

    return isinstance(block, InvertedResidual) and bool(getattr(block, "has_skip", False))


def _shifted_inverted_residual(block: nn.Module, x: torch.Tensor, cache: torch.Tensor | None,
                               mc: int) -> torch.Tensor:
    """timm's InvertedResidual with the first ``mc`` channels of the residual branch's input
    taken from ``cache`` (the previous frame); the shortcut adds the unshifted input."""
    inp = torch.cat([cache.to(x.dtype), x[:, mc:]], dim=1)
    y = block.conv_pw(inp)
    y = block.bn1(y)
    y = block.conv_dw(y)
    y = block.bn2(y)
    y = block.aa(y)
    y = block.se(y)
    y = block.conv_pwl(y)
    y = block.bn3(y)
    return block.drop_path(y) + x


def _float32_stem(conv: nn.Module) -> nn.Module:
    """The trunk's stem as a Float32Conv2d (same parameters): it reads the image, whose
    pixels bf16 would round to about a grey level (depth/blocks.py Float32Conv2dNA)."""
    if type(conv) is not nn.Conv2d:
        return conv  # a timm layer with its own padding logic stays as it is
    stem = Float32Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                         conv.padding, conv.dilation, conv.groups, bias=conv.bias is not None,
                         padding_mode=conv.padding_mode)
    stem.load_state_dict(conv.state_dict())
    return stem


class Backbone(nn.Module):
    """Trunk + FPN. Input: normalised left and right images as one batch of 2B.

    ``forward(x, caches)`` returns ([f4, f8, f16], new_caches) with f4/f8/f16 the FPN outputs
    at H/4, H/8, H/16 and new_caches the current first mc input channels of every residual
    InvertedResidual block (empty when shift is disabled). ``caches=None`` (or an empty list)
    runs every block unchanged.
    """

    def __init__(self, trunk: str = "efficientnetv2_rw_s", channel_multiplier: float = 1.0,
                 depth_multiplier: float = 1.0, fpn_channels=(64, 128, 256, 320),
                 shift_fraction: float = 0.5, temporal_shift: bool = True):
        super().__init__()
        net = _make_trunk(trunk, channel_multiplier, depth_multiplier)
        if len(net.blocks) != 6:
            raise ValueError(f"trunk {trunk!r} has {len(net.blocks)} stages; expected 6 "
                             "(an EfficientNetV2 layout)")
        self.conv_stem = _float32_stem(net.conv_stem)
        self.bn1 = net.bn1  # BatchNormAct2d: BN + SiLU
        b = net.blocks
        self.block0 = nn.Sequential(b[0])
        self.block1 = nn.Sequential(b[1])
        self.block2 = nn.Sequential(b[2])
        self.block3 = nn.Sequential(b[3], b[4])
        self.block4 = nn.Sequential(b[5])
        c4, c8, c16, c32 = (_out_channels(b[1]), _out_channels(b[2]), _out_channels(b[4]),
                            _out_channels(b[5]))
        f4, f8, f16, f32 = fpn_channels
        self.skip_channels = (c4, c8, c16, c32)
        self.conv32 = Conv2dNA(c32, f32, 3, 1, 1, norm=False, act=None)
        self.deconv32_16 = nn.Sequential(Conv2dNA(f32 + c16, f16, 3, 1, 1),
                                         Conv2dNA(f16, f16, 3, 1, 1, norm=False, act=None))
        self.deconv16_8 = nn.Sequential(Conv2dNA(f16 + c8, f8, 3, 1, 1),
                                        Conv2dNA(f8, f8, 3, 1, 1, norm=False, act=None))
        self.deconv8_4 = nn.Sequential(Conv2dNA(f8 + c4, f4, 3, 1, 1),
                                       Conv2dNA(f4, f4, 3, 1, 1, norm=False, act=None))
        self.shift_fraction = float(shift_fraction)
        self.temporal_shift = bool(temporal_shift) and shift_fraction > 0
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    def shift_blocks(self) -> list[nn.Module]:
        """The residual InvertedResidual blocks that take part in the temporal shift."""
        return [blk for group in (self.block0, self.block1, self.block2, self.block3,
                                  self.block4)
                for stage in group for blk in stage if _is_shift_block(blk)]

    def normalise(self, rgb: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] -> ImageNet-normalised."""
        return (rgb - self.mean.to(rgb.dtype)) / self.std.to(rgb.dtype)

    def _run(self, group: nn.Sequential, x: torch.Tensor, caches, out: list, idx: int):
        for stage in group:
            for blk in stage:
                if self.temporal_shift and _is_shift_block(blk):
                    mc = int(x.shape[1] * self.shift_fraction)
                    out.append(x[:, :mc].detach())
                    cache = caches[idx] if caches else None
                    if cache is not None and mc > 0:
                        if cache.shape[0] != x.shape[0] or cache.shape[1:] != (mc, *x.shape[2:]):
                            raise ValueError(
                                f"temporal shift cache {idx} has shape {tuple(cache.shape)}; "
                                f"expected {(x.shape[0], mc, *x.shape[2:])} (the state belongs "
                                "to another input size or batch: reset it)")
                        x = _shifted_inverted_residual(blk, x, cache, mc)
                    else:
                        x = blk(x)
                    idx += 1
                else:
                    x = blk(x)
        return x, idx

    def forward(self, x: torch.Tensor, caches: list[torch.Tensor] | None = None):
        new_caches: list[torch.Tensor] = []
        x = self.bn1(self.conv_stem(x))
        x = self.block0(x)
        idx = 0
        x4, idx = self._run(self.block1, x, caches, new_caches, idx)
        x8, idx = self._run(self.block2, x4, caches, new_caches, idx)
        x16, idx = self._run(self.block3, x8, caches, new_caches, idx)
        x32, idx = self._run(self.block4, x16, caches, new_caches, idx)

        def up(t: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
            return F.interpolate(t, size=ref.shape[-2:], mode="bilinear", align_corners=True)

        y32 = self.conv32(x32)
        y16 = self.deconv32_16(torch.cat([up(y32, x16), x16], dim=1))
        y8 = self.deconv16_8(torch.cat([up(y16, x8), x8], dim=1))
        y4 = self.deconv8_4(torch.cat([up(y8, x4), x4], dim=1))
        return [y4, y8, y16], new_caches
