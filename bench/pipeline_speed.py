"""Mapping frames/s of `tsmap run`, variants side by side, rounds interleaved.

Usage: python bench/pipeline_speed.py SOURCE [--rounds 3] [--variant NAME='KEY=VALUE ...']
       [-- extra tsmap run arguments]

Each round runs `tsmap run SOURCE --viewer none` once per variant, in turn (the variant's
settings as ``--set`` items), so a load that changes over the minutes weighs on all alike.
The rate is the frame loop's, from ``run.json`` (``mapping_s``; the export and the scoring
after it are left out). Prints each round, the median of the per-round ratios to the first
variant, and whether each variant's ``poses_kitti.txt`` and map (``cloud.ply``'s vertices
as a set) are byte-identical to the first's. Also the depth stage's median time (timings.csv;
its ratio is the first's time over the variant's, so made ahead, on a worker with fewer
OpenCV threads, it reads below 1 while the run is faster), the disparity's D1 against the
LiDAR (metrics.json) and, with ``-- --save-disparity``, how far each variant's disparity PNGs
are from the first's (in the first round). Without --variant: ``before`` (the serial loop)
against the defaults.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

BEFORE = "pipeline.overlap_depth=false"


def _vertex_rows(path: Path) -> list[bytes]:
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    count = next(int(line.split()[-1]) for line in head.decode("ascii").splitlines()
                 if line.startswith("element vertex"))
    size = len(body) // count if count else 0
    return sorted(body[i * size:(i + 1) * size] for i in range(count))


def _run(source: str, sets: list[str], extra: list[str], out: Path,
         keep_disparity: bool) -> dict:
    cmd = [sys.executable, "-m", "tsmap.app.cli", "run", source, "--viewer", "none",
           "--out", str(out), "--overwrite", *extra]
    for item in sets:
        cmd += ["--set", item]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = json.loads((out / "run.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    f = ((metrics.get("map_lidar") or {}).get("at") or {}).get("0.2") or {}
    with open(out / "timings.csv", newline="") as fh:
        depth_ms = statistics.median(float(row["depth"]) for row in csv.DictReader(fh))
    return {"fps": len(manifest["frames_planned"]) / manifest["mapping_s"],
            "poses": (out / "poses_kitti.txt").read_bytes(),
            "map": _vertex_rows(out / "cloud.ply"), "f": f.get("fscore"),
            "depth_ms": depth_ms, "backend": manifest.get("backend", ""),
            "precision": manifest.get("precision", ""),
            "d1": ((metrics.get("disparity") or {}).get("all") or {}).get("d1"),
            "disparity": _disparities(out / "disparity") if keep_disparity else {}}


def _disparities(folder: Path) -> dict[str, np.ndarray]:
    """--save-disparity's PNGs by name, in px (0: invalid); empty without them."""
    import cv2

    return {p.name: cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
            for p in sorted(folder.glob("*.png"))} if folder.is_dir() else {}


def _disparity_change(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> str:
    """Mean |difference| over the pixels valid in both, the worst frame's mean, and the
    share of pixels valid in one only (the PNGs' 1/256 px steps)."""
    means, flipped = [], []
    for name in a.keys() & b.keys():
        both = (a[name] > 0) & (b[name] > 0)
        means.append(float(np.abs(a[name] - b[name])[both].mean()))
        flipped.append(float(((a[name] > 0) != (b[name] > 0)).mean()))
    if not means:
        return ""
    return (f"; disparity against it: mean |diff| {np.mean(means):.4f} px where both are "
            f"valid (worst frame {max(means):.4f}), valid in one only "
            f"{100 * np.mean(flipped):.3f} % of pixels")


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variant", action="append", default=None,
                    help="NAME='section.key=value ...' (the first is the reference)")
    args = ap.parse_args(argv)
    variants = [(n, s.split()) for n, _, s in
                (v.partition("=") for v in (args.variant or [f"before={BEFORE}", "after="]))]
    from tsmap.app.bench import cpu_description

    model, flags = cpu_description()
    print(f"CPU: {model} ({', '.join(flags)}), {os.cpu_count()} cores; load average "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    got: dict[str, list[dict]] = {name: [] for name, _ in variants}
    with tempfile.TemporaryDirectory(prefix="tsmap-pipeline-speed-") as tmp:
        for r in range(args.rounds):
            for name, sets in variants:
                res = _run(args.source, sets, extra, Path(tmp) / name, keep_disparity=r == 0)
                got[name].append(res)
                f = "" if res["f"] is None else f", map F at 0.2 m {100 * res['f']:.2f} %"
                d1 = "" if res["d1"] is None else f", D1 against the LiDAR {res['d1']:.3f} %"
                on = f" on {res['backend']}" if res["backend"] else ""
                net = f" ({res['precision']}{on})" if res["precision"] else ""
                print(f"round {r + 1} {name}{net}: {res['fps']:.2f} frames/s, depth stage "
                      f"{res['depth_ms']:.0f} ms (median){f}{d1}", flush=True)
    ref = variants[0][0]
    for name, _ in variants:
        ratios = [a["fps"] / b["fps"] for a, b in zip(got[name], got[ref], strict=True)]
        depth = [b["depth_ms"] / a["depth_ms"] for a, b in zip(got[name], got[ref],
                                                              strict=True)]
        poses = all(x["poses"] == got[ref][0]["poses"] for x in got[name])
        maps = all(x["map"] == got[ref][0]["map"] for x in got[name])
        print(f"{name}: median {statistics.median(x['fps'] for x in got[name]):.2f} frames/s, "
              f"x{statistics.median(ratios):.2f} against {ref} (rounds "
              f"{', '.join(f'{x:.2f}' for x in ratios)}); depth stage "
              f"x{statistics.median(depth):.2f} (rounds {', '.join(f'{x:.2f}' for x in depth)}); "
              f"poses byte-identical: {poses}, map: {maps}"
              f"{_disparity_change(got[name][0]['disparity'], got[ref][0]['disparity'])}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
