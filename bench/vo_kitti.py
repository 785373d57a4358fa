"""StereoVO on a real KITTI raw drive: endpoint drift, ATE, per-frame time, top-view plot.

Usage: python bench/vo_kitti.py [DRIVE_DIR] [--frames N] [--plot PATH] [--threads N]
                                [--repeat N] [--lidar-check] [--features-check]
Prints drift (% of path length, both trajectories anchored at the first frame, no alignment),
ATE RMSE after rigid Umeyama alignment, the median/mean/max time of StereoVO.update (per
frame the minimum over --repeat runs; CPU time too), and with --lidar-check the endpoint
against a Velodyne ICP trajectory, a reference independent of the OXTS ground truth.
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
    from tsmap.pose import StereoVO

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
    from tsmap.pose import umeyama_alignment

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


def cam_from_velo(drive: Path) -> np.ndarray:
    """Left colour camera (image_02) from Velodyne, from the drive's calibration files."""
    from tsmap.app.datasets.base import read_calib_txt

    root = drive.parent
    v2c = read_calib_txt(root / "calib_velo_to_cam.txt")
    c2c = read_calib_txt(root / "calib_cam_to_cam.txt")
    cam0_from_velo = np.eye(4)
    cam0_from_velo[:3, :3] = v2c["R"].reshape(3, 3)
    cam0_from_velo[:3, 3] = v2c["T"]
    rect_from_cam0 = np.eye(4)
    rect_from_cam0[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    P2 = c2c["P_rect_02"].reshape(3, 4)
    cam2_from_rect = np.eye(4)
    cam2_from_rect[:3, 3] = np.linalg.solve(P2[:, :3], P2[:, 3])  # P2 = K [I | t]
    return cam2_from_rect @ rect_from_cam0 @ cam0_from_velo


def lidar_icp_trajectory(drive: Path, init: np.ndarray, frames: list[int]) -> np.ndarray:
    """world_from_cam at ``frames`` by chaining point-to-plane ICP of their Velodyne scans.

    An independent reference: ICP starts from ``init``'s relative motions (pass the OXTS
    ground truth, so nothing of the VO leaks in) and refines them at 1.0, 0.5 and 0.25 m
    correspondence distances on 0.25 m voxels of the 3-60 m returns.
    """
    import open3d as o3d
    from tsmap.app.datasets.kitti_raw import read_velodyne_bin
    from tsmap.core.geometry import invert

    C = cam_from_velo(drive)
    reg = o3d.pipelines.registration

    def cloud(i):
        p = read_velodyne_bin(drive / "velodyne_points" / "data" / f"{i:010d}.bin")[:, :3]
        r = np.linalg.norm(p, axis=1)
        pc = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(p[(r > 3) & (r < 60)].astype(np.float64)))
        pc = pc.voxel_down_sample(0.25)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        return pc

    clouds = [cloud(i) for i in frames]
    out = [np.eye(4)]
    for k in range(1, len(frames)):
        a, b = frames[k - 1], frames[k]
        T = invert(C) @ (invert(init[a]) @ init[b]) @ C  # velo_a from velo_b
        for dist in (1.0, 0.5, 0.25):
            T = reg.registration_icp(clouds[k], clouds[k - 1], dist, T,
                                     reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=50)
                                     ).transformation
        out.append(out[-1] @ C @ T @ invert(C))
    return np.stack(out)


def feature_check(drive: Path, pairs: range = range(0, 50, 5)) -> dict:
    """GFTT + KLT against ORB + brute-force Hamming matching on consecutive frame pairs.

    Both get their 3D points from the same stereo KLT of frame i and are PnP-RANSACed (1.5 px)
    into frame i+1: time of detection + matching, PnP inliers, inlier ratio and the inliers'
    reprojection RMS (px), averaged over the pairs.
    """
    import cv2
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.pose import features

    seq = KittiRawSequence(drive)
    c = seq.calib
    orb = cv2.ORB_create(nfeatures=2000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def pnp(uv0, d, uv1):
        m = np.isfinite(d)
        z = c.fx_baseline / d[m]
        P = np.stack([(uv0[m, 0] - c.cx) / c.fx * z, (uv0[m, 1] - c.cy) / c.fy * z, z], 1)
        _, r, t, inl = cv2.solvePnPRansac(P, uv1[m].astype(np.float64), c.K, None,
                                          iterationsCount=100, reprojectionError=1.5)
        inl = inl.ravel()
        proj = cv2.projectPoints(P[inl], r, t, c.K, None)[0].reshape(-1, 2)
        rms = float(np.sqrt(np.mean(np.sum((proj - uv1[m][inl]) ** 2, axis=1))))
        return len(inl), len(inl) / m.sum(), rms

    out: dict = {"klt": [], "orb": []}
    for i in pairs:
        a, ar = features.to_gray(seq[i].left), features.to_gray(seq[i].right)
        b = features.to_gray(seq[i + 1].left)
        t0 = time.perf_counter()
        uv = features.detect_bucketed(a, np.zeros((0, 2), np.float32), 48, 6, quality=0.005,
                                      min_distance=9, border=12, half_resolution=True)
        uv1, ok = features.track_klt(a, b, uv, None, win=11, levels=3, iters=10)
        ms = 1000 * (time.perf_counter() - t0)
        d = features.stereo_match(a, ar, uv, c.width, None, win=11, levels=4)
        d[~ok] = np.nan
        out["klt"].append((ms, *pnp(uv, d, uv1)))
        t0 = time.perf_counter()
        k0, d0 = orb.detectAndCompute(a, None)
        k1, d1 = orb.detectAndCompute(b, None)
        matches = bf.match(d0, d1)
        ms = 1000 * (time.perf_counter() - t0)
        p0 = np.float32([k0[x.queryIdx].pt for x in matches])
        p1 = np.float32([k1[x.trainIdx].pt for x in matches])
        d = features.stereo_match(a, ar, p0, c.width, None, win=11, levels=4)
        out["orb"].append((ms, *pnp(p0, d, p1)))
    return {k: dict(zip(("ms", "inliers", "inlier_ratio", "rms_px"),
                        np.mean(v, axis=0).tolist(), strict=True)) for k, v in out.items()}


def plot_topview(est: np.ndarray, gt: np.ndarray, path: Path, title: str,
                 lidar: tuple[list[int], np.ndarray] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Left: the x-z plane to scale. Right: the same with x stretched, where the metre-level
    # lateral differences show.
    fig, axes = plt.subplots(1, 2, figsize=(11, 6), gridspec_kw={"width_ratios": [1, 1]})
    for ax, equal in zip(axes, (True, False), strict=True):
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k-", lw=2, label="ground truth (OXTS)")
        ax.plot(est[:, 0, 3], est[:, 2, 3], "r--", lw=1.5, label="StereoVO")
        if lidar is not None:
            ax.plot(lidar[1][:, 0, 3], lidar[1][:, 2, 3], "b^", ms=6, mfc="none",
                    label="Velodyne ICP (every 5th frame)")
        ax.plot(gt[-1, 0, 3], gt[-1, 2, 3], "ko")
        ax.plot(est[-1, 0, 3], est[-1, 2, 3], "ro")
        ax.set_xlabel("x (m, right)")
        ax.set_ylabel("z (m, forward)")
        if equal:
            ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[0].set_title(title, fontsize=9)
    axes[1].set_title("same, x stretched", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--plot", type=Path, default=Path("/tmp/vo_kitti_topview.png"))
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    ap.add_argument("--lidar-check", action="store_true",
                    help="also chain Velodyne ICP (open3d) as an independent reference")
    ap.add_argument("--features-check", action="store_true",
                    help="also compare GFTT+KLT with ORB matching on frame pairs")
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs over the drive; per-frame times are the minimum over them")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.threads is not None:
        import cv2

        cv2.setNumThreads(args.threads)
    from tsmap.pose import ate, endpoint_drift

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
    lidar = None
    if args.lidar_check:
        scans = sorted(int(p.stem) for p in (args.drive / "velodyne_points" / "data").glob("*.bin"))
        scans = [i for i in scans if i < len(est)]
        lid = lidar_icp_trajectory(args.drive, gt, scans)
        lidar = (scans, lid)
        length = drift["path_length_m"]
        e_vo = np.linalg.norm(est[scans[-1], :3, 3] - lid[-1, :3, 3])
        e_gt = np.linalg.norm(gt[scans[-1], :3, 3] - lid[-1, :3, 3])
        print(f"Velodyne ICP (frames {scans[0]}..{scans[-1]}, every 5th): endpoint vs VO "
              f"{e_vo:.3f} m ({100 * e_vo / length:.2f} %), vs OXTS {e_gt:.3f} m "
              f"({100 * e_gt / length:.2f} %)")
    if args.features_check:
        for name, r in feature_check(args.drive).items():
            print(f"{name}: {r['ms']:.1f} ms detect+match, {r['inliers']:.0f} PnP inliers "
                  f"({100 * r['inlier_ratio']:.0f} %), inlier RMS {r['rms_px']:.3f} px")
    plot_topview(est, gt, args.plot,
                 f"KITTI {args.drive.name}: drift {drift['percent']:.2f} %, "
                 f"ATE {a['rmse']:.2f} m", lidar)
    print(f"plot {args.plot}")


if __name__ == "__main__":
    main()
