"""Online adaptation (``tsmap run --adapt``) against the same runs without it, and SGBM.

    .venv/bin/python bench/adapt.py [--drive DRIVE] [--street-seed 90000021] [--frames 40]
        [--out /tmp/tsmap_bench_adapt] [--only kitti,street] [--json out.json]
        [-- extra tsmap run options, e.g. --config my.yaml]

For each sequence (the KITTI raw drive, judged against its Velodyne scans, and a synthetic
street from a seed tsmap train never draws, judged against its exact ground truth) it runs
``tsmap run`` one after the other in this process, with VO poses and the default fusion:

* ``sgbm``: the default depth;
* ``network``: the bundled TemporalStereo, temporal mode;
* ``adapt``: the same with ``--adapt`` (its run also scores the initial weights on every
  frame: the "before" column of the per-frame table);
* ``adapted``: the weights the adapt run ended with (``--weights adapted.pt``), a second
  pass without adaptation (what a user gets when re-mapping the drive).

Rows: dense D1 (a missing value counts as an error) and EPE, map F-score at 0.2 m against
the LiDAR (KITTI) or accuracy and completeness (synthetic), mean milliseconds per frame
(``total`` of timings.csv, warm-up included), and peak resident memory. Writes the left
image and the disparity of KITTI frame 25 before and after adaptation into --out.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DRIVE = ROOT / ".." / "shared" / "data" / "kitti_raw" / "2011_09_26" / \
    "2011_09_26_drive_0009_sync"
PNG_FRAME = 25


def _run(out: Path, source: str, args: list[str]) -> dict:
    from tsmap.app.cli import main

    argv = ["run", source, "--out", str(out), "--overwrite", "--save-disparity", *args]
    code = main(argv)
    if code != 0:
        raise SystemExit(f"tsmap {' '.join(argv)} failed with exit code {code}")
    m = json.loads((out / "metrics.json").read_text())
    with (out / "timings.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    with (out / "frames.csv").open() as fh:
        frames = list(csv.DictReader(fh))
    d = (m.get("disparity") or {}).get("all", {})
    row = {"d1_missing": d.get("d1_missing_as_error"), "epe": d.get("epe"),
           "ms_per_frame": float(np.mean([float(r["total"]) for r in rows])),
           "adapt_ms_per_frame": float(np.mean([float(r.get("adapt") or 0) for r in rows])),
           "peak_rss_mib": float(max(float(r["rss_mib"]) for r in frames))}
    ml = (m.get("map_lidar") or {}).get("at", {}).get("0.2")
    if ml:
        row["map_f_0.2"] = 100 * ml["fscore"]
        row["map_p_0.2"] = 100 * ml["precision"]
        row["map_r_0.2"] = 100 * ml["recall"]
    mp = m.get("map")
    if mp:
        row["map_accuracy_m"] = mp.get("accuracy_mean_m")
        row["map_completeness_pct"] = 100 * (mp.get("completeness") or 0)
    ad = m.get("adapt")
    if ad:
        row["per_frame"] = ad.get("d1_missing_as_error_per_frame")
        row["fallbacks"] = len(ad.get("fallbacks") or [])
        b = (ad.get("disparity_before") or {}).get("all", {})
        row["d1_missing_before"] = b.get("d1_missing_as_error")
    return row


def _sequence(name: str, source: str, out: Path, extra: list[str]) -> dict:
    rows = {}
    rows["sgbm"] = _run(out / "sgbm", source, ["--depth", "sgbm", *extra])
    rows["network"] = _run(out / "network", source, ["--depth", "temporalstereo", *extra])
    rows["adapt"] = _run(out / "adapt", source, ["--depth", "temporalstereo", "--adapt",
                                                 *extra])
    rows["adapted"] = _run(out / "adapted", source,
                           ["--depth", "temporalstereo", "--weights",
                            str(out / "adapt" / "adapted.pt"), *extra])
    base = rows["network"]["ms_per_frame"]
    for r in rows.values():
        r["time_vs_network_pct"] = 100 * (r["ms_per_frame"] / base - 1)
    _print(name, rows)
    return rows


def _print(name: str, rows: dict) -> None:
    print(f"\n== {name}")
    heads = ["d1_missing", "epe", "map_f_0.2", "map_accuracy_m", "map_completeness_pct",
             "ms_per_frame", "time_vs_network_pct", "peak_rss_mib"]
    print("| run | " + " | ".join(heads) + " |")
    print("|---|" + "---|" * len(heads))
    for k, r in rows.items():
        cells = []
        for h in heads:
            v = r.get(h)
            cells.append("" if v is None else f"{v:.3f}" if h in ("epe", "map_accuracy_m")
                         else f"{v:.1f}")
        print(f"| {k} | " + " | ".join(cells) + " |")
    per = rows["adapt"].get("per_frame")
    if per:
        print("frame, D1 % before (initial weights) -> after (adapting):")
        print("  " + ", ".join(f"{i}: {b:.1f} -> {a:.1f}" for i, b, a in per))
    print(f"adapt run: {rows['adapt'].get('fallbacks', 0)} fall-backs; "
          f"{rows['adapt']['adapt_ms_per_frame']:.0f} ms of adaptation a frame on average")


def _frame_pictures(out: Path, drive: Path) -> None:
    import cv2
    from tsmap.app.datasets.base import read_disparity_png

    name = f"{PNG_FRAME:06d}.png"
    left = cv2.imread(str(drive / "image_02" / "data" / f"{PNG_FRAME:010d}.png"))
    panels = [left]
    for run in ("sgbm", "network", "adapt", "adapted"):
        path = out / run / "disparity" / name
        if not path.is_file():
            continue
        d = read_disparity_png(path)
        colour = cv2.applyColorMap(np.clip(d * (255 / 96), 0, 255).astype(np.uint8),
                                   cv2.COLORMAP_TURBO)
        colour[d <= 0] = 0
        cv2.putText(colour, run, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
        panels.append(colour)
    target = out / f"kitti_frame{PNG_FRAME}_disparity.png"
    cv2.imwrite(str(target), np.vstack(panels))
    print(f"frame {PNG_FRAME}: {target}")


def main() -> None:
    argv = sys.argv[1:]
    extra = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drive", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--street-seed", type=int, default=90_000_021)
    ap.add_argument("--frames", type=int, default=40, help="frames of the synthetic street")
    ap.add_argument("--out", type=Path, default=Path("/tmp/tsmap_bench_adapt"))
    ap.add_argument("--only", default="kitti,street")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    only = set(args.only.split(","))
    res = {}
    if "kitti" in only:
        res["kitti"] = _sequence("KITTI " + args.drive.name, str(args.drive),
                                 args.out / "kitti", extra)
        _frame_pictures(args.out / "kitti", args.drive)
    if "street" in only:
        cfg = args.out / "street.yaml"
        args.out.mkdir(parents=True, exist_ok=True)
        cfg.write_text("source:\n  synthetic:\n    scene: street\n"
                       f"    frames: {args.frames}\n    seed: {args.street_seed}\n")
        res["street"] = _sequence(f"synthetic street, seed {args.street_seed}", "synthetic",
                                  args.out / "street", ["--config", str(cfg), *extra])
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
