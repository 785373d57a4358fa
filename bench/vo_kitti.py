"""StereoVO on a real KITTI raw drive: endpoint drift, ATE, per-frame time, top-view plot.

Usage: python bench/vo_kitti.py [DRIVE_DIR] [--frames N] [--plot PATH] [--threads N]
Prints drift (% of path length, both trajectories anchored at the first frame, no alignment),
ATE RMSE after rigid Umeyama alignment, and the median/mean/max time of StereoVO.update.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


def run(drive: Path, frames: int | None, config=None, repeat: int = 1):
    """StereoVO over the drive; per-frame wall and CPU times are the minimum over ``repeat``
    runs (the poses are identical run to run), which filters out the other processes of a
    shared machine."""
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.pose.stereo_vo import StereoVO

    seq = KittiRawSequence(drive)
    n = len(seq) if frames is None else min(frames, len(seq))
    gt = seq.gt_poses()[:n]
    images = [seq[i] for i in range(n)]  # decode first so the timing is VO alone
    all_times, all_cpu = [], []
    for _ in range(max(repeat, 1)):
        vo = StereoVO(config)
        est, valid, times, cpu = [], [], [], []
        for f in images:
            t0, c0 = time.perf_counter(), time.process_time()
            e = vo.update(f, None)
            times.append(1000.0 * (time.perf_counter() - t0))
            cpu.append(1000.0 * (time.process_time() - c0))
            est.append(e.world_from_cam)
            valid.append(e.valid)
        all_times.append(times)
        all_cpu.append(cpu)
    return (np.stack(est), gt, np.array(valid), np.min(all_times, axis=0), vo.stats,
            np.min(all_cpu, axis=0))


def start_aligned_drift(est: np.ndarray, gt: np.ndarray, frames: int = 10) -> float:
    """Endpoint error (% of path) after rigidly aligning the first ``frames`` camera centres.

    The first-frame anchoring of plain drift trusts the ground truth's first orientation; on
    KITTI raw that comes from the OXTS yaw, which on drive 0009 disagrees with the OXTS's own
    direction of travel by ~1 deg. Aligning on the first metres uses positions only.
    """
    from tsmap.pose.metrics import umeyama_alignment

    R, t, _ = umeyama_alignment(est[:frames, :3, 3], gt[:frames, :3, 3])
    end = R @ est[-1, :3, 3] + t
    length = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    return float(100.0 * np.linalg.norm(end - gt[-1, :3, 3]) / length)


def oxts_heading_check(drive: Path, n: int) -> tuple[float, float]:
    """(mean, max |.|) over the frames of OXTS travel direction minus OXTS yaw, in degrees."""
    rows = [np.loadtxt(p)[:6] for p in sorted((drive / "oxts" / "data").glob("*.txt"))[:n]]
    lat, lon, yaw = (np.array([r[i] for r in rows]) for i in (0, 1, 5))
    scale = np.cos(np.radians(lat[0]))
    x = scale * 6378137.0 * np.radians(lon)
    y = scale * 6378137.0 * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    k = 5  # ~5 m baselines: GPS noise is small against them
    travel = np.arctan2(y[k:] - y[:-k], x[k:] - x[:-k])
    mid = 0.5 * (yaw[k:] + yaw[:-k])
    diff = np.degrees(np.angle(np.exp(1j * (travel - mid))))
    return float(diff.mean()), float(np.abs(diff).max())


def plot_topview(est: np.ndarray, gt: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k-", lw=2, label="ground truth (OXTS)")
    ax.plot(est[:, 0, 3], est[:, 2, 3], "r--", lw=1.5, label="StereoVO")
    ax.plot(gt[-1, 0, 3], gt[-1, 2, 3], "ko")
    ax.plot(est[-1, 0, 3], est[-1, 2, 3], "ro")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--plot", type=Path, default=Path("/tmp/vo_kitti_topview.png"))
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs over the drive; per-frame times are the minimum over them")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.threads is not None:
        import cv2

        cv2.setNumThreads(args.threads)
    from tsmap.pose.metrics import ate, endpoint_drift

    est, gt, valid, times, stats, cpu = run(args.drive, args.frames, repeat=args.repeat)
    drift = endpoint_drift(est, gt)
    a = ate(est, gt)
    print(f"frames {len(est)}  path {drift['path_length_m']:.2f} m "
          f"(estimated {drift['estimated_path_length_m']:.2f} m)")
    print(f"drift {drift['percent']:.3f} %  ({drift['endpoint_m']:.3f} m, "
          f"rotation {drift['rotation_deg']:.3f} deg)")
    print(f"ATE rmse {a['rmse']:.3f} m  max {a['max']:.3f} m")
    mean_h, max_h = oxts_heading_check(args.drive, len(est))
    print(f"drift after aligning the first 10 frames {start_aligned_drift(est, gt):.3f} %  "
          f"(OXTS travel direction - OXTS yaw: mean {mean_h:.2f} deg, max {max_h:.2f} deg)")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; per-frame min over "
          f"{args.repeat} runs")
    print(f"time ms: median {np.median(times):.1f}  mean {times.mean():.1f}  "
          f"max {times.max():.1f}  (first frame {times[0]:.1f}); CPU time ms: median "
          f"{np.median(cpu):.1f} (all threads of the process)")
    print(f"invalid {int((~valid).sum())}  stats {stats}")
    plot_topview(est, gt, args.plot,
                 f"KITTI {args.drive.name}: drift {drift['percent']:.2f} %, "
                 f"ATE {a['rmse']:.2f} m")
    print(f"plot {args.plot}")


if __name__ == "__main__":
    main()
