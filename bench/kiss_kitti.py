"""KISS-ICP on SGBM depth of a real KITTI raw drive, alone and refining StereoVO.

Usage: python bench/kiss_kitti.py [DRIVE_DIR] [--frames N] [--repeat R] [--sources LIST]
                                  [--converged] [--json PATH]

SGBM depth (tsmap.depth.sgbm, 192 disparities, block 5, 3-way, left-right check) is computed
once for all frames; then every pose source in ``--sources`` (default ``kiss,vo+kiss``) runs
over the same depth. Printed per source: endpoint drift (% of the OXTS path length, both
trajectories anchored at the first frame, no alignment), the same drift after aligning the
first 10 camera centres (OXTS's first heading is ~1 deg off the direction of travel on drive
0009, which alone is ~1.7 % over 55 m), ATE RMSE after rigid Umeyama alignment, per-frame
RPE, and the median time of the depth-side update (KISS-ICP) and of the image-side update
(StereoVO), the minimum over ``--repeat`` runs per frame (a shared machine's other processes
only ever add time). ``--converged`` adds KISS-ICP with KISS-ICP's own iteration budget.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


def start_aligned_drift(est: np.ndarray, gt: np.ndarray, frames: int = 10) -> float:
    """Endpoint error in % of path length after rigidly aligning the first ``frames`` centres."""
    from tsmap.core.geometry import path_length
    from tsmap.pose.metrics import umeyama_alignment

    R, t, _ = umeyama_alignment(est[:frames, :3, 3], gt[:frames, :3, 3])
    end = R @ est[-1, :3, 3] + t
    return float(100.0 * np.linalg.norm(end - gt[-1, :3, 3]) / path_length(gt))


def make_source(spec: str):
    from tsmap.pose.base import PoseConfig, make_pose_source
    from tsmap.pose.kiss import KissIcpConfig

    if spec == "kiss-converged":
        # KISS-ICP's own budget: 500 iterations, one pass, 20 points per voxel.
        cfg = KissIcpConfig(max_iterations=500, coarse_voxel_factor=None,
                            max_points_per_voxel=20)
        return make_pose_source("kiss", config=PoseConfig(kiss=cfg))
    return make_pose_source(spec)


def run_source(spec: str, frames, depths, repeat: int):
    """Poses, validity, per-frame minima of (image-side ms, depth-side ms, depth-side CPU ms),
    stats. CPU time (process_time) is what the update itself consumed, less sensitive to
    the other processes of a shared machine than wall time."""
    shape = (max(repeat, 1), len(frames))
    before_ms, after_ms, after_cpu = np.full(shape, np.inf), np.full(shape, np.inf), \
        np.full(shape, np.inf)
    for r in range(max(repeat, 1)):
        src = make_source(spec)
        est, valid = [], []
        for i, (f, d) in enumerate(zip(frames, depths, strict=True)):
            if src.before_depth:
                t0 = time.perf_counter()
                e = src.update(f, None)
                before_ms[r, i] = 1000.0 * (time.perf_counter() - t0)
            if src.needs_depth:
                t0, c0 = time.perf_counter(), time.process_time()
                e = src.update(f, d)
                after_ms[r, i] = 1000.0 * (time.perf_counter() - t0)
                after_cpu[r, i] = 1000.0 * (time.process_time() - c0)
            est.append(e.world_from_cam)
            valid.append(e.valid)
    return (np.stack(est), np.array(valid), before_ms.min(axis=0), after_ms.min(axis=0),
            after_cpu.min(axis=0), src.stats)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", default=str(DEFAULT_DRIVE))
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--sources", default="kiss,vo+kiss")
    ap.add_argument("--converged", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.pose.metrics import trajectory_metrics

    seq = KittiRawSequence(Path(args.drive))
    n = len(seq) if args.frames is None else min(args.frames, len(seq))
    gt = np.asarray(seq.gt_poses())[:n]
    frames = [seq[i] for i in range(n)]
    sgbm = SgbmEstimator()
    t0 = time.perf_counter()
    depths = [sgbm(f) for f in frames]
    sgbm_ms = 1000.0 * (time.perf_counter() - t0) / n
    density = float(np.mean([d.valid.mean() for d in depths]))
    print(f"{n} frames {frames[0].calib.width}x{frames[0].calib.height}, OXTS path "
          f"{trajectory_metrics(gt, gt)['path_length_m']:.1f} m; SGBM {sgbm_ms:.0f} ms/frame, "
          f"{100 * density:.0f} % valid")

    specs = [s.strip() for s in args.sources.split(",") if s.strip()]
    if args.converged:
        specs.append("kiss-converged")
    results = {"frames": n, "sgbm_ms_per_frame": sgbm_ms, "sgbm_valid_fraction": density,
               "sources": {}}
    for spec in specs:
        est, valid, before, after, after_cpu, stats = run_source(spec, frames, depths,
                                                                 args.repeat)
        m = trajectory_metrics(est, gt, valid)
        # Frame 0 sets KISS-ICP up (imports, first map) and is left out of the median.
        after_med = float(np.median(after[1:])) if np.isfinite(after).all() else None
        cpu_med = float(np.median(after_cpu[1:])) if np.isfinite(after_cpu).all() else None
        before_med = float(np.median(before[1:])) if np.isfinite(before).all() else None
        row = {
            "drift_pct": m["drift"]["percent"],
            "drift_start_aligned_pct": start_aligned_drift(est, gt),
            "ate_rmse_m": m["ate"]["rmse"],
            "rpe_trans_rmse_m": m["rpe"]["translation_m"]["rmse"],
            "rpe_rot_rmse_deg": m["rpe"]["rotation_deg"]["rmse"],
            "invalid": int((~valid).sum()),
            "depth_side_ms_median": after_med,
            "depth_side_cpu_ms_median": cpu_med,
            "image_side_ms_median": before_med,
            "stats": {k: v for k, v in stats.items() if isinstance(v, (int, float))},
            "metrics": m,
        }
        results["sources"][spec] = row
        times = []
        if before_med is not None:
            times.append(f"VO {before_med:.0f} ms")
        if after_med is not None:
            times.append(f"ICP {after_med:.0f} ms (CPU {cpu_med:.0f} ms)")
        print(f"{spec:15s} drift {row['drift_pct']:.2f} % (start-aligned "
              f"{row['drift_start_aligned_pct']:.2f} %)  ATE {row['ate_rmse_m']:.3f} m  "
              f"RPE {row['rpe_trans_rmse_m']:.3f} m / {row['rpe_rot_rmse_deg']:.3f} deg  "
              f"invalid {row['invalid']}  median {', '.join(times)}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, allow_nan=False))
    return results


if __name__ == "__main__":
    main()
