"""TemporalStereo network: shapes, building blocks against direct computations, gradients,
parameter counts, lazy imports and a short overfitting run."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from tsmap.depth.blocks import (
    Conv3dNA,
    concat_cost,
    concat_cost_conv,
    convex_combine,
    difference_cost,
    multi_level_cost,
    shift_right,
    topk_disparity,
    warp_right,
)
from tsmap.depth.model import TemporalStereo
from tsmap.depth.stages import truncated_normal_offsets
from tsmap.depth.types import StereoState, TemporalStereoConfig


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return TemporalStereo(TemporalStereoConfig.tiny())


@pytest.mark.parametrize("h,w", [(96, 96), (96, 320), (128, 256)])
def test_output_shapes(tiny, h, w):
    tiny.train()
    x = torch.rand(2, 3, h, w)
    out = tiny(x, x.flip(-1))
    assert out.disparity.shape == (2, 1, h, w)
    assert len(out.disparities) == 4
    assert all(d.shape == (2, 1, h, w) for d in out.disparities)
    precise, fine, coarse = out.stages
    assert (precise.scale, fine.scale, coarse.scale) == (4, 8, 16)
    assert precise.cost.shape == (2, 5, h // 4, w // 4)
    assert fine.cost.shape == (2, 7, h // 8, w // 8)  # 5 offsets + 2 zero past candidates
    assert coarse.cost.shape == (2, 14, h // 16, w // 16)  # 12 + 2
    for st in out.stages:
        assert st.offset.shape == st.cost.shape == st.candidates.shape
        assert bool((st.candidates[:, 1:] >= st.candidates[:, :-1]).all())  # sorted along D
        assert float(st.offset.abs().max()) <= 1.0
    tiny.eval()
    with torch.no_grad():
        ev = tiny(x, x)
    assert ev.disparities is None and ev.stages is None
    assert torch.isfinite(ev.disparity).all()


@pytest.mark.parametrize("h,w", [(100, 128), (128, 200), (64, 128), (128, 64)])
def test_bad_sizes_raise(tiny, h, w):
    x = torch.rand(1, 3, h, w)
    with pytest.raises(ValueError, match=f"{h}x{w}"):
        tiny(x, x)


def test_topk_disparity_hand_made():
    # 3 candidates at one pixel: scores 2, 0, 1 -> top-2 = candidates 0 and 2.
    score = torch.tensor([2.0, 0.0, 1.0]).view(1, 3, 1, 1)
    cand = torch.tensor([10.0, 20.0, 30.0]).view(1, 3, 1, 1)
    off = torch.tensor([0.5, 0.0, -0.5]).view(1, 3, 1, 1)
    d, vals, top = topk_disparity(score, cand, off, k=2)
    e2, e1 = torch.exp(torch.tensor(2.0)), torch.exp(torch.tensor(1.0))
    p0 = e2 / (e2 + e1)
    expected = p0 * 10.5 + (1 - p0) * 29.5
    assert torch.allclose(d.flatten(), expected.view(1), atol=1e-6)
    assert vals.flatten().tolist() == [10.5, 29.5]
    assert top.flatten().tolist() == [2.0, 1.0]


def test_convex_upsampling_of_constant():
    torch.manual_seed(1)
    disp = torch.full((2, 1, 5, 7), 3.25)
    mask = torch.randn(2, 36, 5, 7) * 3
    up = convex_combine(mask, disp)
    assert up.shape == (2, 1, 10, 14)
    # Interior pixels: every neighbour is 3.25, so any convex mix is 2 * 3.25.
    assert torch.allclose(up[..., 2:-2, 2:-2], torch.full_like(up[..., 2:-2, 2:-2], 6.5),
                          atol=1e-5)


def test_convex_upsampling_layout():
    # A mask that puts all weight on the centre neighbour (index 4) for every sub-pixel
    # reproduces nearest-neighbour upsampling x2 with values x2.
    disp = torch.arange(12.0).view(1, 1, 3, 4)
    mask = torch.full((1, 9, 2, 2, 3, 4), -50.0)
    mask[:, 4] = 50.0
    up = convex_combine(mask.view(1, 36, 3, 4), disp)
    ref = F.interpolate(disp * 2, scale_factor=2, mode="nearest")
    assert torch.allclose(up, ref, atol=1e-4)


def test_groupwise_term_against_loop():
    torch.manual_seed(2)
    B, C, D, H, W = 1, 16, 3, 8, 8
    left = torch.randn(B, C, D, H, W)
    right = torch.randn(B, C, D, H, W)
    terms = multi_level_cost(left, right, levels=3, group=8)
    assert [t.shape for t in terms] == [(B, 2, D, H, W)] * 3
    # Level 0 by loops.
    ref0 = torch.zeros(B, 2, D, H, W)
    for g in range(2):
        for d in range(D):
            for y in range(H):
                for x in range(W):
                    s = 0.0
                    for c in range(8 * g, 8 * g + 8):
                        s += float(left[0, c, d, y, x] - right[0, c, d, y, x]) ** 2
                    ref0[0, g, d, y, x] = -s
    assert torch.allclose(terms[0], ref0, atol=1e-4)
    # Level 2: 4x4 block means, compared group-wise; the trilinear resize (align_corners)
    # of a 2x2 grid back to 8x8 keeps the corner values exactly.
    for g in range(2):
        for d in range(D):
            for by, y in ((0, 0), (1, H - 1)):
                for bx, x in ((0, 0), (1, W - 1)):
                    lm = left[0, 8 * g:8 * g + 8, d, 4 * by:4 * by + 4, 4 * bx:4 * bx + 4]
                    rm = right[0, 8 * g:8 * g + 8, d, 4 * by:4 * by + 4, 4 * bx:4 * bx + 4]
                    ref = -((lm.mean(dim=(1, 2)) - rm.mean(dim=(1, 2))) ** 2).sum()
                    assert abs(float(terms[2][0, g, d, y, x] - ref)) < 1e-4


def test_difference_cost_matches_shifted_features():
    torch.manual_seed(3)
    left = torch.randn(1, 16, 4, 10)
    right = torch.randn(1, 16, 4, 10)
    cost = difference_cost(left, right, 5, levels=3, group=8)
    assert cost.shape == (1, 16 + 3 * 2, 5, 4, 10)
    for d in range(5):
        for x in range(10):
            r = right[0, :, :, x - d] if x - d >= 0 else torch.zeros(16, 4)
            assert torch.allclose(cost[0, :16, d, :, x], -(left[0, :, :, x] - r) ** 2)


def test_warp_right_integer_candidates_equal_shift():
    torch.manual_seed(4)
    right = torch.randn(2, 8, 6, 12)
    cand = torch.arange(4.0).view(1, 4, 1, 1).expand(2, 4, 6, 12)
    assert torch.allclose(warp_right(right, cand), shift_right(right, 4), atol=1e-5)
    # A half-pixel candidate is the mean of its two neighbours.
    half = torch.full((2, 1, 6, 12), 1.5)
    w = warp_right(right, half)[:, :, 0]
    ref = 0.5 * (right[..., 1:11] + right[..., 0:10])
    assert torch.allclose(w[..., 2:12], ref[..., 0:10], atol=1e-5)



@pytest.mark.parametrize("levels,bias", [(3, True), (0, False), (2, True)])
def test_concat_cost_conv_equals_the_conv_of_the_concatenated_volume(levels, bias):
    torch.manual_seed(5)
    c, group = 16, 8
    left, right = torch.randn(2, c, 6, 20), torch.randn(2, c, 6, 20)
    cand = 3.0 * torch.rand(2, 4, 6, 20) + torch.arange(4.0).view(1, 4, 1, 1)
    cin = 2 * c + levels * c // group
    conv = Conv3dNA(cin, 7, (1, 3, 3), 1, (0, 1, 1), bias=bias).eval()
    with torch.no_grad():
        conv.norm.running_mean.uniform_(-1, 1)
        conv.norm.running_var.uniform_(0.5, 2)
        direct = conv(concat_cost(left, right, cand, levels, group))
        split = concat_cost_conv(conv, left, right, cand, levels, group)
    assert split.shape == direct.shape == (2, 7, 4, 6, 20)
    torch.testing.assert_close(split, direct, atol=1e-5, rtol=1e-5)
    # The (k, 1, 1) convolution has no planes to split: the direct form.
    dconv = Conv3dNA(cin, 5, (3, 1, 1), 1, (1, 0, 0)).eval()
    with torch.no_grad():
        torch.testing.assert_close(concat_cost_conv(dconv, left, right, cand, levels, group),
                                   dconv(concat_cost(left, right, cand, levels, group)))

def test_gaussian_candidates():
    offs = truncated_normal_offsets(5, 1.0, 4.0)
    assert offs[2] == pytest.approx(0.0, abs=1e-9)
    assert offs[3] == pytest.approx(-offs[1]) and offs[4] == pytest.approx(-offs[0])
    assert offs[4] == pytest.approx(1.2816, abs=1e-3)  # Phi^-1(0.9), truncation negligible
    cfg = TemporalStereoConfig.tiny()
    cfg.candidate_sampling = "gaussian"
    m = TemporalStereo(cfg)
    d = torch.full((1, 1, 2, 3), 7.25)
    for stage in (m.aggregation.fine, m.aggregation.precise):
        got = stage.candidates(d)[0, :, 1, 2]
        assert torch.allclose(got, 7.25 + torch.tensor(offs, dtype=torch.float32), atol=1e-5)


def test_candidates_are_formed_as_released():
    # |hi - lo| * [0, 3, 4, 5, 8] / 8 + min(lo, hi) with lo, hi = d -+ 4: near d = 0 the middle
    # candidate is exactly 0.0 (d + 0 would keep d's tiny value and sort after a zero).
    m = TemporalStereo(TemporalStereoConfig.tiny())
    d = torch.tensor([3e-27, -2e-8, 1.5, 63.3]).view(1, 1, 1, 4)
    got = m.aggregation.fine.candidates(d)
    lo, hi = d - 4, d + 4
    ref = (hi - lo).abs() * (torch.tensor([0.0, 3, 4, 5, 8]) / 8).view(1, 5, 1, 1) + lo
    assert torch.equal(got, ref)
    assert got[0, 2, 0, 0].item() == 0.0 and got[0, 2, 0, 1].item() == 0.0
    assert torch.allclose(got, d + torch.tensor([-4.0, -1, 0, 1, 4]).view(1, 5, 1, 1),
                          atol=1e-5)


def test_single_pair_equals_empty_state(tiny):
    tiny.eval()
    torch.manual_seed(5)
    left, right = torch.rand(1, 3, 96, 128), torch.rand(1, 3, 96, 128)
    K = torch.tensor([[60.0, 0, 64], [0, 60, 32], [0, 0, 1]])
    with torch.no_grad():
        a = tiny(left, right).disparity
        b = tiny(left, right, StereoState(), torch.eye(4), K, 0.5).disparity
    assert torch.equal(a, b)


# Parameters whose gradient is legitimately zero in single-pair training: the past-cost
# embedding sees only zeros (past_conv(0)), so its conv weight and, after BatchNorm of a
# constant, its norm weight get exactly zero gradient (the norm bias still learns).
ZERO_GRAD_SINGLE_PAIR = {
    "aggregation.coarse.past_conv.weight", "aggregation.coarse.past_conv.norm.weight",
    "aggregation.fine.past_conv.weight", "aggregation.fine.past_conv.norm.weight",
}


def test_gradients_reach_every_parameter(tiny, make_pair):
    from tsmap.depth.losses import stereo_loss

    tiny.train()
    tiny.zero_grad(set_to_none=True)
    left, right, gt = make_pair(96, 128)
    out = tiny(left, right)
    loss, _ = stereo_loss(out.disparities, out.stages, gt)
    loss.backward()
    names = dict(tiny.named_parameters())
    no_grad = [n for n, p in names.items() if p.grad is None]
    assert no_grad == []
    zero = {n for n, p in names.items() if float(p.grad.abs().max()) == 0.0}
    assert zero == ZERO_GRAD_SINGLE_PAIR
    # phi is a buffer: in the checkpoint, never trained.
    assert "aggregation.fine.phi" in tiny.state_dict()
    assert "aggregation.fine.phi" not in names
    tiny.zero_grad(set_to_none=True)


def test_full_parameter_counts():
    m = TemporalStereo(TemporalStereoConfig.full())
    c = m.parameter_counts()
    assert c["total"] == pytest.approx(25.83e6, rel=5e-3)
    assert c["trunk"] / 1e6 == pytest.approx(21.66, abs=0.005)
    assert c["fpn"] / 1e6 == pytest.approx(3.13, abs=0.005)
    assert c["coarse"] / 1e6 == pytest.approx(0.63, abs=0.005)
    assert c["fine"] / 1e6 == pytest.approx(0.22, abs=0.005)
    assert c["precise"] / 1e6 == pytest.approx(0.19, abs=0.005)
    assert c["precise_unet"] / 1e6 == pytest.approx(0.15, abs=0.005)
    assert len(m.backbone.shift_blocks()) == 27


def test_config_round_trip_and_validation():
    from tsmap.core.errors import ConfigError

    for name in ("full", "small", "tiny"):
        cfg = TemporalStereoConfig.named(name)
        assert TemporalStereoConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="fpn_channels"):
        TemporalStereoConfig(fpn_channels=(60, 128, 256, 320))
    with pytest.raises(ConfigError, match="bogus"):
        TemporalStereoConfig.from_dict({"bogus": 1})
    assert TemporalStereoConfig.full().differences(TemporalStereoConfig.small()) != []


def test_import_is_light():
    code = ("import sys, tsmap.depth as d; assert 'torch' not in sys.modules; "
            "d.TemporalStereoConfig.full(); assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def _epe(model, left, right, gt):
    """EPE of the function being optimised: training mode (BatchNorm on batch statistics),
    without gradients. At 96x128 with one pair the deepest BatchNorms see a few dozen values
    (2x2 spatial cells at the coarse hourglass' bottom), so eval-mode running statistics
    (unbiased, lagging) differ by a few % per layer and the top-k regression amplifies that:
    eval mode is not a fair measure of fitting at this size."""
    model.train()
    with torch.no_grad():
        d = model(left, right).disparity
    return float((d - gt).abs().mean())


@pytest.mark.slow
def test_overfit_one_pair_cuts_epe(make_pair):
    """120 steps on one textured pair (96x128, disparities 6 / 14 px) with the reference loss
    (depth/losses.py) cut EPE at least 5x.

    Uses the tiny config: the full and small trunks take too long per training step on two
    shared CPU cores for a test (about 0.5-2 CPU s per tiny step, several minutes in all).
    """
    from tsmap.depth.losses import stereo_loss

    torch.manual_seed(0)
    model = TemporalStereo(TemporalStereoConfig.tiny())
    left, right, gt = make_pair(96, 128, disparities=(6.0, 14.0), seed=1)
    before = _epe(model, left, right, gt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    for _ in range(120):
        out = model(left, right)
        loss, _ = stereo_loss(out.disparities, out.stages, gt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    after = _epe(model, left, right, gt)
    assert after * 5 <= before, (before, after)
