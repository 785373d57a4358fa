"""TemporalStereo weights against SGBM on held-out synthetic sequences and real KITTI frames.

    .venv/bin/python bench/depth_eval.py --weights depth/weights/default.pt
        [--synthetic 4] [--frames 8] [--size 375x1242] [--kitti DRIVE] [--kitti2015 DIR]
        [--threads 2] [--json out.json]

Sets (none of them is ever trained on):
* synthetic: ``--synthetic`` street sequences, the ones tsmap train validates on
  (90,000,000 + k), exact disparity and occlusion: ALL, OCC and NOC regions;
* kitti: the raw drive's frames with a Velodyne scan (sparse LiDAR disparity);
* kitti2015: the KITTI 2015 training pair (stereo_left/right.png, gt_disparity.png,
  Calib.txt), single pair only.

Rows: SGBM (its own pixels; it leaves holes), SGBM densified the way the KITTI devkit
scores sparse methods (holes take the background neighbour in their row), the network in
single-pair mode and in temporal mode (poses from the ground truth, the state carried along
each sequence). Every row reports EPE and D1 over the pixels the method gives a value, its
density, D1 with a missing value counted as an error, and, for the network, EPE/D1 on
exactly SGBM's pixels (the like-for-like comparison). Pooled pixel-weighted over each set's frames.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DRIVE = ROOT / ".." / "shared" / "data" / "kitti_raw" / "2011_09_26" / \
    "2011_09_26_drive_0009_sync"
DEFAULT_K15 = ROOT / ".." / "shared" / "data" / "kitti2015_sample"


class Kitti2015Pair:
    """The KITTI 2015 sample folder as a one-frame sequence."""

    def __init__(self, path: Path):
        import cv2
        from tsmap.app.datasets.base import calib_from_projections, read_disparity_png
        from tsmap.core import StereoFrame

        proj = {}
        lines = (path / "Calib.txt").read_text().splitlines()
        for i, line in enumerate(lines):
            key = line.strip().rstrip(":").strip()
            if key in ("P_rect_02", "P_rect_03"):
                proj[key] = np.array([lines[i + r].split() for r in (1, 2, 3)], dtype=float)
        left = cv2.cvtColor(cv2.imread(str(path / "stereo_left.png")), cv2.COLOR_BGR2RGB)
        right = cv2.cvtColor(cv2.imread(str(path / "stereo_right.png")), cv2.COLOR_BGR2RGB)
        h, w = left.shape[:2]
        calib = calib_from_projections(proj["P_rect_02"], proj["P_rect_03"],
                                       path / "Calib.txt", ("P_rect_02", "P_rect_03"), w, h)
        self.frame = StereoFrame(index=0, timestamp_s=0.0, left=left, right=right, calib=calib,
                                 gt_disparity=read_disparity_png(path / "gt_disparity.png"))

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int):
        return self.frame

    def gt_poses(self):
        return None


def evaluate(sets: dict, weights: str, modes: tuple[str, ...]) -> dict:
    from tsmap.core.geometry import relative_pose
    from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator
    from tsmap.depth.metrics import aggregate, disparity_metrics, fill_background
    from tsmap.depth.sgbm import SgbmEstimator

    sgbm = SgbmEstimator()
    # Disparities are scored, not confidences: no left-right pass.
    nets = {m: TemporalStereoEstimator(EstimatorConfig(weights=weights, mode=m, device="cpu",
                                                       lr_check=False))
            for m in modes}
    out: dict = {}
    for name, seqs in sets.items():
        per: dict[str, list] = {"sgbm": [], "sgbm_filled": []}
        for m in modes:
            per[m] = []
            per[m + "_on_sgbm_pixels"] = []
        times = {k: [] for k in ("sgbm", *modes)}
        for seq in seqs:
            for est in nets.values():
                est.reset()
            poses = seq.gt_poses()
            for i in range(len(seq)):
                f = seq[i]
                rel = None if i == 0 or poses is None else relative_pose(poses[i], poses[i - 1])
                labelled = f.gt_disparity is not None
                t0 = time.perf_counter()
                s = sgbm(f) if labelled else None
                if labelled:
                    times["sgbm"].append(time.perf_counter() - t0)
                for m, est in nets.items():
                    if m == "temporal" or labelled:
                        t0 = time.perf_counter()
                        d = est(f, rel if m == "temporal" else None)
                        times[m].append(time.perf_counter() - t0)
                    if not labelled:
                        continue
                    per[m].append(disparity_metrics(d.disparity, f.gt_disparity,
                                                    pred_valid=d.valid, occlusion=f.gt_occlusion))
                    per[m + "_on_sgbm_pixels"].append(disparity_metrics(
                        d.disparity, f.gt_disparity, pred_valid=d.valid & s.valid,
                        occlusion=f.gt_occlusion))
                if labelled:
                    per["sgbm"].append(disparity_metrics(s.disparity, f.gt_disparity,
                                                         pred_valid=s.valid,
                                                         occlusion=f.gt_occlusion))
                    per["sgbm_filled"].append(disparity_metrics(
                        fill_background(s.disparity, s.valid), f.gt_disparity,
                        occlusion=f.gt_occlusion))
        out[name] = {k: aggregate(v) for k, v in per.items() if v}
        out[name]["ms_per_frame"] = {k: 1000 * float(np.median(v)) for k, v in times.items() if v}
        print(report(name, out[name]), flush=True)
    return out


def report(name: str, res: dict) -> str:
    lines = [f"== {name}", f"{'method':28s} {'region':6s} {'EPE':>7s} {'D1 %':>7s} "
             f"{'3PE %':>7s} {'dens %':>7s} {'D1miss %':>9s}"]
    for method, regions in res.items():
        if method == "ms_per_frame":
            continue
        for region, v in regions.items():
            lines.append(f"{method:28s} {region:6s} {v['epe']:7.3f} {v['d1']:7.2f} "
                         f"{v['bad3']:7.2f} {v['density']:7.1f} {v['d1_missing_as_error']:9.2f}")
    lines.append("ms/frame: " + ", ".join(f"{k} {v:.0f}" for k, v in res["ms_per_frame"].items()))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--synthetic", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="375x1242")
    ap.add_argument("--kitti", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--kitti2015", type=Path, default=DEFAULT_K15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.app.train import held_out_synthetic

    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    sets: dict = {}
    if args.synthetic:
        sets["synthetic"] = held_out_synthetic(args.synthetic, args.frames, (h, w))
    if args.kitti and args.kitti.is_dir():
        sets["kitti"] = [KittiRawSequence(args.kitti)]
    if args.kitti2015 and args.kitti2015.is_dir():
        sets["kitti2015"] = [Kitti2015Pair(args.kitti2015)]
    res = evaluate(sets, args.weights, ("single", "temporal"))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
