"""SGBM's time per frame on a KITTI raw drive: variants side by side, and where the time goes.

Usage: python bench/sgbm_speed.py [DRIVE_DIR] [--frames 0:51:5] [--rounds 3]
       [--variant NAME=JSON ...] [--threads N] [--profile]

Each variant is an SgbmConfig (``base`` = the defaults; ``--variant lo='{"lr_check": false}'``
adds one) with an optional ``"threads"`` key (cv2.setNumThreads while it runs). The variants
run interleaved, frame by frame and round by round, on the same decoded frames, so a shared,
noisy machine slows them alike; printed: the median and mean ms of one SgbmEstimator call per
variant, and its ratio to the first variant's (the median of the per-frame ratios).
``--profile``: the first variant's call split into its parts (each matcher's passes, named
by the disparity range it searches, the left-right check, the confidence terms, the rest).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


def _frames(spec: str) -> list[int]:
    if ":" in spec:
        a, b, *s = (int(v) for v in spec.split(":"))
        return list(range(a, b, s[0] if s else 1))
    return [int(v) for v in spec.split(",") if v.strip()]


def profile(est, frames) -> dict[str, float]:
    """Mean ms per frame of each part of ``est``'s call, timed by wrapping the module's
    functions and the matchers' compute."""
    from tsmap.depth import sgbm as mod

    parts: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                parts[name] = parts.get(name, 0.0) + (time.perf_counter() - t0) * 1e3
        return wrapper

    saved = {n: getattr(mod, n) for n in ("lr_consistent", "spread_confidence",
                                           "texture_confidence", "_grey")}
    for n, fn in saved.items():
        setattr(mod, n, timed(n, fn))
    make = est._matcher
    wrapped: dict = {}

    class Timed:
        def __init__(self, m, name):
            self.m, self.name = m, name

        def compute(self, a, b):
            return timed(self.name, self.m.compute)(a, b)

    def matcher(min_d, num):
        m = make(min_d, num)
        name = f"matcher [{min_d}, {min_d + num})"
        return wrapped.setdefault((min_d, num), Timed(m, name))
    est._matcher = matcher
    try:
        total = 0.0
        for f in frames:
            t0 = time.perf_counter()
            est(f)
            total += (time.perf_counter() - t0) * 1e3
    finally:
        for n, fn in saved.items():
            setattr(mod, n, fn)
        est._matcher = make
    n = len(frames)
    out = {k: v / n for k, v in parts.items()}
    out["rest"] = total / n - sum(out.values())
    out["total"] = total / n
    return out


def main() -> None:
    import cv2
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.depth.sgbm import SgbmConfig, SgbmEstimator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", default="0:51:5", help="a:b[:step] or a comma list")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=JSON")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads for all")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    if not args.drive.is_dir():
        raise SystemExit(f"{args.drive}: KITTI raw drive not found")
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    default_threads = cv2.getNumThreads()
    variants: dict[str, dict] = {"base": {}}
    for v in args.variant:
        name, _, js = v.partition("=")
        try:
            variants[name] = json.loads(js)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"--variant {v!r}: not NAME=JSON ({exc})") from exc
    ests = {}
    for name, kw in variants.items():
        kw = dict(kw)
        threads = kw.pop("threads", default_threads)
        ests[name] = (SgbmEstimator(SgbmConfig(**kw)), int(threads))
    seq = KittiRawSequence(args.drive)
    frames = [seq[i] for i in _frames(args.frames)]
    for est, threads in ests.values():  # first calls build the matchers
        cv2.setNumThreads(threads)
        est(frames[0])
    times = {n: [] for n in ests}
    for r in range(args.rounds):
        for f in frames:
            order = list(ests) if r % 2 == 0 else list(ests)[::-1]
            for name in order:
                est, threads = ests[name]
                cv2.setNumThreads(threads)
                t0 = time.perf_counter()
                est(f)
                times[name].append((time.perf_counter() - t0) * 1e3)
    cv2.setNumThreads(default_threads)
    first = np.array(times["base"])
    print(f"{len(frames)} frames x {args.rounds} rounds of {args.drive.name}, "
          f"{default_threads} OpenCV threads by default")
    print(f"{'variant':>16} {'median ms':>10} {'mean ms':>8} {'ratio':>6}  settings")
    for name, t in times.items():
        t = np.array(t)
        print(f"{name:>16} {np.median(t):10.1f} {t.mean():8.1f} {np.median(t / first):6.3f}  "
              f"{json.dumps(variants[name])}")
    if args.profile:
        est, threads = ests["base"]
        cv2.setNumThreads(threads)
        parts = profile(est, frames)
        print("\nwhere the base variant's time goes (mean ms per frame):")
        for k, v in sorted(parts.items(), key=lambda kv: -kv[1]):
            print(f"{k:>20} {v:8.1f}")


if __name__ == "__main__":
    main()
