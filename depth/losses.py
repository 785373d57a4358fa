"""TemporalStereo's training loss: Huber on the full-resolution disparities plus the
per-stage offset (Wasserstein-style) loss on candidates, offsets and costs.

Only the duck-typed stage attributes ``cost``, ``offset``, ``candidates`` and ``scale`` are
used (see ``tsmap.depth.types.StageOutput``), so the loss can be built and tested without the
network.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

DISPARITY_NAMES = ("final", "precise", "fine", "coarse")
STAGE_NAMES = ("precise", "fine", "coarse")


@dataclass
class LossWeights:
    """The reference weights of TemporalStereo's loss terms."""

    disparity: tuple[float, ...] = (2.0, 1.0, 0.7, 0.5)
    """Huber weight of each full-resolution disparity: final, precise, fine, coarse."""
    offset: tuple[float, ...] = (1.0, 0.7, 0.5)
    """Offset-loss weight of each stage: precise, fine, coarse."""
    offset_global: float = 2.0
    """Factor on the weighted sum of the offset losses."""
    offset_floor: float = 0.25
    """Added to every candidate's probability in the offset loss, so each candidate (not only
    the likely ones) is pulled towards the ground truth."""
    huber_beta: float = 1.0
    """Smooth-L1 transition point (px) of the disparity loss."""


def downscale_gt(gt: Tensor, size: tuple[int, int], scale: float,
                 sparse: bool = False) -> Tensor:
    """Ground-truth disparity ``gt`` (Bx1xHxW, 0 = unknown) at ``size`` (h, w), in px / scale.

    Dense ground truth: each cell is the mean of its *known* pixels (unknown zeros do not
    drag it down), and known when any pixel in it is. Sparse ground truth (LiDAR): the cell
    takes its largest value, i.e. the nearest point, since averaging a few scattered points
    with the zeros around them would be meaningless. Pooling is adaptive, so sizes need not
    divide exactly.
    """
    known = (gt > 0).to(gt.dtype)
    g = gt * known
    if sparse:
        pooled = F.adaptive_max_pool2d(g, size)
    else:
        total = F.adaptive_avg_pool2d(g, size)
        count = F.adaptive_avg_pool2d(known, size)
        pooled = torch.where(count > 0, total / count.clamp_min(1e-12), torch.zeros_like(total))
    return pooled / scale


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    # Zero (with the graph kept) when nothing is valid, so a batch without labels is harmless.
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def offset_loss(stage: Any, gt: Tensor, *, sparse: bool = False, max_disp: float = 192.0,
                floor: float = 0.25) -> Tensor:
    """mean over valid stage pixels of sum_d (softmax(-cost)_d + floor) |c_d + o_d - gt_s|.

    ``stage`` has ``cost``, ``offset``, ``candidates`` (BxDxhxw, stage px) and ``scale``;
    gt_s is :func:`downscale_gt` of ``gt`` (Bx1xHxW, full-resolution px), valid where
    0 < gt_s < max_disp / scale (every known pixel is pooled, out-of-range ones included, and
    the range is applied to the pooled value, as the reference does). Computed in float32.
    """
    cost, offset, cand = stage.cost.float(), stage.offset.float(), stage.candidates.float()
    size = (int(cost.shape[-2]), int(cost.shape[-1]))
    gt_s = downscale_gt(gt.to(cost.dtype), size, float(stage.scale), sparse=sparse)
    valid = (gt_s > 0) & (gt_s < max_disp / float(stage.scale))
    prob = torch.softmax(-cost, dim=1)
    per_pixel = ((prob + floor) * (cand + offset - gt_s).abs()).sum(dim=1, keepdim=True)
    return _masked_mean(per_pixel, valid)


def stereo_loss(disparities: list[Tensor], stages: list[Any], gt: Tensor, *,
                sparse: bool = False, max_disp: float = 192.0,
                weights: LossWeights | None = None) -> tuple[Tensor, dict[str, float]]:
    """The TemporalStereo training loss and its parts.

    ``disparities``: [final, precise, fine, coarse] (a prefix is allowed), each Bx1xHxW at
    full resolution in full-resolution px. ``stages``: [precise, fine, coarse] stage outputs
    (duck-typed: ``cost``, ``offset``, ``candidates``, ``scale``), may be empty. ``gt``:
    Bx1xHxW or BxHxW disparity, 0 = unknown; pixels with gt >= max_disp are ignored too.
    ``sparse``: the ground truth is LiDAR-like (max pooling to the stage resolutions).

    Returns ``(total, parts)``: parts holds ``huber_<name>`` and ``offset_<name>`` (each
    unweighted), ``huber`` and ``offset`` (weighted sums, offset including the global factor)
    and ``total``, as floats. Gradients reach every input tensor that requires them.
    """
    w = weights or LossWeights()
    if gt.dim() == 3:
        gt = gt[:, None]
    if len(disparities) > len(w.disparity) or len(stages) > len(w.offset):
        raise ValueError(f"got {len(disparities)} disparities and {len(stages)} stages; "
                         f"weights cover {len(w.disparity)} and {len(w.offset)}")
    mask = (gt > 0) & (gt < max_disp)
    names: list[str] = []
    terms: list[Tensor] = []
    huber = gt.new_zeros(())
    for name, wt, d in zip(DISPARITY_NAMES, w.disparity, disparities, strict=False):
        if d.shape[-2:] != gt.shape[-2:]:
            raise ValueError(f"{name} disparity is {tuple(d.shape[-2:])}, ground truth "
                             f"{tuple(gt.shape[-2:])}: expected full resolution")
        per_pixel = F.smooth_l1_loss(d, gt.to(d.dtype), reduction="none", beta=w.huber_beta)
        term = _masked_mean(per_pixel, mask)
        huber = huber + wt * term
        names.append(f"huber_{name}")
        terms.append(term)
    off = gt.new_zeros(())
    for name, wt, stage in zip(STAGE_NAMES, w.offset, stages, strict=False):
        term = offset_loss(stage, gt, sparse=sparse, max_disp=max_disp, floor=w.offset_floor)
        off = off + wt * term
        names.append(f"offset_{name}")
        terms.append(term)
    off = off * w.offset_global
    total = huber + off
    names += ["huber", "offset", "total"]
    terms += [huber, off, total]
    # One device sync for all the logged numbers.
    values = torch.stack([t.detach().float() for t in terms]).cpu().tolist()
    return total, dict(zip(names, values, strict=True))
