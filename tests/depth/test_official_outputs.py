"""The authors' checkpoint format computes what the released code computes, stage by stage.

Against ``../shared/reference/official_outputs`` (a seeded random full model in the released
format and the released code's own arrays; its README lists them). Each stage is fed that
stage's reference inputs (bench/official_parity.py does the feeding and prints the table):
end-to-end comparison of a random network is chaos, one ulp on the input moves the released
code's own output by tens of pixels.

The bundle stores only frame 0's f16 of the FPN outputs; the other stage inputs are our
backbone's, which equal the reference bit for bit only where this CPU's convolution kernels
are those of the machine that made the bundle (an AVX-512 one: an AVX2 CPU sums in another
order). Elsewhere the backbone is checked the bundle's documented way (sums and magnitudes;
frame 0's f16 element by element), the coarse stage of frame 0 still reads exact inputs, and
the stages fed our features are skipped: their inputs are not the reference's.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / ".." / "shared" / "reference" / "official_outputs"

pytestmark = pytest.mark.skipif(
    not (BUNDLE / "official_random_fp16.ckpt").is_file(),
    reason=f"reference bundle {BUNDLE} is absent (it comes with ../shared)")


def _parity():
    spec = importlib.util.spec_from_file_location("official_parity",
                                                  ROOT / "bench" / "official_parity.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def run():
    par = _parity()
    bundle = par.Bundle(BUNDLE)
    model = bundle.model()
    frames = par.run_backbone(model, bundle)
    # Not chained: end to end, stage-level float noise meets the top-2 / sort chaos.
    rows = par.stage_rows(model, frames, bundle, chained=False) + par.realistic_rows(bundle)
    rows = {r.name: r for r in rows}
    return par, bundle, model, frames, rows


def _rows(rows, *, contains: str, prefix: str = ""):
    got = [r for name, r in rows.items() if contains in name and name.startswith(prefix)]
    assert got, f"no row matches {prefix!r}...{contains!r}"
    return got


def test_checkpoint_loads_strictly_with_every_tensor_equal(run):
    _, bundle, model, _, _ = run
    raw = torch.load(bundle.path / "official_random_fp16.ckpt", map_location="cpu",
                     weights_only=True)["state_dict"]
    own = model.state_dict()
    assert list(raw) == list(own)  # the released names, in the released order
    assert all(torch.equal(own[k], v.to(own[k].dtype)) for k, v in raw.items())


def test_backbone_matches_the_reference(run):
    _, bundle, _, frames, _ = run
    if all(fr["features_identical"] for fr in frames):
        for fr in frames:
            assert fr["caches_identical"]  # frames 1 and 2 ran on the previous frame's caches
        return
    # Not bit-identical: summation order only. A wrong layer, weight or order of operations
    # moves these by orders of magnitude more (a random full network amplifies last-bit
    # differences, so frame 2, two caches later, is looser than frame 0).
    stored = np.load(bundle.path / "features.npz")
    f16 = frames[0]["feats"][2].numpy()
    for i, side in enumerate(("left", "right")):
        ref = stored[f"frame0.f16_{side}"]
        assert np.abs(f16[i:i + 1] - ref).max() <= 1e-3 * np.abs(ref).max(), side
    for t, fr in enumerate(frames):
        bound = 1e-3 if t == 0 else 1e-2
        assert fr["features_stats_rel"] <= bound, (t, fr["features_stats_rel"])
        # The caches are signed trunk activations whose sums partly cancel: relative to
        # those sums the same last-bit differences weigh more (here 1.5e-3 to 2.9e-3).
        assert len(fr["caches"]) == 27
        assert fr["caches_stats_rel"] <= 1e-2, (t, fr["caches_stats_rel"])


def _exact_or_skip(rows):
    """The rows whose stage read exactly the reference's inputs; skips when none did."""
    exact = [r for r in rows if r.exact_inputs]
    if not exact:
        pytest.skip("this CPU's backbone features are not bit-identical to the reference's "
                    "(see test_backbone_matches_the_reference), so these stages were fed "
                    "other inputs than the released code's")
    return exact


@pytest.mark.parametrize("stage", ["coarse", "fine", "precise"])
def test_stage_outputs(run, stage):
    rows = {r.name: r for r in _exact_or_skip(
        [r for name, r in run[4].items() if f" {stage} " in name])}
    for t in range(3):
        p = f"f{t} {stage} "
        if p + "candidates" not in rows:
            continue
        for r in _rows(rows, prefix=p, contains="disp"):
            # Stage pixels of that resolution. The separable pooling, in-place cost volumes
            # and row-gather warp of the fast path sum in another order than the released
            # code's ops, so a near-tie of the top-k can pick the other candidate: that moves
            # a pixel by up to a fraction of the candidate spacing, the rest stays within
            # 1e-3 px (the same rule as the final disparity below).
            assert r.frac_over <= 1e-3, r
        for r in _rows(rows, prefix=p, contains="cost"):
            assert r.max < 1e-4, r  # relative to the largest cost
        for r in _rows(rows, prefix=p, contains="offset"):
            assert r.max < 1e-4, r
        if stage != "precise":
            # Same formula, same ties: the sorted candidates are equal to the bit.
            assert rows[p + "candidates"].max == 0.0


def test_final_single_pair_disparity(run):
    (r,) = _exact_or_skip([run[4]["f0 precise full"]])
    assert r.frac_over <= 1e-3, r  # full-resolution px, as the stages above


def test_resizes_between_stages_and_frames(run):
    rows = run[4]
    for r in _rows(rows, contains="next past") + _rows(rows, contains="past -> H/16"):
        assert r.max < 1e-5, r


@pytest.mark.parametrize("which", ["f1 state", "f2 state", "real"])
def test_bookkeeping_state(run, which):
    rows = _rows(run[4], prefix=which, contains="")
    n_local = sum("local map" in r.name for r in rows)
    assert n_local == {"f1 state": 1, "f2 state": 2, "real": 1 + 2 + 3 + 3}[which]
    for r in rows:
        # Within 1e-3 px (costs: 1e-4 of the largest) but at near-ties of the softmax splat,
        # where the released float32 output is itself off exact arithmetic (our float64
        # evaluation) by more: there a float32 evaluation that sums in another order may
        # differ from it by as much.
        tol = 1e-4 if r.unit == "rel" else 1e-3
        assert r.frac_over <= 1e-3, r
        assert r.max <= max(tol, r.float32_error), r


def test_forward_wires_the_reference_state_into_the_stages(run):
    # Frame 2 through TemporalStereo.forward from frame 1's reference state: the past and the
    # local map reaching the coarse and fine stages are the released code's.
    par, bundle, model, frames, _ = run
    from tsmap.depth.types import StereoState

    z1, z2 = bundle.frames[1], bundle.frames[2]
    seen = {}
    hooks = [model.aggregation.coarse.register_forward_pre_hook(
                 lambda m, a: seen.setdefault("coarse", a)),
             model.aggregation.fine.register_forward_pre_hook(
                 lambda m, a: seen.setdefault("fine", a))]
    state = StereoState(shift_caches=frames[1]["caches"],
                        prev_disparity=par._t(z1["precise.full"]),
                        past_candidates=par._t(z1["precise.memory_out.disp_sample"]),
                        past_costs=par._t(z1["precise.memory_out.cost_volume"]),
                        local_map=par._split(z1["update_map.out.local_map"]),
                        K=bundle.K(), baseline=bundle.baseline(), image_size=par.SIZE, frames=2)
    left, right = bundle.pair(2)
    T = np.asarray(bundle.inputs["cur_from_prev"]["2"])
    try:
        with torch.inference_mode():
            out = model(left, right, state, T, bundle.K(), bundle.baseline())
    finally:
        for h in hooks:
            h.remove()
    _, _, c16, s16 = seen["coarse"]
    _, _, _, local, c8, s8 = seen["fine"]

    def close(got, ref, tol=1e-3):
        return np.abs(got.float().numpy() - ref).max() < tol * max(1.0, np.abs(ref).max())

    assert close(c16, z2["coarse.in.past_candidates_h16"])
    assert close(s16, z2["coarse.in.past_costs_h16"], 1e-4)
    assert close(c8, z2["update_map.out.past_candidates"])
    assert close(s8, z2["update_map.out.past_costs"], 1e-4)
    assert close(torch.cat(list(local), dim=1), z2["update_map.out.local_map"])
    # The local map handed on is the one the fine stage read (prev_info['local_map']).
    assert close(torch.cat(out.state.local_map, dim=1), z2["update_map.out.local_map"])
    assert torch.isfinite(out.disparity).all() and out.disparity.shape == (1, 1, 384, 1248)
