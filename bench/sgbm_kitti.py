"""SGBM baseline on the real KITTI raw drive against Velodyne-projected disparity.

Usage: python bench/sgbm_kitti.py [DRIVE_DIR] [--frames 0,5,...] [--no-lr-check]
       [--speckle-range PX] [--uniqueness PCT] [--downscale S] [--threads N] [--bias]
Prints, per frame and pooled over the frames (pixel-weighted), EPE and D1 on the LiDAR pixels
SGBM gives a value, the density (share of LiDAR pixels with a value), D1 counting a missing
value as an error, and the time of one SgbmEstimator call (image decoding excluded).

``--bias``: the signed error, LiDAR disparity minus SGBM's (the disparity offset the pair would
need there), median per LiDAR depth band, for the rows above the principal point (no road:
walls, cars, poles, trees) and below it (mostly road), pixels within 3 px of the LiDAR only.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


BIAS_BANDS_M = ((5, 10), (10, 15), (15, 20), (20, 30), (30, 40), (40, 80))


def disparity_bias(residuals: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[str]:
    """Rows of the ``--bias`` table from per-frame (LiDAR - SGBM disparity, LiDAR depth m,
    above the principal row) of the pixels both have."""
    r, z, above = (np.concatenate(a) for a in zip(*residuals, strict=True))
    near = np.abs(r) < 3.0  # a wrong match is not an offset
    lines = [f"{'depth m':>8} {'above cy: n':>12} {'median px':>10} {'below cy: n':>12} "
             f"{'median px':>10}"]
    for lo, hi in BIAS_BANDS_M:
        band = near & (z >= lo) & (z < hi)
        cells = []
        for part in (band & above, band & ~above):
            n = int(part.sum())
            cells.append(f"{n:12d} {np.median(r[part]) if n else float('nan'):+10.3f}")
        lines.append(f"{lo:>4}-{hi:<3} " + " ".join(cells))
    return lines


def run(drive: Path, frames: list[int], config, residuals: list | None = None
        ) -> tuple[list[dict], np.ndarray]:
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.depth.metrics import disparity_metrics
    from tsmap.depth.sgbm import SgbmEstimator

    seq = KittiRawSequence(drive)
    est = SgbmEstimator(config)
    metrics, times = [], []
    for i in frames:
        frame = seq[i]
        if frame.gt_disparity is None:
            raise SystemExit(f"{drive}: frame {i} has no Velodyne scan")
        t0 = time.perf_counter()
        out = est(frame)
        times.append(1000.0 * (time.perf_counter() - t0))
        metrics.append(disparity_metrics(out.disparity, frame.gt_disparity, pred_valid=out.valid))
        if residuals is not None:
            both = (frame.gt_disparity > 0) & out.valid
            gt = frame.gt_disparity[both]
            residuals.append((gt - out.disparity[both], frame.calib.fx_baseline / gt,
                              np.nonzero(both)[0] < frame.calib.cy))
    return metrics, np.array(times)


def _row(name: str, m: dict, ms: float | None = None) -> str:
    t = f"{ms:8.0f}" if ms is not None else " " * 8
    return (f"{name:>8} {m['epe']:6.2f} {m['d1']:6.2f} {m['density']:8.2f} "
            f"{m['d1_missing_as_error']:8.2f} {m['n_gt']:7d} {t}")


def main() -> None:
    from tsmap.depth.metrics import aggregate
    from tsmap.depth.sgbm import SgbmConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", default=",".join(str(i) for i in range(0, 51, 5)))
    ap.add_argument("--no-lr-check", action="store_true")
    ap.add_argument("--speckle-range", type=int, default=None)
    ap.add_argument("--uniqueness", type=int, default=None)
    ap.add_argument("--downscale", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    ap.add_argument("--bias", action="store_true",
                    help="also the median LiDAR - SGBM disparity per depth band")
    args = ap.parse_args()
    if not args.drive.is_dir():
        raise SystemExit(f"{args.drive}: KITTI raw drive not found")
    if args.threads is not None:
        import cv2

        cv2.setNumThreads(args.threads)
    kw: dict = {"lr_check": not args.no_lr_check, "downscale": args.downscale}
    if args.speckle_range is not None:
        kw["speckle_range"] = args.speckle_range
    if args.uniqueness is not None:
        kw["uniqueness_ratio"] = args.uniqueness
    config = SgbmConfig(**kw)
    frames = [int(s) for s in args.frames.split(",") if s.strip()]
    residuals: list | None = [] if args.bias else None
    metrics, times = run(args.drive, frames, config, residuals)
    print(f"SgbmConfig({', '.join(f'{k}={v}' for k, v in kw.items())}) on {args.drive.name}")
    print(f"{'frame':>8} {'EPE':>6} {'D1%':>6} {'density%':>8} {'D1miss%':>8} {'n_gt':>7} "
          f"{'ms':>8}")
    for i, m, t in zip(frames, metrics, times, strict=True):
        print(_row(str(i), m["all"], t))
    print(_row("pooled", aggregate(metrics)["all"], float(np.median(times))))
    print(f"time per frame (ms): median {np.median(times):.0f}, mean {times.mean():.0f}, "
          f"max {times.max():.0f}")
    if residuals is not None:
        print("\nLiDAR - SGBM disparity (px) by LiDAR depth, above and below the principal row:")
        for line in disparity_bias(residuals):
            print(line)


if __name__ == "__main__":
    main()
