"""Training step time, fp32 against bf16 autocast (fp32 master weights), per network config.

    .venv/bin/python bench/train_step.py [--configs small,full] [--size 256x512] [--batch 2]
        [--runs 3] [--threads 2] [--json out.json]

One single-pair step as ``tsmap train`` takes it (train mode, intermediate outputs, the
reference loss, backward, gradient clipping at 0.1, RMSprop), on a fixed random batch with a
smooth random disparity as ground truth. For each config the precisions take turns after one
warm-up step each, and the median of ``--runs`` is reported with the ratio fp32 / bf16, in
one process (this machine's speed drifts; the ratio is the robust part). The bf16 and fp32
matmul ceilings of the same run are printed beside them: the ratio a step can reach is
bounded by theirs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


def _matmul_gflops(dtype, n: int = 2048, reps: int = 8) -> float:
    import torch

    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def _step_fn(config: str, size: tuple[int, int], batch: int, seed: int = 0):
    import torch
    import torch.nn.functional as F
    from tsmap.depth.losses import stereo_loss
    from tsmap.depth.model import TemporalStereo
    from tsmap.depth.types import TemporalStereoConfig

    torch.manual_seed(seed)
    model = TemporalStereo(TemporalStereoConfig.named(config)).train()
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4)
    H, W = size
    left = torch.rand(batch, 3, H, W)
    right = torch.roll(left, -8, dims=-1)
    coarse = torch.rand(batch, 1, H // 16, W // 16) * 40 + 4
    gt = F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)

    def step(precision: str) -> float:
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = model(left, right, intermediate=True)
        loss, _ = stereo_loss([d.float() for d in out.disparities], out.stages, gt)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        opt.step()
        return time.perf_counter() - t

    return step


def main() -> None:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="small,full")
    ap.add_argument("--size", default="256x512")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    H, W = (int(v) for v in args.size.lower().split("x"))
    ceil = {"fp32": _matmul_gflops(torch.float32), "bf16": _matmul_gflops(torch.bfloat16)}
    print(f"matmul 2048^2 on {args.threads} threads: fp32 {ceil['fp32']:.0f} GFLOP/s, "
          f"bf16 {ceil['bf16']:.0f} GFLOP/s (x{ceil['bf16'] / ceil['fp32']:.2f})")
    result = {"matmul_gflops": ceil, "size": [H, W], "batch": args.batch, "configs": {}}
    for config in args.configs.split(","):
        step = _step_fn(config, (H, W), args.batch)
        times = {"fp32": [], "bf16": []}
        for p in times:
            step(p)  # warm-up: first-call allocations and kernel selection
        for _ in range(args.runs):
            for p in times:
                times[p].append(step(p))
        med = {p: statistics.median(v) for p, v in times.items()}
        ratio = med["fp32"] / med["bf16"]
        print(f"{config:6s} {H}x{W} batch {args.batch}: fp32 {med['fp32'] * 1e3:.0f} ms, "
              f"bf16 {med['bf16'] * 1e3:.0f} ms a step (median of {args.runs}): x{ratio:.2f}")
        result["configs"][config] = {"fp32_s": med["fp32"], "bf16_s": med["bf16"],
                                     "ratio": ratio, "runs": times}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)


if __name__ == "__main__":
    main()
