"""TemporalStereo network benchmark: parameters, MACs, inference time per precision, and the
agreement of bf16 with fp32 on trained weights and real frames.

    .venv/bin/python bench/network.py [--config full] [--height 384] [--width 1248]
        [--runs 3] [--threads 2] [--precision fp32,bf16] [--baseline] [--compile]
        [--allocator tuned|system] [--json out.json]
    .venv/bin/python bench/network.py --agreement [--weights depth/weights/default.pt]
        [--drive ../shared/data/kitti_raw/2011_09_26/2011_09_26_drive_0009_sync]
        [--frames 51] [--threads 2] [--json out.json]

Timing (random weights, BatchNorm statistics calibrated on the benchmark pair so the
activations have a trained network's scale; ``--raw-init`` keeps them as initialised):
* Parameters per part, against the reference (25.83 M: trunk 21.66, FPN 3.13, coarse 0.63,
  fine 0.22, precise 0.19 of which the RGB UNet 0.15).
* MACs from our own counter: forward hooks on Conv2d/Conv3d/ConvTranspose2d/3d/Linear plus a
  TorchFunctionMode for matmul/mm/bmm/einsum, attributed to backbone / coarse / fine / precise
  (reference: 101.6 G = 78.8 + 5.1 + 3.4 + 14.3). torch.utils.flop_counter gives a
  cross-check.
* For each ``--precision`` the inference form of the network (depth/precision.py: BatchNorm
  folded, channels-last, bf16 conv weights for bf16) and, with ``--baseline``, the model as
  loaded (fp32, BatchNorm unfolded, contiguous weights): single-pair and temporal (steady
  state: 3 local-map entries, past costs, shift caches) forwards, all variants interleaved
  after a warm-up, median of ``--runs``. Achieved GFLOP/s (2 x MACs / time) next to the
  torch.matmul 2048 x 2048 ceiling of the same dtype, measured in the same run (before and
  after the timings, best of both). The load average is printed: the absolute numbers are
  this machine's at that load; the ratios are the robust part. ``--compile`` adds each
  precision with a torch.compile'd backbone (its warm-up, compilation included, is printed).
  ``--allocator system`` leaves glibc's allocator as it is (tsmap's commands tune it,
  core/allocator.py); bench/allocator.py compares the two.

Agreement (``--agreement``, trained weights, real frames): the drive's frames through
TemporalStereoEstimator at fp32 as loaded (BatchNorm unfolded), fp32 prepared (folded) and
bf16, in lockstep, single-pair and temporal (ground-truth poses, as bench/depth_eval.py):
mean / max |disparity difference| against the unfolded fp32 run over every pixel (single
pairs: of the frames with a scan; temporal: of every frame), and EPE
and D1 against the Velodyne disparity of the frames that have a scan (depth/metrics.py, the
scoring of bench/depth_eval.py).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tsmap.core.allocator import tune_allocator
from tsmap.depth.model import TemporalStereo
from tsmap.depth.precision import autocast, compile_backbone, prepare_for_inference
from tsmap.depth.profile import calibrate_batchnorm, count_macs, matmul_gflops, synchronize
from tsmap.depth.types import TemporalStereoConfig

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DRIVE = ROOT / ".." / "shared" / "data" / "kitti_raw" / "2011_09_26" / \
    "2011_09_26_drive_0009_sync"
DEFAULT_WEIGHTS = ROOT / "depth" / "weights" / "default.pt"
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


def _load() -> tuple[float, float, float]:
    return tuple(round(v, 2) for v in os.getloadavg())


def timing(args, report: dict) -> None:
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
    if not args.raw_init:
        calibrate_batchnorm(model, left, right)
    report.update(config=args.config, size=[H, W], device=str(dev),
                  threads=torch.get_num_threads(), batchnorm_calibrated=not args.raw_init)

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

    variants: dict[str, tuple[nn.Module, str]] = {}
    if args.baseline:
        variants["fp32 as loaded"] = (model, "fp32")
    for p in args.precision.split(","):
        variants[p] = (prepare_for_inference(copy.deepcopy(model), p), p)
        if args.compile:
            net = prepare_for_inference(copy.deepcopy(model), p)
            compile_backbone(net)
            variants[p + " compiled"] = (net, p)
    dtypes = {p: {"fp32": torch.float32, "bf16": torch.bfloat16,
                  "fp16": torch.float16}[p] for _, p in variants.values()}
    ceiling = {p: [matmul_gflops(dev, dtype=dt)] for p, dt in dtypes.items()}

    def run(m, prec, state):
        synchronize(dev)
        t = time.perf_counter()
        with torch.inference_mode(), autocast(dev, prec):
            out = m(left, right, state, T if state else None, K, 0.54)
        synchronize(dev)
        return time.perf_counter() - t, out.state

    states = {}
    for name, (m, prec) in variants.items():  # warm-up, then a steady temporal state
        t0 = time.perf_counter()
        run(m, prec, None)
        _, s = run(m, prec, None)
        for _ in range(3):
            _, s = run(m, prec, s)
        states[name] = s
        if name.endswith("compiled"):
            warm = time.perf_counter() - t0
            report.setdefault("compile_warmup_s", {})[name] = round(warm, 1)
            print(f"  {name}: warm-up with compilation {warm:.0f} s")
    load_before = _load()
    single = {k: [] for k in variants}
    temporal = {k: [] for k in variants}
    for _ in range(args.runs):  # interleaved, so drift in machine load hits all alike
        for name, (m, prec) in variants.items():
            ts, _ = run(m, prec, None)
            tt, states[name] = run(m, prec, states[name])
            single[name].append(ts)
            temporal[name].append(tt)
    load_after = _load()
    for p, dt in dtypes.items():
        ceiling[p].append(matmul_gflops(dev, dtype=dt))
    report["load_average"] = {"before": load_before, "after": load_after}
    print(f"inference on {dev} ({torch.get_num_threads()} threads), median of {args.runs}, "
          f"load average {load_before[0]} -> {load_after[0]}:")
    rows = {}
    for name, (_, prec) in variants.items():
        ms, mt = statistics.median(single[name]), statistics.median(temporal[name])
        ceil = max(ceiling[prec])
        g = 2 * macs["total"] / ms / 1e9
        rows[name] = dict(precision=prec, single_s=[round(v, 4) for v in single[name]],
                          temporal_s=[round(v, 4) for v in temporal[name]],
                          single_median_s=round(ms, 4), temporal_median_s=round(mt, 4),
                          temporal_overhead_pct=round(100 * (mt / ms - 1), 1),
                          achieved_gflops_single=round(g, 1),
                          achieved_gflops_temporal=round(2 * tmacs["total"] / mt / 1e9, 1),
                          matmul_2048_gflops=round(ceil, 1),
                          pct_of_ceiling=round(100 * g / ceil, 1))
        print(f"  {name:15s} single {ms * 1e3:7.0f} ms, temporal {mt * 1e3:7.0f} ms "
              f"({rows[name]['temporal_overhead_pct']:+.1f} %); {g:6.1f} GFLOP/s = "
              f"{rows[name]['pct_of_ceiling']:.0f} % of the {prec} matmul ceiling "
              f"({ceil:.0f} GFLOP/s)")
    report["variants"] = rows
    # The temporal-only work outside the stages (reprojection + splatting of the local map
    # and past costs), timed alone: robust to the load swings that blur end-to-end numbers.
    from tsmap.depth.temporal import temporal_inputs

    name = next(iter(variants))
    cfg = model.cfg
    bb = torch.tensor([0.54], dtype=torch.float64, device=dev)
    warp_times = []
    with torch.inference_mode():
        for _ in range(10):
            synchronize(dev)
            t = time.perf_counter()
            temporal_inputs(states[name], T[None].double(), K[None].double(), bb,
                            (H // 8, W // 8), use_local_map=cfg.local_map,
                            local_map_size=cfg.local_map_size, use_past_costs=cfg.past_costs)
            synchronize(dev)
            warp_times.append(time.perf_counter() - t)
    mw = statistics.median(warp_times)
    extra = 100 * (tmacs["total"] / macs["total"] - 1)
    report.update(warp_median_ms=round(mw * 1e3, 2), temporal_extra_macs_pct=round(extra, 2))
    print(f"  temporal-only work: +{extra:.2f} % MACs, reprojection/splatting {mw * 1e3:.1f} ms")
    base = "fp32 as loaded" if args.baseline else "fp32"
    if base in rows:
        for name, r in rows.items():
            if name != base:
                print(f"  {name} against {base}: single x"
                      f"{rows[base]['single_median_s'] / r['single_median_s']:.2f}, temporal x"
                      f"{rows[base]['temporal_median_s'] / r['temporal_median_s']:.2f}")


def agreement(args, report: dict) -> None:
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.core.geometry import relative_pose
    from tsmap.depth.checkpoint import load_checkpoint
    from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator
    from tsmap.depth.metrics import aggregate, disparity_metrics

    seq = KittiRawSequence(args.drive)
    n = min(args.frames, len(seq)) if args.frames else len(seq)
    poses = seq.gt_poses()
    scanned = set(seq.gt_disparity_frames())
    report.update(weights=str(args.weights), drive=str(args.drive), frames=n)
    unfolded = load_checkpoint(args.weights)
    print(f"agreement on {args.drive} ({n} frames), weights {args.weights} "
          f"({unfolded.cfg.trunk_channel_multiplier}x trunk), load average {_load()[0]}")
    for mode in ("single", "temporal"):
        ests = {"fp32 as loaded": TemporalStereoEstimator(
                    EstimatorConfig(mode=mode, device="cpu", precision="fp32",
                                    lr_check=False),
                    model=unfolded),
                "fp32": TemporalStereoEstimator(EstimatorConfig(
                    weights=str(args.weights), mode=mode, device="cpu", precision="fp32",
                    lr_check=False)),
                "bf16": TemporalStereoEstimator(EstimatorConfig(
                    weights=str(args.weights), mode=mode, device="cpu", precision="bf16",
                    lr_check=False))}
        diffs = {k: [] for k in ests if k != "fp32 as loaded"}
        maxd = dict.fromkeys(diffs, 0.0)
        per = {k: [] for k in ests}
        times = {k: [] for k in ests}
        for i in range(n):
            if mode == "single" and i not in scanned:
                continue  # single pairs need no history: only the scored frames run
            f = seq[i]
            rel = None if i == 0 or mode == "single" else relative_pose(poses[i], poses[i - 1])
            out = {}
            for k, est in ests.items():
                t0 = time.perf_counter()
                out[k] = est(f, rel)
                times[k].append(time.perf_counter() - t0)
                if f.gt_disparity is not None:
                    per[k].append(disparity_metrics(out[k].disparity, f.gt_disparity,
                                                    pred_valid=out[k].valid))
            ref = out["fp32 as loaded"].disparity
            for k in diffs:
                d = np.abs(out[k].disparity - ref)
                diffs[k].append(float(d.mean()))
                maxd[k] = max(maxd[k], float(d.max()))
        res = {}
        scores = {k: aggregate(v)["all"] for k, v in per.items() if v}
        for k in ests:
            row = {"ms_per_frame": round(1000 * float(np.median(times[k])), 1)}
            if k in scores:
                row.update(epe=round(scores[k]["epe"], 4), d1=round(scores[k]["d1"], 3),
                           lidar_px=int(scores[k]["n"]))
            if k in diffs:
                row.update(mean_abs_diff_px=round(float(np.mean(diffs[k])), 5),
                           max_abs_diff_px=round(maxd[k], 4))
            res[k] = row
        report[mode] = res
        print(f"  {mode}:")
        for k, row in res.items():
            txt = (f"    {k:15s} EPE {row.get('epe', float('nan')):.3f} px, D1 "
                   f"{row.get('d1', float('nan')):.2f} % ({row.get('lidar_px', 0)} LiDAR px)")
            if "mean_abs_diff_px" in row:
                txt += (f"; against fp32 as loaded: mean |diff| {row['mean_abs_diff_px']:.4f} "
                        f"px, max {row['max_abs_diff_px']:.3f} px")
            print(txt + f"; {row['ms_per_frame']:.0f} ms/frame")
        if "bf16" in res and "fp32" in res and "d1" in res["bf16"]:
            print(f"    bf16 - fp32: D1 {res['bf16']['d1'] - res['fp32']['d1']:+.3f} points")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="full")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1248)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="fp32,bf16",
                    help="comma-separated precisions to time (fp32, bf16; fp16 on CUDA)")
    ap.add_argument("--baseline", action="store_true",
                    help="also time the model as loaded (fp32, BatchNorm unfolded)")
    ap.add_argument("--compile", action="store_true",
                    help="also time each precision with a torch.compile'd backbone")
    ap.add_argument("--agreement", action="store_true",
                    help="bf16 against fp32 on trained weights and real frames instead")
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--drive", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", type=int, default=0, help="frames of the drive (0: all)")
    ap.add_argument("--raw-init", action="store_true",
                    help="time the random network with its BatchNorm statistics as "
                         "initialised (default: calibrated on the benchmark pair)")
    ap.add_argument("--allocator", choices=("tuned", "system"), default="tuned",
                    help="tuned: tsmap's allocator settings (core/allocator.py, what tsmap "
                         "commands use); system: glibc's as they are")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.allocator == "tuned":
        tune_allocator()
    report: dict = {}
    if args.agreement:
        agreement(args, report)
    else:
        timing(args, report)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
