"""The authors' checkpoint format computes what the released code computes, stage by stage.

Against ``../shared/reference/official_outputs`` (a seeded random full model in the released
format and the released code's own arrays; its README lists them). End to end, a random
network is chaos (one ulp on the input moves the released code's own output by tens of
pixels), so each stage is fed that stage's reference inputs and its outputs are compared:

* coarse, fine and precise of frames 0 and 1 read the bundle's stored FPN outputs, the
  reference's own past memory and local map: they run on any CPU;
* frame 2's stages read our backbone's features (the bundle does not store that frame's), so
  they run where the backbone is bit-identical to the reference's, and skip elsewhere (a CPU
  whose convolution kernels sum in another order: AVX-512 or AMX against the AVX2 EPYC that
  made the bundle);
* the backbone is checked on its own: bit for bit where the kernels are the reference's, and
  everywhere within summation-order differences of the stored features.

bench/official_parity.py prints the same comparisons as a table (with our backbone's
features throughout).
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / ".." / "shared" / "reference" / "official_outputs"
TOL = 1e-3
"""Stage disparities agree to this many px of the stage's resolution (README: Tolerances)."""
COST_TOL = 1e-4
"""Costs and top-2 scores agree to this fraction of the reference's largest magnitude."""
OFFSET_TOL = 1e-4
"""Offset heads agree to this many px."""
FRAC = 1e-3
"""At most this share of a disparity's pixels may exceed TOL (each of them explained by a
top-2 near-tie, see :func:`_unexplained`)."""
WORST_PX = {0: (2e-3, 5e-3), 1: (2e-3, 5e-3), 2: (5.0, 10.0)}
"""Frame -> the largest error any pixel of a stage may have, whatever FRAC lets through:
(its disparity, its upsampled output), in px of their resolutions. Frame 2 holds the
README's top-2 flips (up to 7.7 px at H/8); docs/experiments/authors-weights.md has the
figures behind each cap."""
STAGES = ("coarse", "fine", "precise")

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
def par():
    return _parity()


@pytest.fixture(scope="module")
def bundle(par):
    return par.Bundle(BUNDLE)


@pytest.fixture(scope="module")
def model(bundle):
    return bundle.model()


@pytest.fixture(scope="module")
def backbone(par, model, bundle):
    """Our backbone on frames 0-2, each on the previous frame's shift caches."""
    return par.run_backbone(model, bundle)


def _normalised(model, bundle, t: int) -> torch.Tensor:
    left, right = bundle.pair(t)
    with torch.inference_mode():
        return model.backbone.normalise(torch.cat([left, right]))


def _sha(t: torch.Tensor) -> str:
    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()


@dataclass
class StageCheck:
    """One stage of one frame fed the reference's inputs, against the reference's outputs."""

    rows: dict
    """Quantity -> bench Row: ``disp`` (the top-2 regression at the stage's resolution),
    ``out`` (after the stage's upsampling), ``candidates``, ``cost``, ``offset``,
    ``top-2 scores``."""
    factor: int
    """The upsampling of ``out``: disparity values are multiplied by it."""
    unexplained: int
    """Pixels of ``disp`` over TOL that a top-2 near-tie does not explain."""
    output: torch.Tensor
    """The stage's upsampled disparity (``out``)."""


def _unexplained(err: np.ndarray, ref_score: np.ndarray, ref_values: np.ndarray,
                 score_err: float) -> int:
    """Pixels off by more than TOL that are not a top-2 flip.

    Our scores are the reference's within ``score_err``, so our top-2 set can differ from the
    reference's only where its 2nd and 3rd scores are within 2 * score_err. There the runner-up
    (softmax weight at most 1/2) is swapped for the 3rd candidate, which moves the disparity
    by at most |v2 - v3| / 2, v being candidate + offset."""
    order = np.argsort(-ref_score, axis=1, kind="stable")[:, :3]
    s = np.take_along_axis(ref_score, order, axis=1)
    v = np.take_along_axis(ref_values, order, axis=1)
    tie = (s[:, 1:2] - s[:, 2:3]) <= 2 * score_err
    room = 0.5 * np.abs(v[:, 1:2] - v[:, 2:3]) + TOL
    return int((err > TOL)[~(tie & (err <= room))].sum())


def _check(par, st, out: torch.Tensor, factor: int, z: dict, name: str,
           ref_candidates: np.ndarray, ref_top_scores: np.ndarray) -> StageCheck:
    from tsmap.depth.blocks import topk_disparity

    disp, _, top_scores = topk_disparity(-st.cost, st.candidates, st.offset, 2)
    ref_disp = z[{"coarse": "coarse.disp_h16", "fine": "fine.disp_h8",
                  "precise": "precise.disp"}[name]]
    ref_out = z[{"coarse": "coarse.disp", "fine": "fine.disp", "precise": "precise.full"}[name]]
    ref_cost = z[f"{name}.cost"]
    rows = {"disp": par._diff(f"{name} disp", disp, ref_disp),
            "out": par._diff(f"{name} out", out, ref_out),
            "candidates": par._diff(f"{name} candidates", st.candidates, ref_candidates),
            "cost": par._diff(f"{name} cost", -st.cost, ref_cost, relative=True),
            "offset": par._diff(f"{name} offset", st.offset, z[f"{name}.offset"]),
            "top-2 scores": par._diff(f"{name} top-2 scores", top_scores, ref_top_scores,
                                      relative=True)}
    score_err = float(np.abs(-st.cost.numpy().astype(np.float64) - ref_cost).max())
    err = np.abs(disp.numpy().astype(np.float64) - ref_disp)
    n = _unexplained(err, ref_cost, ref_candidates + z[f"{name}.offset"], score_err)
    return StageCheck(rows, factor, n, out)


def check_frame(par, model, z: dict, feats, x: torch.Tensor, t: int) -> dict[str, StageCheck]:
    """Every stage of frame ``t`` fed the reference's inputs: the FPN outputs ``feats``
    (f4, f8, f16, left and right batched), the normalised images ``x``, and from ``z`` (the
    frame's reference arrays) the previous stage's disparity, the past memory and the local
    map the released code handed that stage."""
    agg = model.aggregation
    f4, f8, f16 = feats
    t_ = par._t
    past16 = past8 = (None, None)
    local: list = []
    if t:
        past16 = (t_(z["coarse.in.past_candidates_h16"]), t_(z["coarse.in.past_costs_h16"]))
        past8 = (t_(z["update_map.out.past_candidates"]), t_(z["update_map.out.past_costs"]))
        local = par._split(z["update_map.out.local_map"])
    # The precise candidates, derived from the reference's fine disparity by the released
    # formula (README: "Derived exactly from stored arrays").
    low, high = z["fine.disp"] - np.float32(4), z["fine.disp"] + np.float32(4)
    frac = (np.array([0, 3, 4, 5, 8], np.float32) / np.float32(8)).reshape(1, 5, 1, 1)
    precise_cand = np.abs(high - low) * frac + np.minimum(low, high)
    precise_top = -np.sort(-z["precise.cost"], axis=1)[:, :2]
    with torch.inference_mode():
        d8, st = agg.coarse(f16[:1], f16[1:], *past16)
        out = {"coarse": _check(par, st, d8, 2, z, "coarse", z["coarse.candidates"],
                                z["coarse.topk_scores"])}
        d4, st = agg.fine(f8[:1], f8[1:], t_(z["coarse.disp"]), local, *past8)
        out["fine"] = _check(par, st, d4, 2, z, "fine", z["fine.candidates"],
                             z["fine.topk_scores"])
        full, _, st, _, _ = agg.precise(f4[:1], f4[1:], t_(z["fine.disp"]), x[:1], x[1:])
        out["precise"] = _check(par, st, full, 4, z, "precise", precise_cand, precise_top)
    return out


@pytest.fixture(scope="module")
def checks(request, par, bundle, model):
    """frame -> {stage: StageCheck}, computed on first use: frames 0 and 1 from the stored FPN
    outputs, frame 2 from our backbone's where it is bit-identical (skips elsewhere)."""
    stored = np.load(BUNDLE / "features.npz")
    done: dict[int, dict[str, StageCheck]] = {}

    def get(t: int) -> dict[str, StageCheck]:
        if t in done:
            return done[t]
        if f"frame{t}.f4_left" in stored:
            feats = [torch.cat([par._t(stored[f"frame{t}.f{n}_{side}"])
                                for side in ("left", "right")]) for n in (4, 8, 16)]
            x = _normalised(model, bundle, t)
        else:
            fr = request.getfixturevalue("backbone")[t]
            if not fr["features_identical"]:
                pytest.skip(f"the bundle stores no FPN outputs of frame {t} and this CPU's "
                            "backbone features are not bit-identical to the reference's (see "
                            "test_backbone_is_bit_identical): its stages would read other inputs")
            feats, x = fr["feats"], fr["x"]
        done[t] = check_frame(par, model, bundle.frames[t], feats, x, t)
        return done[t]

    return get


def test_checkpoint_loads_strictly_with_every_tensor_equal(bundle, model):
    raw = torch.load(bundle.path / "official_random_fp16.ckpt", map_location="cpu",
                     weights_only=True)["state_dict"]
    own = model.state_dict()
    assert list(raw) == list(own)  # the released names, in the released order
    assert all(torch.equal(own[k], v.to(own[k].dtype)) for k, v in raw.items())


@pytest.mark.parametrize("t", [0, 1, 2])
def test_normalised_input_is_bit_identical(bundle, model, t):
    # Elementwise IEEE float32 ops: the same bits on any CPU, so the precise stage's image
    # input is the reference's wherever its features are.
    x = _normalised(model, bundle, t)
    digests = bundle.manifest["digests"][f"frame{t}"]
    assert _sha(x[:1]) == digests["color_aug_left"]["sha256"]
    assert _sha(x[1:]) == digests["color_aug_right"]["sha256"]


def test_backbone_is_bit_identical(backbone):
    if not all(fr["features_identical"] for fr in backbone):
        pytest.skip("this CPU's convolution kernels sum in another order than those of the "
                    "machine that made the bundle, so the features differ in the last bits "
                    "(test_backbone_is_within_summation_order bounds by how much)")
    for fr in backbone:
        assert fr["caches_identical"]  # frames 1 and 2 ran on the previous frame's caches


def test_backbone_is_within_summation_order(bundle, backbone):
    # Another summation order moves features in the last bits; a wrong layer, weight or order
    # of operations moves them by orders of magnitude more. Frame 1 ran on frame 0's caches,
    # and a random full network amplifies last-bit differences, so it is looser than frame 0.
    stored = np.load(bundle.path / "features.npz")
    for t in (0, 1):
        bound = 1e-3 if t == 0 else 1e-2
        for level, f in zip((4, 8, 16), backbone[t]["feats"], strict=True):
            for i, side in enumerate(("left", "right")):
                ref = stored[f"frame{t}.f{level}_{side}"]
                rel = np.abs(f[i:i + 1].numpy() - ref).max() / np.abs(ref).max()
                assert rel <= bound, (t, level, side, rel)
    for t, fr in enumerate(backbone):
        bound = 1e-3 if t == 0 else 1e-2
        assert fr["features_stats_rel"] <= bound, (t, fr["features_stats_rel"])
        # The caches are signed trunk activations whose sums partly cancel: relative to
        # those sums the same last-bit differences weigh more.
        assert len(fr["caches"]) == 27
        assert fr["caches_stats_rel"] <= 1e-2, (t, fr["caches_stats_rel"])


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("t", [0, 1, 2])
def test_stage_outputs(checks, t, stage):
    c = checks(t)[stage]
    r = c.rows
    # Same formula, same ties: the sorted candidates are equal to the bit.
    assert r["candidates"].max == 0.0, r["candidates"]
    assert r["cost"].max < COST_TOL, r["cost"]
    assert r["offset"].max < OFFSET_TOL, r["offset"]
    # A top-2 flip keeps the two best scores (the swapped ones are near-equal).
    assert r["top-2 scores"].max < COST_TOL, r["top-2 scores"]
    # The stage's own regression: within TOL but where a top-2 near-tie picks the other
    # candidate (the cost heads sum in another order than the released ops), and there by no
    # more than that swap can move it.
    assert c.unexplained == 0, r["disp"]
    assert r["disp"].frac_over <= FRAC, r["disp"]
    # Frames 0-1 measured <= 3.4e-4 px here, 9e-4 on the bundle's CPU; frame 2 see WORST_PX.
    assert r["disp"].max <= WORST_PX[t][0], r["disp"]
    # The upsampling is a convex combination of neighbours, values times the factor: no
    # pixel moves by more than the factor times the worst one below it and an allowance for
    # the weights' own rounding. That rounding, per unit of the factor, measured 1.03 TOL in
    # the coarse stage of frame 0 here (AVX-512: 2.6e-3 H/8 px over 2.6e-4 H/16 px) and
    # 0.52 TOL in the fine stage with oneDNN's SSE4.1 kernels: allowed 2 TOL.
    assert r["out"].frac_over <= FRAC, r["out"]
    assert r["out"].max <= c.factor * (r["disp"].max + 2 * TOL), r["out"]
    assert r["out"].max <= WORST_PX[t][1], r["out"]  # frames 0-1 measured <= 2.6e-3 px here


def test_final_single_pair_disparity(checks, bundle):
    # What the released code returns: its full-resolution disparity after `* 1248 / 1248`
    # and a same-size align_corners=True resize (README: Derived exactly).
    full = torch.from_numpy(bundle.frames[0]["precise.full"])
    returned = F.interpolate(full * 1248 / 1248, size=full.shape[-2:], mode="bilinear",
                             align_corners=True)
    c = checks(0)["precise"]
    err = (c.output - returned).abs()
    assert float((err > TOL).float().mean()) <= FRAC
    assert float(err.max()) <= c.factor * (c.rows["disp"].max + TOL), float(err.max())
    assert float(err.max()) <= WORST_PX[0][1], float(err.max())  # measured 5.9e-4 px here


@pytest.mark.parametrize("t", [0, 1, 2])
def test_resizes_between_stages_and_frames(par, bundle, model, t):
    from tsmap.depth.temporal import past_at_coarse, past_memory

    z = bundle.frames[t]
    rows = []
    if t:
        c16, s16 = past_at_coarse(par._t(z["update_map.out.past_candidates"]),
                                  par._t(z["update_map.out.past_costs"]), par.SIZE16)
        rows += [par._diff("past -> H/16 candidates", c16, z["coarse.in.past_candidates_h16"]),
                 par._diff("past -> H/16 costs", s16, z["coarse.in.past_costs_h16"],
                           relative=True)]
    # The memory handed on, from the reference's precise top-2 (the README's recipe).
    score, idx = torch.topk(par._t(z["precise.cost"]), 2, dim=1)
    cand = model.aggregation.precise.candidates(par._t(z["fine.disp"]))
    vals = torch.gather(cand + par._t(z["precise.offset"]), 1, idx)
    mc, ms = past_memory(vals, score, par.SIZE8)
    rows += [par._diff("next past candidates", mc, z["precise.memory_out.disp_sample"]),
             par._diff("next past costs", ms, z["precise.memory_out.cost_volume"],
                       relative=True)]
    for r in rows:
        assert r.max < 1e-5, r


@pytest.fixture(scope="module")
def bookkeeping(par, bundle):
    rows = par.realistic_rows(bundle)
    for t in (1, 2):
        z = bundle.frames[t]
        state = par._state(bundle.frames[t - 1]["precise.full"], z, "update_map.", bundle)
        rows += par.bookkeeping_rows(f"f{t} state", state, z, "update_map.", bundle)
    return rows


@pytest.mark.parametrize("which", ["f1 state", "f2 state", "real"])
def test_bookkeeping_state(bookkeeping, which):
    rows = [r for r in bookkeeping if r.name.startswith(which)]
    n_local = sum("local map" in r.name for r in rows)
    assert n_local == {"f1 state": 1, "f2 state": 2, "real": 1 + 2 + 3 + 3}[which]
    for r in rows:
        # Within 1e-3 px (costs: 1e-4 of the largest) but at near-ties of the softmax splat,
        # where the released float32 output is itself off exact arithmetic (our float64
        # evaluation) by more: there a float32 evaluation that sums in another order may
        # differ from it by as much, and by no more.
        tol = COST_TOL if r.unit == "rel" else TOL
        assert r.frac_over <= FRAC, r
        assert r.max <= max(tol, r.float32_error), r
        # Not the 0.004-24 px float32 error: measured 0 on every row here (bit for bit), at
        # most 0.014 px on an AVX2 CPU against the bundle's first version; x2.
        assert r.max <= (COST_TOL if r.unit == "rel" else 0.03), r


def test_forward_wires_the_reference_state_into_the_stages(par, bundle, model, backbone):
    # Frame 2 through TemporalStereo.forward from frame 1's reference state: the past and the
    # local map reaching the coarse and fine stages are the released code's.
    from tsmap.depth.types import StereoState

    z1, z2 = bundle.frames[1], bundle.frames[2]
    seen = {}
    hooks = [model.aggregation.coarse.register_forward_pre_hook(
                 lambda m, a: seen.setdefault("coarse", a)),
             model.aggregation.fine.register_forward_pre_hook(
                 lambda m, a: seen.setdefault("fine", a))]
    state = StereoState(shift_caches=backbone[1]["caches"],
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
