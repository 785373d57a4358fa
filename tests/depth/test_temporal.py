"""Temporal mode: residual temporal shift, state carrying, local map and keyframes."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from tsmap.depth.backbone import Backbone, _shifted_inverted_residual
from tsmap.depth.model import TemporalStereo
from tsmap.depth.temporal import motion_exceeds, next_keyframe, temporal_inputs
from tsmap.depth.types import StereoState, TemporalStereoConfig


@pytest.fixture(scope="module")
def tiny_eval():
    torch.manual_seed(0)
    return TemporalStereo(TemporalStereoConfig.tiny()).eval()


@pytest.fixture(scope="module")
def backbone():
    torch.manual_seed(0)
    return Backbone("efficientnetv2_rw_s", 0.25, 0.5, (16, 32, 64, 80)).eval()


def _trunk_reference(bb: Backbone, x: torch.Tensor) -> torch.Tensor:
    # timm's own block forwards, no shift anywhere.
    x = bb.bn1(bb.conv_stem(x))
    for group in (bb.block0, bb.block1, bb.block2, bb.block3, bb.block4):
        x = group(x)
    return x


def test_shift_without_cache_is_unchanged(backbone):
    x = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        feats, caches = backbone(x, None)
        # The same with an explicit empty cache list, and the trunk output vs timm's own.
        feats2, _ = backbone(x, [])
        blk = backbone.shift_blocks()[0]
        inp = torch.randn(2, blk.conv_pw.in_channels, 6, 8)
        mc = int(inp.shape[1] * 0.5)
        same = _shifted_inverted_residual(blk, inp, inp[:, :mc], mc)
        assert torch.allclose(same, blk(inp), atol=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(feats, feats2, strict=True))
    assert len(caches) == len(backbone.shift_blocks()) > 0
    # Caches are the first half of each block's input channels.
    assert all(c.shape[1] == int(blk.conv_pw.in_channels * 0.5)
               for c, blk in zip(caches, backbone.shift_blocks(), strict=True))


def test_shift_replaces_residual_branch_input_only(backbone):
    blk = backbone.shift_blocks()[-1]
    torch.manual_seed(1)
    x = torch.randn(1, blk.conv_pw.in_channels, 3, 4)
    mc = int(x.shape[1] * 0.5)
    cache = torch.randn(1, mc, 3, 4)
    with torch.no_grad():
        out = _shifted_inverted_residual(blk, x, cache, mc)
        shifted = torch.cat([cache, x[:, mc:]], dim=1)
        branch = blk(shifted) - shifted  # timm block = branch(in) + in
        assert torch.allclose(out, branch + x, atol=1e-5)
        assert not torch.allclose(out, blk(x), atol=1e-3)


def test_shift_cache_size_mismatch_raises(backbone):
    x = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        _, caches = backbone(x, None)
        with pytest.raises(ValueError, match="reset"):
            backbone(torch.rand(2, 3, 128, 128), caches)


def _K(h, w, f=80.0):
    return torch.tensor([[f, 0.0, w / 2 - 0.5], [0.0, f, h / 2 - 0.5], [0.0, 0.0, 1.0]])


def test_temporal_forward_carries_state(tiny_eval):
    h, w = 96, 128
    torch.manual_seed(2)
    left, right = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)
    T = torch.eye(4)
    T[2, 3] = -0.2  # moving forward 0.2 m
    state = None
    ds = []
    n_shift = len(tiny_eval.backbone.shift_blocks())
    with torch.no_grad():
        for i in range(4):
            out = tiny_eval(left, right, state, T if state else None, _K(h, w), 0.5,
                            intermediate=True)
            state = out.state
            ds.append(out.stages[1].cost.shape[1])
            assert state.frames == i + 1
            assert len(state.shift_caches) == n_shift
            assert len(state.local_map) == min(i, 3)
            assert state.past_candidates.shape == (1, 2, h // 8, w // 8)
            assert state.prev_disparity.shape == (1, 1, h, w)
            assert not state.prev_disparity.requires_grad
    # Fine-stage depth: 5 offsets + local map (0, 1, 2, 3) + 2 past candidates.
    assert ds == [7, 8, 9, 10]
    # A second run from an empty state repeats frame 1 exactly.
    with torch.no_grad():
        again = tiny_eval(left, right, StereoState(), None, _K(h, w), 0.5)
        first = tiny_eval(left, right)
    assert torch.equal(again.disparity, first.disparity)


def test_temporal_needs_intrinsics(tiny_eval):
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        st = tiny_eval(x, x).state  # no K: fine for a single pair
        with pytest.raises(ValueError, match="K and baseline"):
            tiny_eval(x, x, st, torch.eye(4))


def test_identity_motion_keeps_the_past():
    # With no motion the reprojected previous disparity at H/8 is the previous disparity
    # resized (bilinear, align_corners=True, as released), and past candidates keep their
    # values where the splat lands on the grid.
    h, w = 96, 128
    disp = torch.full((1, 1, h, w), 16.0)
    disp[..., 40:70, 50:90] = 32.0
    state = StereoState(prev_disparity=disp, image_size=(h, w), frames=1,
                        past_candidates=torch.full((1, 2, h // 8, w // 8), 2.0),
                        past_costs=torch.randn(1, 2, h // 8, w // 8))
    K = _K(h, w)
    local, pc, ps = temporal_inputs(state, torch.eye(4, dtype=torch.float64)[None],
                                    K[None].double(), torch.tensor([0.5], dtype=torch.float64),
                                    (h // 8, w // 8), use_local_map=True, local_map_size=3,
                                    use_past_costs=True)
    ref = F.interpolate(disp / 8, size=(h // 8, w // 8), mode="bilinear", align_corners=True)
    assert len(local) == 1
    assert torch.allclose(local[0], ref, atol=1e-4)
    assert torch.allclose(pc, state.past_candidates, atol=1e-4)
    assert torch.allclose(ps, state.past_costs, atol=1e-4)


def test_forward_motion_grows_disparity():
    # Moving 1 m towards a fronto-parallel plane at depth Z scales its disparity by Z/(Z-1).
    h, w = 96, 128
    f, b, Z = 80.0, 0.5, 5.0
    disp = torch.full((1, 1, h, w), f * b / Z)
    state = StereoState(prev_disparity=disp, image_size=(h, w), frames=1)
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 2, 3] = -1.0
    local, _, _ = temporal_inputs(state, T, _K(h, w, f)[None].double(),
                                  torch.tensor([b], dtype=torch.float64), (h // 8, w // 8),
                                  use_local_map=True, local_map_size=3, use_past_costs=True)
    centre = local[0][0, 0, 4:8, 6:10]
    expected = (f / 8) * b / (Z - 1.0)  # H/8 px
    assert torch.allclose(centre, torch.full_like(centre, expected), atol=1e-3)


def test_keyframe_rule():
    def step(tz: float, yaw_deg: float = 0.0) -> torch.Tensor:
        T = torch.eye(4, dtype=torch.float64)[None]
        a = math.radians(yaw_deg)
        T[0, 0, 0], T[0, 0, 2], T[0, 2, 0], T[0, 2, 2] = (math.cos(a), math.sin(a),
                                                          -math.sin(a), math.cos(a))
        T[0, 2, 3] = -tz
        return T

    assert motion_exceeds(step(0.0), 0.0, 0.0)  # 0/0: every frame
    assert not motion_exceeds(step(0.05), 0.1, 15.0)
    assert motion_exceeds(step(0.15), 0.1, 15.0)
    assert motion_exceeds(step(0.0, 20.0), 0.1, 15.0)
    # 0.06 m per frame with a 0.1 m threshold: keyframes at frames 0, 2, 4, ...
    state = StereoState(prev_disparity=torch.ones(1, 1, 4, 4))
    keys = []
    prev_key, key_from_prev = True, None
    for _ in range(6):
        state.prev_is_keyframe, state.key_from_prev = prev_key, key_from_prev
        prev_key, key_from_prev = next_keyframe(state, step(0.06), 0.1, 15.0, 1, "cpu")
        keys.append(prev_key)
    assert keys == [False, True, False, True, False, True]


def test_keyframe_gates_local_map():
    cfg = TemporalStereoConfig.tiny()
    cfg.keyframe_translation_m = 0.1
    cfg.keyframe_rotation_deg = 15.0
    torch.manual_seed(3)
    model = TemporalStereo(cfg).eval()
    h, w = 96, 128
    x = torch.rand(1, 3, h, w)
    T = torch.eye(4)
    T[2, 3] = -0.06
    sizes = []
    state = None
    with torch.no_grad():
        for _ in range(5):
            state = model(x, x, state, T if state else None, _K(h, w), 0.5).state
            sizes.append(len(state.local_map))
    # Frame 0 is a keyframe (pushed at frame 1); frames 2 and 4 are the next ones.
    assert sizes == [0, 1, 1, 2, 2]


def test_switches_and_keyframe_gate_of_temporal_inputs():
    # Everything moves along the previous disparity's flow; the switches only choose what.
    h, w = 96, 128
    g = torch.Generator().manual_seed(4)
    prev = 8 + torch.rand(1, 1, h, w, generator=g)
    older = [torch.full((1, 1, h // 8, w // 8), 0.5), torch.full((1, 1, h // 8, w // 8), 0.25)]
    state = StereoState(prev_disparity=prev, image_size=(h, w), frames=3, local_map=older,
                        past_candidates=torch.full((1, 2, h // 8, w // 8), 1.0),
                        past_costs=torch.randn(1, 2, h // 8, w // 8, generator=g))
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 2, 3] = -0.5
    K, b = _K(h, w)[None].double(), torch.tensor([0.5], dtype=torch.float64)

    def run(**kw):
        args = dict(use_local_map=True, local_map_size=3, use_past_costs=True) | kw
        return temporal_inputs(state, T, K, b, (h // 8, w // 8), **args)

    local, pc, ps = run()
    assert len(local) == 3 and pc.shape == (1, 2, h // 8, w // 8)
    local2, pc2, ps2 = run(use_local_map=False)
    assert local2 == [] and torch.equal(pc2, pc) and torch.equal(ps2, ps)
    local3, pc3, ps3 = run(use_past_costs=False)
    assert pc3 is None and ps3 is None
    assert all(torch.equal(a, b) for a, b in zip(local3, local, strict=True))
    assert len(run(local_map_size=2)[0]) == 2  # the oldest entry is dropped
    # Not a keyframe: the previous disparity is not pushed, the older entries still move.
    state.prev_is_keyframe = False
    local4, _, _ = run()
    assert len(local4) == 2
    assert all(torch.equal(a, b) for a, b in zip(local4, local[1:], strict=True))
