"""TemporalStereo (Zhang, Poggi, Mattoccia, IROS 2023) in plain PyTorch, CPU and CUDA.

Architecture (full config, input B x 3 x H x W RGB in [0, 1], H and W multiples of 32)
---------------------------------------------------------------------------------------
* ``backbone`` (depth/backbone.py): ImageNet normalisation, left and right as one batch of
  2B through timm ``efficientnetv2_rw_s`` (conv_stem + bn1, stages regrouped block0..block4),
  FPN: conv32 272 -> 320 (H/32); deconv32_16, deconv16_8, deconv8_4 = bilinear x2
  (align_corners) + concat skip + conv3x3/BN/SiLU + plain conv3x3, giving 256 @ H/16,
  128 @ H/8, 64 @ H/4. Residual temporal shift in the 27 residual InvertedResidual blocks
  (first int(C p) channels of the residual branch's input from the previous frame, p = 0.5).
* ``aggregation.coarse`` (H/16): difference cost -(fL - fR)^2 over 256 ch for candidates
  0..11, plus the 3-level group-wise term (pool 1/2/4, groups of 8) = 352 ch; init3d =
  factorised conv 352 -> 32 (bias), hourglass(32), dilated factorised conv; 2 past
  candidates (past_conv embeds their scores) appended and sorted (D = 14); statistical fusion;
  cost and offset heads; top-2 softmax disparity; convex upsampling x2 (mask from the left
  features).
* ``aggregation.fine`` (H/8): candidates d + {-4,-1,0,1,4}, the local map (up to 3) and 2
  past candidates, sorted (D = 7 single-pair, 10 steady state); concatenation cost 2 x 128 +
  3 x 16 = 304 ch; C = 16; fusion, heads, top-2, convex upsampling x2.
* ``aggregation.precise`` (H/4): RGB UNet (``refinement``) spx2 (32 @ H/2) and spx4
  (64 @ H/4); features concat(FPN 64, spx4) = 128; d + {-4,-1,0,1,4}; 304-ch cost; C = 8;
  heads, top-2; superpixel upsampling (9 softmax weights at full resolution over the H/4
  disparity's 3x3 neighbours).
* Costs: ``StageOutput.cost`` is minus the cost head's output (lower = better), so the
  candidate distribution is softmax(-cost); top-k picks the k lowest costs.

Parameter names and the released checkpoints
--------------------------------------------
The module tree reproduces the authors' names, so the key map from a released Lightning
``state_dict`` to ``TemporalStereo.state_dict()`` is the identity on every tensor:

* ``backbone.conv_stem.*``, ``backbone.bn1.*``: timm's stem;
* ``backbone.block{0,1,2,4}.0.<i>.*`` = timm ``blocks.{0,1,2,5}.<i>.*``;
  ``backbone.block3.0.<i>.*`` = ``blocks.3.<i>.*``, ``backbone.block3.1.<i>.*`` =
  ``blocks.4.<i>.*`` (the block3 split: block3 is nn.Sequential(blocks[3], blocks[4]));
* ``backbone.conv32`` / ``deconv*`` and every ``aggregation.*`` name: as released (a conv
  owns its BatchNorm as ``.norm``; factorised convs are ``.conv.0`` / ``.conv.1``; the
  hourglass is ``init3d.1.conv1..conv6, shortcut5, shortcut6`` with conv5/conv6 transposed);
* ``aggregation.fine.phi`` (shape (1,)) is a persistent buffer: it is in the released
  checkpoints but no computation reads it, so it is kept for strict loading only.

Lightning's ``state_dict`` holds only ``backbone.*`` and ``aggregation.*`` tensors (1,334);
checkpoint.py strips an optional ``model.`` / ``module.`` prefix and loads strictly.

Temporal mode
-------------
``forward(left, right, state, cur_from_prev, K, baseline)``: ``state=None`` (or an empty
``StereoState()``) runs a single pair; the returned ``out.state`` feeds the next frame, whose
``cur_from_prev`` (B x 4 x 4, current camera from previous) moves the past into the current
view. What is carried and how it is moved: depth/temporal.py.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from .backbone import Backbone
from .blocks import at_least_fp32
from .stages import CoarseStage, FineStage, PreciseStage, truncated_normal_offsets
from .temporal import next_keyframe, past_at_coarse, past_memory, resize_disparity, temporal_inputs
from .types import StageOutput, StereoOutput, StereoState, TemporalStereoConfig

__all__ = ["TemporalStereo", "StereoOutput", "StereoState", "StageOutput",
           "TemporalStereoConfig", "MIN_HEIGHT", "MIN_WIDTH"]

FLOAT32_IN_EVAL = ("aggregation.coarse", "aggregation.fine")
"""Stages that run in float32 at inference even under bf16/fp16 autocast. Their top-k picks
whole-pixel candidates (coarse) and near-integer offsets (fine) from scores a 3D volume
aggregates: bf16's rounding of those volumes flips choices by whole pixels, and most of the
network's bf16 difference from fp32 goes with these two in float32
(docs/experiments/network-speed.md), for about 8 % of the network's MACs. Training keeps
them under autocast (speed; the loss does not care about rare flips)."""

MIN_HEIGHT = 96
"""Smallest input height (px) with statistical fusion: its 5x5x5 pooling needs H/16 >= 5
(64 px without fusion)."""
MIN_WIDTH = 96
"""Smallest input width (px), for the same reason."""


class Aggregation(nn.Module):
    """The three matching stages (``coarse``, ``fine``, ``precise``)."""

    def __init__(self, cfg: TemporalStereoConfig):
        super().__init__()
        f4, f8, f16, _ = cfg.fpn_channels
        levels = 3 if cfg.multi_level_cost else 0
        g = cfg.group_channels
        if cfg.candidate_sampling == "gaussian":
            offsets = truncated_normal_offsets(len(cfg.offsets), cfg.sampling_sigma,
                                               cfg.search_radius)
        else:
            offsets = cfg.offsets
        common = dict(topk=cfg.topk, levels=levels, group=g, adaptive=cfg.adaptive_shifting,
                      delta=cfg.offset_delta)
        self.coarse = CoarseStage(f16, cfg.coarse_channels, cfg.coarse_candidates,
                                  fusion=cfg.statistical_fusion, **common)
        self.fine = FineStage(f8, cfg.fine_channels, offsets, fusion=cfg.statistical_fusion,
                              **common)
        self.precise = PreciseStage(f4, cfg.precise_channels, offsets, cfg.unet_channels,
                                    **common)


def _as_batch(x, batch: int, shape: tuple[int, ...], name: str, device) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=torch.float64, device=device)
    if t.dim() == len(shape):
        t = t.unsqueeze(0)
    if tuple(t.shape[1:]) != shape or t.shape[0] not in (1, batch):
        raise ValueError(f"{name} has shape {tuple(t.shape)}; expected {(batch, *shape)}")
    return t.expand(batch, *shape).clone()


class TemporalStereo(nn.Module):
    """The TemporalStereo network (see the module docstring for architecture and names)."""

    def __init__(self, cfg: TemporalStereoConfig | None = None):
        super().__init__()
        self.cfg = cfg or TemporalStereoConfig.full()
        c = self.cfg
        self.backbone = Backbone(c.trunk, c.trunk_channel_multiplier, c.trunk_depth_multiplier,
                                 c.fpn_channels, c.shift_fraction, c.temporal_shift)
        self.aggregation = Aggregation(c)

    def min_size(self) -> tuple[int, int]:
        """Smallest (height, width) this network accepts."""
        return (MIN_HEIGHT, MIN_WIDTH) if self.cfg.statistical_fusion else (64, 64)

    def check_input(self, left: torch.Tensor, right: torch.Tensor) -> None:
        """Raise ValueError unless left/right are equal B x 3 x H x W with H, W multiples of 32
        and at least ``min_size()``."""
        if left.dim() != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(f"left {tuple(left.shape)} / right {tuple(right.shape)}: expected "
                             "two equal B x 3 x H x W tensors")
        h, w = left.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"input size {h}x{w}: height and width must be multiples of 32 "
                             "(pad or resize first, as TemporalStereoEstimator does)")
        mh, mw = self.min_size()
        if h < mh or w < mw:
            raise ValueError(f"input size {h}x{w}: expected at least {mh}x{mw} (the "
                             "statistical fusion pools the H/16 volume 5x5x5, so heights and "
                             "widths below 96 px fail)")

    def forward(self, left: torch.Tensor, right: torch.Tensor, state: StereoState | None = None,
                cur_from_prev=None, K=None, baseline=None,
                intermediate: bool | None = None) -> StereoOutput:
        """Disparity of ``left`` (B x 1 x H x W, px) and the state for the next frame.

        ``cur_from_prev`` (B x 4 x 4 or 4 x 4; identity when omitted with a state),
        ``K`` (B x 3 x 3 at input resolution) and ``baseline`` (B, metres) are needed once a
        state is carried (K and baseline default to the state's). ``intermediate`` (default:
        ``self.training``) also returns the four full-resolution disparities and the stages.
        """
        self.check_input(left, right)
        cfg = self.cfg
        B, _, H, W = left.shape
        dev = left.device
        if intermediate is None:
            intermediate = self.training
        temporal = state is not None and not state.empty
        if temporal and state.image_size is not None and tuple(state.image_size) != (H, W):
            raise ValueError(f"state was built at {state.image_size}, input is {(H, W)}: "
                             "reset the state when the input size changes")

        Kt = bt = None
        if K is not None:
            Kt = _as_batch(K, B, (3, 3), "K", dev)
        elif state is not None and state.K is not None:
            Kt = state.K
        if baseline is not None:
            bt = torch.as_tensor(baseline, dtype=torch.float64, device=dev).reshape(-1)
            bt = bt.expand(B).clone()
        elif state is not None and state.baseline is not None:
            bt = state.baseline
        T = None
        if temporal:
            if Kt is None or bt is None:
                raise ValueError("temporal mode needs K and baseline (pass them or keep them "
                                 "in the state)")
            T = (_as_batch(cur_from_prev, B, (4, 4), "cur_from_prev", dev)
                 if cur_from_prev is not None
                 else torch.eye(4, dtype=torch.float64, device=dev).expand(B, 4, 4).clone())

        imgs = self.backbone.normalise(torch.cat([left, right], dim=0))
        caches = state.shift_caches if (temporal and cfg.temporal_shift) else None
        feats, new_caches = self.backbone(imgs, caches)
        fl = [f[:B] for f in feats]
        fr = [f[B:] for f in feats]
        f4l, f8l, f16l = fl
        f4r, f8r, f16r = fr
        size8 = tuple(f8l.shape[-2:])
        size16 = tuple(f16l.shape[-2:])

        local_map: list[torch.Tensor] = []
        past_c8 = past_s8 = None
        if temporal:
            local_map, past_c8, past_s8 = temporal_inputs(
                state, T, Kt, bt, size8, use_local_map=cfg.local_map,
                local_map_size=cfg.local_map_size, use_past_costs=cfg.past_costs)
        past_c16 = past_s16 = None
        if past_c8 is not None:
            past_c16, past_s16 = past_at_coarse(past_c8, past_s8, size16)

        agg = self.aggregation
        with self._float32_stages(left.device) as up:
            d8, st_coarse = agg.coarse(up(f16l), up(f16r), past_c16, past_s16)
            d4, st_fine = agg.fine(up(f8l), up(f8r), d8, local_map, past_c8, past_s8)
        full, d4p, st_precise, top_vals, top_score = agg.precise(
            f4l, f4r, d4, imgs[:B], imgs[B:])

        # The next frame's past costs: precise top-k at H/8 (values halved) and their scores.
        nxt_c, nxt_s = past_memory(top_vals.detach(), top_score.detach(), size8)
        is_key, key_from_cur = next_keyframe(state if temporal else None, T,
                                             cfg.keyframe_translation_m,
                                             cfg.keyframe_rotation_deg, B, dev)
        new_state = StereoState(
            shift_caches=new_caches if cfg.temporal_shift else None,
            prev_disparity=full.detach(),
            past_candidates=nxt_c if cfg.past_costs else None,
            past_costs=nxt_s if cfg.past_costs else None,
            local_map=[m.detach() for m in local_map],
            prev_is_keyframe=is_key,
            key_from_prev=key_from_cur,
            K=Kt, baseline=bt, image_size=(H, W),
            frames=(state.frames if temporal else 0) + 1,
        )
        out = StereoOutput(disparity=full, state=new_state)
        if intermediate:
            out.disparities = [full, *[resize_disparity(d, (H, W)) for d in (d4p, d4, d8)]]
            out.stages = [st_precise, st_fine, st_coarse]
        return out

    @contextlib.contextmanager
    def _float32_stages(self, device):
        """In eval mode, the FLOAT32_IN_EVAL stages run in float32 even under autocast;
        yields the cast their inputs need (the identity otherwise)."""
        if self.training or not torch.is_autocast_enabled(device.type):
            yield lambda t: t
            return
        with torch.autocast(device.type, enabled=False):
            yield at_least_fp32

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: trunk, fpn, coarse, fine, precise, precise_unet, total."""
        def n(mod: nn.Module) -> int:
            return sum(p.numel() for p in mod.parameters())

        bb = self.backbone
        trunk = sum(n(m) for m in (bb.conv_stem, bb.bn1, bb.block0, bb.block1, bb.block2,
                                   bb.block3, bb.block4))
        fpn = sum(n(m) for m in (bb.conv32, bb.deconv32_16, bb.deconv16_8, bb.deconv8_4))
        a = self.aggregation
        return {"trunk": trunk, "fpn": fpn, "coarse": n(a.coarse), "fine": n(a.fine),
                "precise": n(a.precise), "precise_unet": n(a.precise.refinement),
                "total": n(self)}
