"""The worst pixel of every comparison tests/depth/test_official_outputs.py makes, as it makes it.

    .venv/bin/python bench/official_worst_pixels.py [--threads 2]

bench/official_parity.py feeds every stage our own backbone's features; the test feeds frames 0
and 1 the bundle's stored FPN outputs (so they compare on any CPU) and frame 2 our features only
where they are bit-identical to the reference's. This script runs the test's own path
(``check_frame``) and prints, per frame and stage: the largest error of the stage's disparity
and of its upsampled output, the share of their pixels over the stage tolerance (1e-3 px), and
the upsampling's rounding per unit of its factor (``out max / factor - disp max``, in units of
that tolerance); then the final single-pair disparity and the bookkeeping rows (the temporal
state handed on). The caps of the test (``WORST_PX``, the bookkeeping caps) are set from these
figures; docs/experiments/authors-weights.md records them per CPU.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TEST = ROOT / "tests" / "depth" / "test_official_outputs.py"


def _test_module():
    spec = importlib.util.spec_from_file_location("test_official_outputs", TEST)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(args.threads)
    T = _test_module()
    if not (T.BUNDLE / "official_random_fp16.ckpt").is_file():
        raise SystemExit(f"{T.BUNDLE}: reference bundle not found (it comes with ../shared)")
    par = T._parity()
    bundle = par.Bundle(T.BUNDLE)
    model = bundle.model()
    stored = np.load(T.BUNDLE / "features.npz")
    backbone = par.run_backbone(model, bundle)
    print("backbone bit-identical per frame:", [fr["features_identical"] for fr in backbone])
    print(f"{'frame':5s} {'stage':8s} {'disp max':>10s} {'% > tol':>8s} {'out max':>10s} "
          f"{'% > tol':>8s} {'rounding/tol':>12s}")
    checks = {}
    for t in range(3):
        if f"frame{t}.f4_left" in stored:
            feats = [torch.cat([par._t(stored[f"frame{t}.f{n}_{side}"])
                                for side in ("left", "right")]) for n in (4, 8, 16)]
            x = T._normalised(model, bundle, t)
        elif backbone[t]["features_identical"]:
            feats, x = backbone[t]["feats"], backbone[t]["x"]
        else:
            print(f"{t:<5d} skipped: no stored features and this CPU's are not bit-identical")
            continue
        checks[t] = T.check_frame(par, model, bundle.frames[t], feats, x, t)
        for stage, c in checks[t].items():
            d, o = c.rows["disp"], c.rows["out"]
            rounding = (o.max / c.factor - d.max) / T.TOL
            print(f"{t:<5d} {stage:8s} {d.max:10.3g} {100 * d.frac_over:8.4f} {o.max:10.3g} "
                  f"{100 * o.frac_over:8.4f} {rounding:12.2f}")
    full = torch.from_numpy(bundle.frames[0]["precise.full"])
    returned = F.interpolate(full * 1248 / 1248, size=full.shape[-2:], mode="bilinear",
                             align_corners=True)
    err = (checks[0]["precise"].output - returned).abs()
    print(f"final single pair: max {float(err.max()):.3g} px, "
          f"{100 * float((err > T.TOL).float().mean()):.4f} % > tol")
    rows = par.realistic_rows(bundle)
    for t in (1, 2):
        z = bundle.frames[t]
        state = par._state(bundle.frames[t - 1]["precise.full"], z, "update_map.", bundle)
        rows += par.bookkeeping_rows(f"f{t} state", state, z, "update_map.", bundle)
    print(f"{'bookkeeping':28s} {'unit':4s} {'max':>10s} {'% > 1e-3':>9s} {'f32 error':>10s}")
    for r in rows:
        print(f"{r.name:28s} {r.unit:4s} {r.max:10.3g} {100 * r.frac_over:9.4f} "
              f"{r.float32_error:10.3g}")


if __name__ == "__main__":
    main()
