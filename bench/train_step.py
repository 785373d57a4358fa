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

On a CPU without native bf16 (no ``amx_bf16`` or ``avx512_bf16`` flag) torch emulates it, a
step takes minutes, and only fp32 is measured unless ``--precisions fp32,bf16`` asks for both.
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
    ap.add_argument("--precisions", default=None,
                    help="fp32,bf16 (default: bf16 only where the CPU runs it natively)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from tsmap.depth.precision import cpu_bf16_flags

    native = cpu_bf16_flags()
    precisions = (args.precisions.split(",") if args.precisions
                  else ["fp32", "bf16"] if native else ["fp32"])
    if set(precisions) - {"fp32", "bf16"}:
        raise SystemExit(f"--precisions {args.precisions!r}: expected fp32 and/or bf16")
    if not native:
        print("this CPU has no native bf16 (no amx_bf16 / avx512_bf16 flag): torch emulates it"
              + ("" if "bf16" in precisions else "; measuring fp32 only"))
    torch.set_num_threads(args.threads)
    H, W = (int(v) for v in args.size.lower().split("x"))
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    ceil = {p: _matmul_gflops(dtypes[p]) for p in precisions}
    print(f"matmul 2048^2 on {args.threads} threads: "
          + ", ".join(f"{p} {g:.0f} GFLOP/s" for p, g in ceil.items()))
    result = {"matmul_gflops": ceil, "size": [H, W], "batch": args.batch, "configs": {}}
    for config in args.configs.split(","):
        step = _step_fn(config, (H, W), args.batch)
        times = {p: [] for p in precisions}
        for p in times:
            step(p)  # warm-up: first-call allocations and kernel selection
        for _ in range(args.runs):
            for p in times:
                times[p].append(step(p))
        med = {p: statistics.median(v) for p, v in times.items()}
        cells = ", ".join(f"{p} {t * 1e3:.0f} ms" for p, t in med.items())
        row = {f"{p}_s": t for p, t in med.items()}
        if len(med) == 2:
            row["ratio"] = med["fp32"] / med["bf16"]
            cells += f": x{row['ratio']:.2f}"
        print(f"{config:6s} {H}x{W} batch {args.batch}: {cells} a step (median of {args.runs})")
        result["configs"][config] = {**row, "runs": times}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)


if __name__ == "__main__":
    main()
