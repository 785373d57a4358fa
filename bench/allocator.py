"""TemporalStereo's forward under glibc's allocator as it is against tsmap's settings.

    .venv/bin/python bench/allocator.py [--variants full:bf16,full:fp32,small:bf16]
        [--rounds 4] [--forwards 5] [--height 384] [--width 1248] [--threads 2] [--json F]

glibc's own behaviour (an mmap threshold that starts at 128 KiB and adapts as mapped blocks
are freed) cannot be restored inside a process once mallopt has set it, so each
measurement is a fresh process: for every round and variant one process with the allocator
untouched ("system") and one after ``tsmap.core.allocator.tune_allocator`` ("tuned"), in
alternation, so drifts in the machine's load fall on both alike. A process builds the
network (random weights, BatchNorm calibrated on the pair as bench/network.py does),
prepares it for inference, runs two untimed forwards and then ``--forwards`` timed
single-pair forwards, and reports their median. Printed per variant: the median over rounds
of the process medians, each round's value, and tuned / system.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path


def child(config: str, precision: str, mode: str, h: int, w: int, forwards: int,
          threads: int) -> None:
    from tsmap.core.allocator import tune_allocator

    if mode == "tuned" and not tune_allocator():
        raise SystemExit("tune_allocator() did not apply (not glibc, or TSMAP_ALLOCATOR set)")
    import torch
    from tsmap.depth.model import TemporalStereo
    from tsmap.depth.precision import autocast, prepare_for_inference
    from tsmap.depth.profile import calibrate_batchnorm
    from tsmap.depth.types import TemporalStereoConfig

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = TemporalStereo(TemporalStereoConfig.named(config)).eval()
    left = torch.rand(1, 3, h, w)
    right = left.roll(-8, dims=-1)
    calibrate_batchnorm(model, left, right)
    model = prepare_for_inference(model, precision)
    times = []
    with torch.inference_mode(), autocast(torch.device("cpu"), precision):
        for _ in range(2):
            model(left, right)
        for _ in range(forwards):
            t = time.perf_counter()
            model(left, right)
            times.append(time.perf_counter() - t)
    print(json.dumps({"median_s": statistics.median(times), "times_s": times}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default="full:bf16,full:fp32,small:bf16",
                    help="comma-separated CONFIG:PRECISION")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--forwards", type=int, default=5)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1248)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", nargs=3, metavar=("CONFIG", "PRECISION", "MODE"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child, args.height, args.width, args.forwards, args.threads)
        return
    variants = [tuple(v.split(":")) for v in args.variants.split(",")]
    res = {f"{c}:{p}": {"system": [], "tuned": []} for c, p in variants}
    for r in range(args.rounds):
        for c, p in variants:
            for mode in ("system", "tuned"):
                cmd = [sys.executable, __file__, "--child", c, p, mode,
                       "--height", str(args.height), "--width", str(args.width),
                       "--forwards", str(args.forwards), "--threads", str(args.threads)]
                out = subprocess.run(cmd, check=True, capture_output=True, text=True)
                med = json.loads(out.stdout.strip().splitlines()[-1])["median_s"]
                res[f"{c}:{p}"][mode].append(med)
                print(f"round {r + 1} {c:5s} {p} {mode:6s} {1e3 * med:7.0f} ms", flush=True)
    print(f"\n{args.height}x{args.width}, {args.threads} threads, median over {args.rounds} "
          "rounds of each process's median single-pair forward:")
    for key, v in res.items():
        s, t = statistics.median(v["system"]), statistics.median(v["tuned"])
        v.update(system_median_s=s, tuned_median_s=t, ratio=t / s)
        print(f"  {key:11s} system {1e3 * s:6.0f} ms, tuned {1e3 * t:6.0f} ms: "
              f"x{t / s:.2f}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
