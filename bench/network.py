"""TemporalStereo network benchmark: parameters, MACs per stage, inference time.

    .venv/bin/python bench/network.py [--config full] [--height 384] [--width 1248]
        [--runs 3] [--threads 2] [--device cpu] [--json out.json]

* Parameters per part, against the reference (25.83 M: trunk 21.66, FPN 3.13, coarse 0.63,
  fine 0.22, precise 0.19 of which the RGB UNet 0.15).
* MACs from our own counter: forward hooks on Conv2d/Conv3d/ConvTranspose2d/3d/Linear plus a
  TorchFunctionMode for matmul/mm/bmm/einsum, attributed to backbone / coarse / fine / precise
  (reference: 101.6 G = 78.8 + 5.1 + 3.4 + 14.3). torch.utils.flop_counter gives a
  cross-check.
* Inference time single-pair vs temporal (steady state: 3 local-map entries, past costs,
  shift caches), interleaved after a warm-up, median of ``--runs``; achieved GFLOP/s
  (2 x MACs / time) next to a torch.matmul 2048 x 2048 float32 measurement in the same run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch import nn
from tsmap.depth.model import TemporalStereo
from tsmap.depth.profile import count_macs, matmul_gflops, synchronize
from tsmap.depth.types import TemporalStereoConfig

REFERENCE_PARAMS_M = {"total": 25.83, "trunk": 21.66, "fpn": 3.13, "coarse": 0.63,
                      "fine": 0.22, "precise": 0.19, "precise_unet": 0.15}
REFERENCE_GMACS = {"backbone": 78.8, "coarse": 5.1, "fine": 3.4, "precise": 14.3,
                   "total": 101.6}
def flop_counter_macs(model: nn.Module, *inputs) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    fc = FlopCounterMode(display=False)
    with torch.no_grad(), fc:
        model(*inputs)
    return fc.get_total_flops() / 2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="full")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1248)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--amp", default="none", choices=("none", "bf16", "fp16"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    model = TemporalStereo(TemporalStereoConfig.named(args.config)).eval().to(dev)
    H, W = args.height, args.width
    left = torch.rand(1, 3, H, W, device=dev)
    right = left.roll(-8, dims=-1)
    K = torch.tensor([[721.5 * W / 1242, 0, W / 2 - 0.5], [0, 721.5 * H / 375, H / 2 - 0.5],
                      [0, 0, 1]], device=dev)
    T = torch.eye(4, device=dev)
    T[2, 3] = -0.8
    report: dict = {"config": args.config, "size": [H, W], "device": str(dev),
                    "threads": torch.get_num_threads()}

    counts = model.parameter_counts()
    report["params_M"] = {k: round(v / 1e6, 3) for k, v in counts.items()}
    print(f"parameters ({args.config}), M (reference in brackets):")
    for k, v in counts.items():
        ref = REFERENCE_PARAMS_M.get(k) if args.config == "full" else None
        print(f"  {k:13s} {v / 1e6:7.3f}" + (f"  [{ref}]" if ref else ""))

    macs = count_macs(model, left, right)
    report["gmacs"] = {k: round(v / 1e9, 2) for k, v in macs.items()}
    print(f"MACs at 1x3x{H}x{W}, single pair, G (reference in brackets):")
    for k in ("backbone", "coarse", "fine", "precise", "other", "total"):
        if k in macs:
            ref = REFERENCE_GMACS.get(k) if (args.config == "full" and (H, W) == (384, 1248)) \
                else None
            print(f"  {k:9s} {macs[k] / 1e9:7.2f}" + (f"  [{ref}]" if ref else ""))
    with torch.no_grad():
        st = None
        for _ in range(4):  # steady state: 3 local-map entries
            st = model(left, right, st, T if st else None, K, 0.54).state
    tmacs = count_macs(model, left, right, st, T, K, 0.54)
    report["gmacs_temporal"] = round(tmacs["total"] / 1e9, 2)
    fc = flop_counter_macs(model, left, right)
    report["gmacs_flop_counter"] = round(fc / 1e9, 2)
    print(f"  temporal (steady state) total {tmacs['total'] / 1e9:.2f}; "
          f"torch.utils.flop_counter single pair {fc / 1e9:.2f}")

    use_amp = dev.type == "cuda" and args.amp != "none"
    amp_dtype = torch.bfloat16 if args.amp == "bf16" else torch.float16

    def run(state):
        synchronize(dev)
        t = time.perf_counter()
        with torch.inference_mode(), torch.autocast(dev.type, dtype=amp_dtype,
                                                    enabled=use_amp):
            out = model(left, right, state, T if state else None, K, 0.54)
        synchronize(dev)
        return time.perf_counter() - t, out.state

    _, _ = run(None)  # warm-up
    _, state = run(None)
    for _ in range(3):
        _, state = run(state)
    single, temporal = [], []
    for _ in range(args.runs):
        ts, _ = run(None)
        tt, state = run(state)
        single.append(ts)
        temporal.append(tt)
    ms, mt = statistics.median(single), statistics.median(temporal)
    mm = matmul_gflops(dev)
    # The temporal-only work outside the stages (reprojection + splatting of the local map
    # and past costs), timed alone: robust to load swings that blur the end-to-end numbers.
    from tsmap.depth.temporal import temporal_inputs

    cfg = model.cfg
    Tb = T[None].double()
    Kb = K[None].double()
    bb = torch.tensor([0.54], dtype=torch.float64, device=dev)
    warp_times = []
    with torch.inference_mode():
        for _ in range(10):
            synchronize(dev)
            t = time.perf_counter()
            temporal_inputs(state, Tb, Kb, bb, (H // 8, W // 8), use_local_map=cfg.local_map,
                            local_map_size=cfg.local_map_size, use_past_costs=cfg.past_costs)
            synchronize(dev)
            warp_times.append(time.perf_counter() - t)
    mw = statistics.median(warp_times)
    extra_macs_pct = 100 * (tmacs["total"] / macs["total"] - 1)
    report.update(single_s=[round(v, 4) for v in single],
                  temporal_s=[round(v, 4) for v in temporal],
                  single_median_s=round(ms, 4), temporal_median_s=round(mt, 4),
                  temporal_overhead_pct=round(100 * (mt / ms - 1), 1),
                  achieved_gflops_single=round(2 * macs["total"] / ms / 1e9, 1),
                  achieved_gflops_temporal=round(2 * tmacs["total"] / mt / 1e9, 1),
                  matmul_2048_gflops=round(mm, 1), warp_median_ms=round(mw * 1e3, 2),
                  temporal_extra_macs_pct=round(extra_macs_pct, 2),
                  temporal_overhead_estimate_pct=round(extra_macs_pct + 100 * mw / ms, 2))
    print(f"inference on {dev} ({torch.get_num_threads()} threads), median of {args.runs}: "
          f"single {ms * 1e3:.0f} ms, temporal {mt * 1e3:.0f} ms "
          f"({report['temporal_overhead_pct']:+.1f} %)")
    print(f"temporal-only work: +{extra_macs_pct:.2f} % MACs, reprojection/splatting "
          f"{mw * 1e3:.1f} ms -> estimated overhead "
          f"{report['temporal_overhead_estimate_pct']:.2f} % of the single-pair time")
    print(f"achieved {report['achieved_gflops_single']} GFLOP/s single, "
          f"{report['achieved_gflops_temporal']} temporal; torch.matmul 2048^2 fp32 "
          f"{report['matmul_2048_gflops']} GFLOP/s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
