"""tsmap's TemporalStereo against the released code's own outputs, stage by stage.

    .venv/bin/python bench/official_parity.py [--bundle DIR] [--threads 2] [--json out.json]

The bundle (``../shared/reference/official_outputs``, its README lists every array) holds a
seeded random full model in the released checkpoint format, three KITTI frames at 384x1248 with
K, baseline and poses, and what the released code computed from them: every stage's inputs and
outputs for a single pair and three temporal frames, and its ``update_map`` on four realistic
previous states (SGBM disparities). Each stage here is fed that stage's reference inputs and its
outputs are compared; chaining stages or frames would compare chaos (one float ulp on the input
moves the released code's own output by tens of pixels). Rows:

* backbone: sha256 of the FPN outputs and the 27 temporal-shift caches (bit-identical where
  this CPU's convolution kernels are those of the machine that made the bundle; elsewhere
  they sum in another order and the features differ in the last bits, so the bundle's own
  fallback is compared: sum, mean and largest magnitude of each output, and frame 0's stored
  f16 element by element);
* coarse / fine / precise: disparities in stage px, candidates, costs relative to their largest
  value, offsets; ``fine disp H/8`` is the top-2 regression of the stage's own cost, offset and
  candidates, i.e. the fine stage's output before its convex upsampling;
* past -> H/16, next past memory: the resizes between stages and frames;
* bookkeeping: the local map and past costs handed to frame t, from frame t-1's reference state
  (``fN state``) and on the realistic states (``realK``). The softmax splat is ill-conditioned
  at a few pixels (the released float32 output is itself off a float64 evaluation there;
  docs/experiments/authors-weights.md), so these rows also give that error of the reference
  (``f32 error``, against our own float64 evaluation): a float32 evaluation that sums in
  another order can differ from the reference by as much at those pixels;
* ``f0 chained``: the single pair end to end (our backbone, coarse, fine, precise in a row).

Every stage is fed our backbone's features except the coarse stage of frame 0, which reads
the bundle's stored f16. Where the backbone is not bit-identical the other stages' inputs are
not the reference's and their rows compare chaos (``exact_inputs`` False).

The test suite (tests/depth/test_official_outputs.py) asserts the tolerances on these rows.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / ".." / "shared" / "reference" / "official_outputs"
SIZE = (384, 1248)
SIZE8 = (48, 156)
SIZE16 = (24, 78)


@dataclass
class Row:
    """One compared quantity: |ours - reference| in its unit (px of its resolution, or
    relative to the reference's largest magnitude for costs)."""

    name: str
    max: float
    mean: float
    frac_over: float
    """Fraction of elements above 1e-3 (in the row's unit)."""
    unit: str
    exact_inputs: bool = True
    """Whether the stage was fed exactly the reference's inputs."""
    float32_error: float | None = None
    """Largest |reference - our float64 evaluation| (row unit): how far the released float32
    output itself is from exact arithmetic, where a float64 evaluation exists."""


def _diff(name: str, got, ref: np.ndarray, relative: bool = False, exact: bool = True,
          float64=None) -> Row:
    g = got.detach().float().cpu().numpy()
    if g.shape != ref.shape:
        raise ValueError(f"{name}: shape {g.shape}, reference {ref.shape}")
    scale = float(np.abs(ref).max()) if relative else 1.0
    scale = scale or 1.0
    d = np.abs(g.astype(np.float64) - ref) / scale
    err32 = None
    if float64 is not None:
        err32 = float((np.abs(ref - float64.detach().cpu().numpy()) / scale).max())
    return Row(name, float(d.max()), float(d.mean()), float((d > 1e-3).mean()),
               "rel" if relative else "px", exact, err32)


def _sha(t) -> str:
    return hashlib.sha256(t.detach().contiguous().cpu().numpy().tobytes()).hexdigest()


class Bundle:
    """The reference folder: inputs, weights and the arrays of the released code."""

    def __init__(self, path: Path = BUNDLE):
        self.path = Path(path)
        self.inputs = json.loads((self.path / "inputs.json").read_text())
        self.manifest = json.loads((self.path / "manifest.json").read_text())
        self.frames = [dict(np.load(self.path / f"frame{t}.npz")) for t in range(3)]
        self.realistic = dict(np.load(self.path / "bookkeeping_realistic.npz"))

    def model(self):
        from tsmap.depth import load_checkpoint

        return load_checkpoint(self.path / "official_random_fp16.ckpt")

    def pair(self, t: int):
        """Left and right of frame t as 1 x 3 x H x W float32 ``png / 255``."""
        import torch
        from PIL import Image

        def read(name):
            a = np.asarray(Image.open(self.path / name).convert("RGB")).copy()
            return torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255

        return read(f"left_{t}.png"), read(f"right_{t}.png")

    def K(self):
        import torch

        return torch.tensor(self.inputs["K"], dtype=torch.float64)[None]

    def baseline(self):
        import torch

        return torch.tensor([self.inputs["baseline_m"]], dtype=torch.float64)


def _t(a: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(a))


def _split(a: np.ndarray) -> list:
    return [_t(a[:, i:i + 1]) for i in range(a.shape[1])]


def run_backbone(model, bundle: Bundle) -> list[dict]:
    """Per frame: normalised images, FPN features (f4, f8, f16, left and right batched),
    whether features and shift caches equal the released ones bit for bit, and the largest
    relative difference of the features' (and the caches') sum, mean and largest magnitude
    against the manifest's (``features_stats_rel``, ``caches_stats_rel``)."""
    import torch

    def stats_rel(t, ref) -> float:
        a = t.detach().double().cpu().numpy()
        return max(abs(float(a.sum()) - ref["sum_f64"]) / abs(ref["sum_f64"]),
                   abs(float(a.mean()) - ref["mean_f64"]) / abs(ref["mean_f64"]),
                   abs(float(np.abs(a).max()) - ref["absmax"]) / ref["absmax"])

    out, caches = [], None
    with torch.inference_mode():
        for t in range(3):
            left, right = bundle.pair(t)
            x = model.backbone.normalise(torch.cat([left, right]))
            feats, caches = model.backbone(x, caches)
            dg = bundle.manifest["digests"][f"frame{t}"]
            feats_ok = all(_sha(f[s:s + 1]) == dg[f"features.f{n}_{side}"]["sha256"]
                           for f, n in zip(feats, (4, 8, 16), strict=True)
                           for s, side in ((0, "left"), (1, "right")))
            caches_ok = len(caches) == len(dg["shift_caches_out"]) and all(
                _sha(c) == ref["sha256"] for c, ref in zip(caches, dg["shift_caches_out"],
                                                           strict=True))
            rel = max(stats_rel(f[s:s + 1], dg[f"features.f{n}_{side}"])
                      for f, n in zip(feats, (4, 8, 16), strict=True)
                      for s, side in ((0, "left"), (1, "right")))
            rel_caches = max((stats_rel(c, ref) for c, ref in zip(
                caches, dg["shift_caches_out"], strict=True)), default=0.0)
            out.append({"x": x, "feats": feats, "caches": caches, "features_identical": feats_ok,
                        "caches_identical": caches_ok, "features_stats_rel": rel,
                        "caches_stats_rel": rel_caches})
    return out


def _state(prev_disp: np.ndarray, z: dict, prefix: str, bundle: Bundle):
    from tsmap.depth.types import StereoState

    lm = z.get(prefix + "in.local_map")
    return StereoState(prev_disparity=_t(prev_disp),
                       past_candidates=_t(z[prefix + "in.past_candidates"]),
                       past_costs=_t(z[prefix + "in.past_costs"]),
                       local_map=[] if lm is None else _split(lm), K=bundle.K(),
                       baseline=bundle.baseline(), image_size=SIZE)


def bookkeeping_rows(tag: str, state, z: dict, prefix: str, bundle: Bundle) -> list[Row]:
    """``temporal_inputs`` on a reference state against the released ``update_map``."""
    import torch
    from tsmap.depth.temporal import temporal_inputs

    T = _t(z[prefix + "in.T_past_to_now"]).double()
    with torch.inference_mode():
        # (float32, float64) of each: the released precision and the yardstick of its error
        local, cand, score = zip(*(temporal_inputs(state, T, bundle.K(), bundle.baseline(),
                                                   SIZE8, use_local_map=True, local_map_size=3,
                                                   use_past_costs=True, dtype=dtype)
                                   for dtype in (torch.float32, torch.float64)), strict=True)
    ref = z[prefix + "out.local_map"]
    if len(local[0]) != ref.shape[1]:
        raise ValueError(f"{tag}: {len(local[0])} local-map entries, reference {ref.shape[1]}")
    rows = [_diff(f"{tag} local map [{i}]", e, ref[:, i:i + 1], float64=e64)
            for i, (e, e64) in enumerate(zip(*local, strict=True))]
    rows.append(_diff(f"{tag} past candidates", cand[0], z[prefix + "out.past_candidates"],
                      float64=cand[1]))
    rows.append(_diff(f"{tag} past costs", score[0], z[prefix + "out.past_costs"],
                      relative=True, float64=score[1]))
    return rows


def stage_rows(model, frames: list[dict], bundle: Bundle, chained: bool = True) -> list[Row]:
    """Every stage of every frame fed the reference inputs (see the module docstring);
    ``chained`` adds the single pair end to end."""
    import torch
    from tsmap.depth.blocks import topk_disparity
    from tsmap.depth.temporal import past_at_coarse, past_memory

    agg = model.aggregation
    rows: list[Row] = []
    stored = np.load(bundle.path / "features.npz")
    with torch.inference_mode():
        for t, fr in enumerate(frames):
            z, tag = bundle.frames[t], f"f{t}"
            x = fr["x"]
            f4, f8, f16 = fr["feats"]
            # Rows of stages fed our features are the reference's comparison only where the
            # backbone is bit-identical; frame 0's coarse stage reads the stored f16 instead.
            row = functools.partial(_diff, exact=bool(fr["features_identical"]))
            coarse_row = functools.partial(_diff, exact=True) if t == 0 else row
            f16_in = f16 if t else torch.cat([_t(stored["frame0.f16_left"]),
                                              _t(stored["frame0.f16_right"])])
            pc16 = ps16 = pc8 = ps8 = None
            local: list = []
            if t:
                pc8 = _t(z["update_map.out.past_candidates"])
                ps8 = _t(z["update_map.out.past_costs"])
                local = _split(z["update_map.out.local_map"])
                c16, s16 = past_at_coarse(pc8, ps8, SIZE16)
                rows.append(_diff(f"{tag} past -> H/16 candidates", c16,
                                  z["coarse.in.past_candidates_h16"]))
                rows.append(_diff(f"{tag} past -> H/16 costs", s16, z["coarse.in.past_costs_h16"],
                                  relative=True))
                pc16 = _t(z["coarse.in.past_candidates_h16"])
                ps16 = _t(z["coarse.in.past_costs_h16"])
            d8, st = agg.coarse(f16_in[:1], f16_in[1:], pc16, ps16)
            rows += [coarse_row(f"{tag} coarse disp H/8", d8, z["coarse.disp"]),
                     coarse_row(f"{tag} coarse candidates", st.candidates, z["coarse.candidates"]),
                     coarse_row(f"{tag} coarse cost", -st.cost, z["coarse.cost"], relative=True),
                     coarse_row(f"{tag} coarse offset", st.offset, z["coarse.offset"])]
            d4, st = agg.fine(f8[:1], f8[1:], _t(z["coarse.disp"]), local, pc8, ps8)
            dh8, _, _ = topk_disparity(-st.cost, st.candidates, st.offset, 2)
            rows += [row(f"{tag} fine disp H/8", dh8, z["fine.disp_h8"]),
                     row(f"{tag} fine candidates", st.candidates, z["fine.candidates"]),
                     row(f"{tag} fine cost", -st.cost, z["fine.cost"], relative=True),
                     row(f"{tag} fine offset", st.offset, z["fine.offset"])]
            full, d4p, st, _, _ = agg.precise(f4[:1], f4[1:], _t(z["fine.disp"]), x[:1], x[1:])
            rows += [row(f"{tag} precise disp H/4", d4p, z["precise.disp"]),
                     row(f"{tag} precise full", full, z["precise.full"]),
                     row(f"{tag} precise cost", -st.cost, z["precise.cost"], relative=True),
                     row(f"{tag} precise offset", st.offset, z["precise.offset"])]
            # The memory handed on, from the reference top-2 (the bundle README's recipe).
            score, idx = torch.topk(_t(z["precise.cost"]), 2, dim=1)
            cand = agg.precise.candidates(_t(z["fine.disp"]))
            vals = torch.gather(cand + _t(z["precise.offset"]), 1, idx)
            mc, ms = past_memory(vals, score, SIZE8)
            rows += [_diff(f"{tag} next past candidates", mc, z["precise.memory_out.disp_sample"]),
                     _diff(f"{tag} next past costs", ms, z["precise.memory_out.cost_volume"],
                           relative=True)]
            if t:
                state = _state(bundle.frames[t - 1]["precise.full"], z, "update_map.", bundle)
                rows += bookkeeping_rows(f"{tag} state", state, z, "update_map.", bundle)
            if t == 0 and chained:
                # The single pair end to end from our own stage outputs.
                d8c, _ = agg.coarse(f16[:1], f16[1:], None, None)
                d4c, _ = agg.fine(f8[:1], f8[1:], d8c, [], None, None)
                fullc, _, _, _, _ = agg.precise(f4[:1], f4[1:], d4c, x[:1], x[1:])
                rows.append(row("f0 chained final", fullc, z["precise.full"]))
    return rows


def realistic_rows(bundle: Bundle) -> list[Row]:
    """The released ``update_map`` on four realistic previous states."""
    R = bundle.realistic
    rows: list[Row] = []
    for k in range(1, 5):
        p = f"step{k}."
        rows += bookkeeping_rows(f"real{k}", _state(R[p + "in.prev_disp"], R, p, bundle), R, p,
                                 bundle)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", type=Path, default=BUNDLE)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    bundle = Bundle(args.bundle)
    model = bundle.model()
    frames = run_backbone(model, bundle)
    for t, fr in enumerate(frames):
        print(f"frame {t}: FPN outputs identical {fr['features_identical']} (sum, mean, "
              f"largest magnitude within {fr['features_stats_rel']:.1e} relative), "
              f"27 shift caches identical {fr['caches_identical']} (within "
              f"{fr['caches_stats_rel']:.1e})")
    rows = stage_rows(model, frames, bundle) + realistic_rows(bundle)
    print(f"{'quantity':32s} {'unit':4s} {'max':>10s} {'mean':>10s} {'% > 1e-3':>9s} "
          f"{'f32 error':>10s}  inputs")
    for r in rows:
        err32 = "" if r.float32_error is None else f"{r.float32_error:.3g}"
        print(f"{r.name:32s} {r.unit:4s} {r.max:10.3g} {r.mean:10.3g} {100 * r.frac_over:9.3f} "
              f"{err32:>10s}  {'exact' if r.exact_inputs else 'ours (not bit-identical)'}")
    if args.json:
        args.json.write_text(json.dumps([r.__dict__ for r in rows], indent=1))


if __name__ == "__main__":
    main()
