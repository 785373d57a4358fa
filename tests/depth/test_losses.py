"""TemporalStereo loss on hand-built stage outputs."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from tsmap.depth.losses import LossWeights, downscale_gt, offset_loss, stereo_loss


@dataclass
class FakeStage:
    cost: torch.Tensor
    offset: torch.Tensor
    candidates: torch.Tensor
    scale: int


def _stage(cand, off, cost, scale=4, h=1, w=1, requires_grad=False):
    def t(x):
        v = torch.tensor(x, dtype=torch.float32).reshape(1, -1, 1, 1).expand(1, -1, h, w)
        return v.clone().requires_grad_(requires_grad)
    return FakeStage(cost=t(cost), offset=t(off), candidates=t(cand), scale=scale)


def test_hand_computed_total():
    gt = torch.full((1, 1, 4, 4), 8.0)  # 2.0 in the stage's px at scale 4
    # softmax(-[0, ln 3]) = [0.75, 0.25]; |1.5 + 0.25 - 2| = 0.25, |3 - 2| = 1
    # -> (0.75 + 0.25) * 0.25 + (0.25 + 0.25) * 1 = 0.75
    stage = _stage([1.5, 3.0], [0.25, 0.0], [0.0, math.log(3.0)])
    final = gt + 0.5  # Huber 0.5 * 0.5^2 = 0.125
    precise = gt - 3.0  # Huber 3 - 0.5 = 2.5
    total, parts = stereo_loss([final, precise], [stage], gt)
    assert parts["huber_final"] == pytest.approx(0.125)
    assert parts["huber_precise"] == pytest.approx(2.5)
    assert parts["offset_precise"] == pytest.approx(0.75)
    assert parts["huber"] == pytest.approx(2 * 0.125 + 2.5)
    assert parts["offset"] == pytest.approx(2.0 * 0.75)
    assert total.item() == pytest.approx(2.75 + 1.5)
    assert parts["total"] == pytest.approx(total.item())


def test_perfect_prediction_gives_zero():
    gt = torch.full((2, 1, 8, 8), 16.0)
    stages = [_stage([4.0, 4.0], [0.0, 0.0], [1.0, 2.0], scale=4, h=2, w=2),
              _stage([2.0], [0.0], [0.0], scale=8)]
    total, parts = stereo_loss([gt.clone() for _ in range(4)], stages, gt)
    assert total.item() == pytest.approx(0.0, abs=1e-7)


def test_invalid_gt_pixels_are_ignored():
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(1, 1, 8, 8, generator=g) * 100 + 1
    pred = gt + torch.randn(1, 1, 8, 8, generator=g)
    gt_bad = gt.clone()
    gt_bad[..., 0, :] = 0.0
    gt_bad[..., 1, :] = 250.0
    pred_wild = pred.clone()
    pred_wild[..., :2, :] = 1e4
    ref, _ = stereo_loss([pred[..., 2:, :]], [], gt[..., 2:, :])
    got, _ = stereo_loss([pred_wild], [], gt_bad)
    assert got.item() == pytest.approx(ref.item(), rel=1e-6)
    none_valid, _ = stereo_loss([pred], [], torch.zeros_like(gt))
    assert none_valid.item() == 0.0


def test_loss_decreases_towards_gt():
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(1, 1, 16, 16, generator=g) * 60 + 5
    noise = torch.randn(1, 1, 16, 16, generator=g) * 4
    gt_s = downscale_gt(gt, (4, 4), 4.0)
    cand = torch.stack([gt_s[:, 0] + o for o in (-2.0, 0.0, 2.0)], dim=1)
    cost = torch.tensor([1.0, 1.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 4, 4)
    losses = []
    for a in (1.0, 0.5, 0.25, 0.0):
        # offsets move the candidates towards the truth, costs move mass to the middle one
        stage = FakeStage(cost=cost + a * torch.tensor([-3.0, 0.0, -3.0]).reshape(1, 3, 1, 1),
                          offset=torch.stack([torch.full((1, 4, 4), 2.0 * (1 - a)),
                                              torch.zeros(1, 4, 4),
                                              torch.full((1, 4, 4), -2.0 * (1 - a))], dim=1),
                          candidates=cand, scale=4)
        total, _ = stereo_loss([gt + a * noise], [stage], gt)
        losses.append(total.item())
    assert all(x > y for x, y in zip(losses, losses[1:], strict=False)), losses
    assert losses[-1] == pytest.approx(0.0, abs=1e-5)


def test_sparse_uses_max_pooling_dense_averages_known_pixels():
    gt = torch.zeros(1, 1, 4, 4)
    gt[..., 0, 1] = 8.0
    gt[..., 3, 2] = 12.0
    assert downscale_gt(gt, (1, 1), 4.0, sparse=True).item() == pytest.approx(3.0)
    assert downscale_gt(gt, (1, 1), 4.0, sparse=False).item() == pytest.approx(2.5)
    stage = _stage([3.0], [0.0], [0.0])
    assert offset_loss(stage, gt, sparse=True).item() == pytest.approx(0.0)
    assert offset_loss(stage, gt, sparse=False).item() == pytest.approx(1.25 * 0.5)
    empty = torch.zeros(1, 1, 8, 8)
    empty[..., 0, 0] = 4.0
    pooled = downscale_gt(empty, (2, 2), 4.0)
    assert pooled[0, 0, 0, 0].item() == pytest.approx(1.0) and (pooled.flatten()[1:] == 0).all()


def test_stage_max_disp_is_in_stage_units():
    gt = torch.full((1, 1, 4, 4), 100.0)  # 25 stage px at scale 4: valid below 48
    stage = _stage([20.0], [0.0], [0.0])
    assert offset_loss(stage, gt).item() == pytest.approx(1.25 * 5.0)
    assert offset_loss(stage, gt, max_disp=96.0).item() == 0.0


def test_gradients_reach_cost_offset_and_disparities():
    gt = torch.full((1, 1, 8, 8), 10.0)
    stage = _stage([1.0, 2.0, 3.0], [0.1, -0.2, 0.3], [0.5, 0.1, 0.9], scale=4, h=2, w=2,
                   requires_grad=True)
    d = (gt + 1.5).requires_grad_(True)
    total, _ = stereo_loss([d], [stage], gt, weights=LossWeights())
    total.backward()
    for t in (stage.cost, stage.offset, d):
        assert t.grad is not None and t.grad.abs().sum() > 0


def test_rejects_more_outputs_than_weights_and_wrong_size():
    gt = torch.full((1, 8, 8), 10.0)
    with pytest.raises(ValueError, match="weights"):
        stereo_loss([gt[:, None]] * 5, [], gt)
    with pytest.raises(ValueError, match="full resolution"):
        stereo_loss([torch.zeros(1, 1, 4, 4)], [], gt)


def test_half_precision_stage_outputs_give_float32_loss():
    gt = torch.full((1, 1, 4, 4), 8.0)
    stage = _stage([1.5, 3.0], [0.25, 0.0], [0.0, math.log(3.0)])
    half = FakeStage(cost=stage.cost.bfloat16(), offset=stage.offset.bfloat16(),
                     candidates=stage.candidates.bfloat16(), scale=4)
    loss = offset_loss(half, gt)
    assert loss.dtype == torch.float32
    assert loss.item() == pytest.approx(0.75, rel=1e-2)
