"""Precision and inference preparation: the fast blocks equal the reference operations,
BatchNorm folding keeps the answer, bf16 stays close to fp32, 'auto' follows the hardware."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tsmap.core.errors import ConfigError, WeightsError
from tsmap.depth.blocks import box_pool3d, warp_right
from tsmap.depth.model import TemporalStereo
from tsmap.depth.precision import (
    PREPARED_ATTR,
    autocast,
    cpu_bf16_flags,
    fold_batchnorm,
    prepare_for_inference,
    resolve_precision,
)
from tsmap.depth.types import TemporalStereoConfig

CL3 = torch.channels_last_3d


def _randomise_batchnorm(model: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial running statistics and affine terms (fresh BatchNorms fold to identity)."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(1 + 0.2 * torch.randn(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))


@pytest.mark.parametrize("mode", ["avg", "max"])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_box_pool3d_equals_pytorch_pooling(mode, layout):
    torch.manual_seed(0)
    x = torch.randn(2, 5, 7, 9, 11)
    if layout == "channels_last":
        x = x.contiguous(memory_format=CL3)
    ref = (F.avg_pool3d if mode == "avg" else F.max_pool3d)(x, 5, 1, 2)
    out = box_pool3d(x, 5, mode)
    assert out.shape == ref.shape
    assert out.is_contiguous(memory_format=CL3)
    if mode == "max":
        assert torch.equal(out, ref)
    else:
        assert torch.allclose(out, ref, atol=1e-6)
    with pytest.raises(ValueError, match="median"):
        box_pool3d(x, 5, "median")


def test_box_pool3d_bf16_average_accumulates_in_fp32():
    torch.manual_seed(1)
    x = torch.randn(1, 8, 6, 10, 12)
    ref = F.avg_pool3d(x, 5, 1, 2)
    out = box_pool3d(x.bfloat16(), 5, "avg")
    assert out.dtype == torch.bfloat16
    # Only the input and the one output rounding: relative error ~2^-8 of the values.
    assert float((out.float() - ref).abs().max()) < 2e-2


def test_warp_right_equals_grid_sample():
    torch.manual_seed(2)
    right = torch.randn(2, 8, 6, 20)
    cand = torch.rand(2, 5, 6, 20) * 24 - 2  # some taps fall off either edge
    b, c, h, w = right.shape
    xs = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w)
    ys = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1)
    gx = (xs - cand) * (2.0 / (w - 1)) - 1.0
    gy = (ys * (2.0 / (h - 1)) - 1.0).expand(b, 5, h, w)
    grid = torch.stack([gx, gy], dim=-1).view(b, 5 * h, w, 2)
    ref = F.grid_sample(right, grid, mode="bilinear", padding_mode="zeros",
                        align_corners=True).view(b, c, 5, h, w)
    out = warp_right(right, cand)
    assert out.is_contiguous(memory_format=CL3)
    assert torch.allclose(out, ref, atol=1e-4)


def test_warp_right_gradients_match_grid_sample():
    torch.manual_seed(3)
    right = torch.randn(1, 4, 3, 10, requires_grad=True)
    cand = (torch.rand(1, 3, 3, 10) * 6 + 0.25).requires_grad_(True)
    warp_right(right, cand).pow(2).sum().backward()
    g_right, g_cand = right.grad.clone(), cand.grad.clone()
    right.grad = cand.grad = None
    xs = torch.arange(10.0).view(1, 1, 1, 10)
    ys = torch.arange(3.0).view(1, 1, 3, 1)
    gx = (xs - cand) * (2.0 / 9) - 1.0
    gy = (ys * (2.0 / 2) - 1.0).expand(1, 3, 3, 10)
    grid = torch.stack([gx, gy], dim=-1).view(1, 9, 10, 2)
    F.grid_sample(right, grid, align_corners=True).pow(2).sum().backward()
    assert torch.allclose(g_right, right.grad, atol=1e-4)
    assert torch.allclose(g_cand, cand.grad, atol=1e-3)


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_folding_keeps_the_fp32_answer(name, make_pair):
    torch.manual_seed(4)
    model = TemporalStereo(TemporalStereoConfig.named(name)).eval()
    _randomise_batchnorm(model)
    left, right, _ = make_pair(96, 160)
    with torch.no_grad():
        ref = model(left, right)
        T = torch.eye(4, dtype=torch.float64)
        T[2, 3] = -0.3
        K = torch.tensor([[80.0, 0, 80], [0, 80, 48], [0, 0, 1]])
        ref2 = model(left, right, ref.state, T, K, 0.5).disparity
        n_bn = sum(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d))
                   for m in model.modules())
        assert fold_batchnorm(model) == 0
        assert n_bn > 50
        out = model(left, right)
        # The same state in: the state is a top-k choice of candidates, and one near-tie
        # picked the other way (random weights have many) would change the next frame's
        # inputs, not say anything about the folding.
        out2 = model(left, right, ref.state, T, K, 0.5).disparity
    assert float((out.disparity - ref.disparity).abs().max()) <= 1e-3
    assert float((out2 - ref2).abs().max()) <= 1e-3


def test_refold_matches_a_fresh_fold_after_the_weights_move(make_pair):
    import copy

    from tsmap.depth.precision import refold

    torch.manual_seed(5)
    model = TemporalStereo(TemporalStereoConfig.tiny()).eval()
    _randomise_batchnorm(model)
    prepared = copy.deepcopy(model)
    folded: list = []
    assert fold_batchnorm(prepared, folded) == 0
    assert len(folded) > 50 and all(len(f) == 4 for f in folded)
    with torch.no_grad():  # as a training step would: every weight, BatchNorm's included
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    refold(prepared, model, folded)
    fresh = copy.deepcopy(model)
    fold_batchnorm(fresh)
    left, right, _ = make_pair(96, 160)
    with torch.no_grad():
        a = prepared(left, right).disparity
        b = fresh(left, right).disparity
        c = model(left, right).disparity
    assert float((a - b).abs().max()) <= 1e-3
    assert float((a - c).abs().max()) <= 1e-3


def test_fold_refuses_training_mode():
    model = TemporalStereo(TemporalStereoConfig.tiny()).train()
    with pytest.raises(ValueError, match="eval"):
        fold_batchnorm(model)


def test_prepared_model_is_refused_by_save(tmp_path):
    from tsmap.depth.checkpoint import save_checkpoint

    model = prepare_for_inference(TemporalStereo(TemporalStereoConfig.tiny()), "fp32")
    assert getattr(model, PREPARED_ATTR) == "fp32"
    with pytest.raises(WeightsError, match="prepared for inference"):
        save_checkpoint(model, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_bf16_close_to_fp32_and_keeps_float32_where_it_matters(make_pair):
    # Runs on any CPU: without native bf16 the kernels emulate it (slower, same rounding).
    torch.manual_seed(5)
    ref_model = TemporalStereo(TemporalStereoConfig.tiny()).eval()
    _randomise_batchnorm(ref_model)
    bf = TemporalStereo(TemporalStereoConfig.tiny())
    bf.load_state_dict(ref_model.state_dict())
    prepare_for_inference(bf, "bf16")
    convs = [m for m in bf.modules() if isinstance(m, torch.nn.Conv2d)]
    assert any(m.weight.dtype == torch.bfloat16 for m in convs)
    heads = bf.aggregation.precise.pred_heads.cost_head[1]
    assert heads.weight.dtype == torch.float32  # a Float32 layer keeps its weights
    # The coarse and fine stages run in fp32 at inference (depth/model.py FLOAT32_IN_EVAL),
    # the precise stage and the trunk in bf16.
    assert bf.aggregation.coarse.init3d[0].conv[0].weight.dtype == torch.float32
    assert bf.aggregation.fine.init3d[0].conv[0].weight.dtype == torch.float32
    assert bf.aggregation.precise.init3d[0].conv[0].weight.dtype == torch.bfloat16
    # What reads the image stays float32: bf16 would round each pixel to about a grey level.
    assert bf.backbone.conv_stem.weight.dtype == torch.float32
    assert bf.aggregation.precise.refinement.conv2[0].weight.dtype == torch.float32
    assert bf.aggregation.precise.refinement.conv2[1].weight.dtype == torch.bfloat16
    assert bf.backbone.block1[0][0].conv_exp.weight.dtype == torch.bfloat16
    left, right, gt = make_pair(96, 160)
    with torch.inference_mode():
        ref = ref_model(left, right).disparity
        with autocast("cpu", "bf16"):
            out = bf(left, right)
    assert out.disparity.dtype == torch.float32
    stage = out.state.past_candidates
    assert stage.dtype == torch.float32
    # Random weights amplify differences far more than trained ones (next test); this guards
    # against a broken path (wrong layout, a lost fp32 cast), which moves pixels by many px.
    # Measured here: mean 0.076 px, 99th percentile 1.11 px, max 1.33 px.
    diff = (out.disparity - ref).abs().flatten()
    assert float(diff.mean()) < 0.15
    assert float(torch.quantile(diff, 0.99)) < 2.0
    assert float(diff.max()) < 2.7  # measured 1.34 px (AVX512-BF16), 1.33 before; x2


def test_bf16_close_to_fp32_with_the_bundled_weights(make_pair):
    # Trained weights: bf16's rounding stays a fraction of the network's own error (fp32 EPE
    # 0.72 px on this pair). Measured: mean 0.0095 px, 99th percentile 0.075 px (max 0.14);
    # the bounds leave 3x for CPUs whose bf16 kernels round in another order.
    from tsmap.app.estimators import BUNDLED_WEIGHTS
    from tsmap.depth.checkpoint import load_checkpoint

    fp32 = load_checkpoint(BUNDLED_WEIGHTS).eval()
    bf = prepare_for_inference(load_checkpoint(BUNDLED_WEIGHTS).eval(), "bf16")
    left, right, _ = make_pair(96, 160)
    with torch.inference_mode():
        ref = fp32(left, right).disparity
        with autocast("cpu", "bf16"):
            out = bf(left, right).disparity
    diff = (out - ref).abs().flatten()
    assert float(diff.mean()) < 0.03
    assert float(torch.quantile(diff, 0.99)) < 0.25
    assert float(diff.max()) < 0.42  # measured 0.13 px (AVX512-BF16), 0.14 before; x3


def test_resolve_precision():
    assert resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu") == "bf16"
    assert resolve_precision("auto", "cpu") == ("bf16" if cpu_bf16_flags() else "fp32")
    with pytest.raises(ConfigError, match="fp16"):
        resolve_precision("fp16", "cpu")
    with pytest.raises(ConfigError, match="half"):
        resolve_precision("half", "cpu")


def test_cpu_flags_parsing(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx512f avx512_bf16 amx_tile\n")
    cpu_bf16_flags.cache_clear()
    try:
        assert cpu_bf16_flags(str(info)) == ("avx512_bf16",)
        info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2\n")
        cpu_bf16_flags.cache_clear()
        assert cpu_bf16_flags(str(info)) == ()
        assert cpu_bf16_flags(str(tmp_path / "missing")) == ()
    finally:
        cpu_bf16_flags.cache_clear()


def test_compile_failure_falls_back_to_eager(monkeypatch, caplog, make_pair):
    from tsmap.depth.precision import compile_backbone

    def broken_compile(fn, **kwargs):
        def run(*args, **kw):
            raise RuntimeError("C compiler not found\nlong traceback")
        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    torch.manual_seed(6)
    model = prepare_for_inference(TemporalStereo(TemporalStereoConfig.tiny()), "fp32")
    left, right, _ = make_pair(96, 128)
    with torch.inference_mode():
        ref = model(left, right).disparity
        compile_backbone(model)
        with caplog.at_level("WARNING"):
            out = model(left, right).disparity
            again = model(left, right).disparity
    assert torch.equal(out, ref) and torch.equal(again, ref)
    warnings = [r for r in caplog.records if "torch.compile" in r.getMessage()]
    assert len(warnings) == 1 and "C compiler not found" in warnings[0].getMessage()


def test_box_pool3d_max_gradients_match_pytorch():
    torch.manual_seed(7)
    x = torch.randn(1, 3, 6, 7, 8, requires_grad=True)
    F.max_pool3d(x, 5, 1, 2).pow(2).sum().backward()
    ref = x.grad.clone()
    x.grad = None
    box_pool3d(x, 5, "max").pow(2).sum().backward()
    assert torch.allclose(x.grad, ref)
    y = torch.randn(1, 3, 6, 7, 8, requires_grad=True)
    F.avg_pool3d(y, 5, 1, 2).pow(2).sum().backward()
    ref = y.grad.clone()
    y.grad = None
    box_pool3d(y, 5, "avg").pow(2).sum().backward()
    assert torch.allclose(y.grad, ref, atol=1e-6)
