"""Frames per second of the synthetic world renderer (both eyes, disparity, occlusion, masks).

Usage: python bench/synthetic_fps.py [--scene street] [--frames 12] [--height H --width W]
       [--threads 2]

Prints wall-clock and process-CPU frames/s over the rendered frames (the first frame, which
builds lookup tables, is rendered before timing starts). On a shared machine the CPU figure is
the one that reflects the renderer; the wall figure includes time other processes took.
"""

from __future__ import annotations

import argparse
import time

from tsmap.app.datasets.synthetic import make_synthetic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="street")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="1 renders the eyes one after the other")
    args = ap.parse_args()
    seq = make_synthetic(scene=args.scene, frames=args.frames + 1, height=args.height,
                         width=args.width, seed=args.seed, threads=args.threads)
    seq.render(0)
    walls, cpus = [], []
    for i in range(1, args.frames + 1):
        w0, c0 = time.perf_counter(), time.process_time()
        seq.render(i)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    c = seq.calib
    n = len(walls)
    import os

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"synthetic {args.scene} {c.width}x{c.height}, {n} frames "
          f"({len(seq.scene.statics)} static primitives), threads {args.threads}, "
          f"{os.cpu_count()} CPUs, load average {load:.1f}")
    print(f"wall: {n / sum(walls):.2f} frames/s (best frame {1 / min(walls):.2f} frames/s)")
    print(f"cpu:  {n / sum(cpus):.2f} frames/s (best frame {1 / min(cpus):.2f} frames/s)")


if __name__ == "__main__":
    main()
