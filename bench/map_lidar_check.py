"""An independent check of ``tsmap eval``'s map-against-LiDAR scores on a KITTI raw run.

Usage: python bench/map_lidar_check.py RUN_DIR [--drive DRIVE_DIR]

Recomputes precision, recall and F-score at 0.1 / 0.2 / 0.5 m and the median and mean
error of RUN_DIR/cloud.ply against the drive's Velodyne scans with none of tsmap's
evaluation code: calibration, scans and poses are read here with numpy, the sweeps are
motion compensated here, the ICP chain is seeded by the run's own poses (tsmap seeds it
with OXTS: a different start for the same optimum), voxels and nearest neighbours come from
Open3D (tsmap uses its own voxel grid and scipy), and the region is tested point by point
against every scan. The definitions are the ones docs/accuracy-and-speed.md states ("How the
map is scored against the LiDAR"). Prints both results side by side and the largest
difference in points.
"""

from __future__ import annotations

import argparse
import json
from datetime import datetime
from pathlib import Path

import numpy as np

RANGE = (3.0, 25.0)
ELEVATION = (-24.8, 2.0)
VOXEL = 0.05
TOLERANCES = (0.1, 0.2, 0.5)


def read_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array([float(x) for x in rest.split()])
        except ValueError:
            continue
    return out


def seconds(line: str) -> float | None:
    line = line.strip()
    if not line:
        return None
    day, clock = line.split()
    hms, frac = clock.split(".")
    t = datetime.strptime(f"{day} {hms}", "%Y-%m-%d %H:%M:%S")
    return (t.hour * 3600 + t.minute * 60 + t.second) + float("0." + frac)


def rodrigues(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def log_rotation(R: np.ndarray) -> np.ndarray:
    th = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    if th < 1e-12:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return th * v / (2 * np.sin(th))


def main() -> None:
    import open3d as o3d

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--drive", type=Path, default=None)
    args = ap.parse_args()
    run = args.run
    import yaml

    cfg = yaml.safe_load((run / "config.yaml").read_text())
    drive = args.drive or Path(cfg["source"]["path"])
    if not drive.is_absolute() and not drive.is_dir():
        drive = Path.cwd() / drive
    frames = [int(r.split(",")[1]) for r in (run / "frames.csv").read_text().splitlines()[1:]]
    poses = np.loadtxt(run / "poses_kitti.txt").reshape(-1, 3, 4)
    poses = np.concatenate([poses, np.tile([0, 0, 0, 1.0], (len(poses), 1, 1))], axis=1)
    run_pose = dict(zip(frames, poses, strict=True))

    # --- calibration: left colour camera (image_02) from the Velodyne
    c2c = read_calib(drive.parent / "calib_cam_to_cam.txt")
    v2c = read_calib(drive.parent / "calib_velo_to_cam.txt")
    P2 = c2c["P_rect_02"].reshape(3, 4)
    K = P2[:, :3]
    width, height = (int(x) for x in c2c["S_rect_02"])
    cam0_from_velo = np.eye(4)
    cam0_from_velo[:3, :3] = v2c["R"].reshape(3, 3)
    cam0_from_velo[:3, 3] = v2c["T"]
    rect = np.eye(4)
    rect[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    cam_from_rect = np.eye(4)
    cam_from_rect[:3, 3] = np.linalg.solve(K, P2[:, 3])
    C = cam_from_rect @ rect @ cam0_from_velo  # cam2 from velo
    Ci = np.linalg.inv(C)

    # --- frame times (image clock) and the sweeps
    cam_t = [seconds(x) for x in (drive / "image_02" / "timestamps.txt").read_text().splitlines()]
    vdir = drive / "velodyne_points"
    t_start = [seconds(x) for x in (vdir / "timestamps_start.txt").read_text().splitlines()]
    t_end = [seconds(x) for x in (vdir / "timestamps_end.txt").read_text().splitlines()]
    scans = [f for f in frames if (vdir / "data" / f"{f:010d}.bin").is_file()]
    pts = {}
    for f in scans:
        p = np.fromfile(vdir / "data" / f"{f:010d}.bin", dtype=np.float32).reshape(-1, 4)
        p = p[:, :3].astype(np.float64)
        a, b = t_start[f], t_end[f]
        # Constant velocity of the sensor from the run's poses of the neighbouring frames.
        lo, hi = (f - 1 if f - 1 in run_pose else f), (f + 1 if f + 1 in run_pose else f)
        M = Ci @ np.linalg.inv(run_pose[lo]) @ run_pose[hi] @ C
        dt = cam_t[hi] - cam_t[lo]
        w, v = log_rotation(M[:3, :3]) / dt, M[:3, 3] / dt
        az = np.arctan2(p[:, 1], p[:, 0])
        tau = (a + (np.pi - az) / (2 * np.pi) * (b - a)) - 0.5 * (a + b)
        corrected = np.empty_like(p)
        for i in range(len(p)):  # exact per-point transform (tsmap uses the first-order form)
            corrected[i] = rodrigues(w * tau[i]) @ p[i] + v * tau[i]
        pts[f] = corrected

    # --- ICP chain seeded by the run's poses
    reg = o3d.pipelines.registration

    def icp_cloud(p):
        r = np.linalg.norm(p, axis=1)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[(r >= 3) & (r <= 60)]))
        pc = pc.voxel_down_sample(0.25)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        return pc

    world_from_velo = [run_pose[scans[0]] @ C]
    for a, b in zip(scans[:-1], scans[1:], strict=True):
        T = Ci @ np.linalg.inv(run_pose[a]) @ run_pose[b] @ C
        for dist in (1.0, 0.5, 0.25):
            T = reg.registration_icp(icp_cloud(pts[b]), icp_cloud(pts[a]), dist, T,
                                     reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=50)
                                     ).transformation
        world_from_velo.append(world_from_velo[-1] @ T)
    world_from_cam = [W @ Ci for W in world_from_velo]

    def to_world(T, p):
        return p @ T[:3, :3].T + T[:3, 3]

    tan_lo, tan_hi = np.tan(np.radians(ELEVATION[0])), np.tan(np.radians(ELEVATION[1]))

    def seen(Wv, Wc, X):
        q = to_world(np.linalg.inv(Wc), X)
        z = np.where(q[:, 2] > 0, q[:, 2], np.nan)
        u = K[0, 0] * q[:, 0] / z + K[0, 2]
        v = K[1, 1] * q[:, 1] / z + K[1, 2]
        in_image = ((q[:, 2] > 0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5)
                    & (v < height - 0.5) & (np.linalg.norm(q, axis=1) <= RANGE[1]))
        s = to_world(np.linalg.inv(Wv), X)
        r = np.linalg.norm(s, axis=1)
        h = np.hypot(s[:, 0], s[:, 1])
        in_fov = ((r >= RANGE[0]) & (r <= RANGE[1]) & (s[:, 2] >= tan_lo * h)
                  & (s[:, 2] <= tan_hi * h))
        return in_image & in_fov

    def voxels(X):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X))
        return pc.voxel_down_sample(VOXEL)

    all_ref, visible = [], []
    for f, Wv, Wc in zip(scans, world_from_velo, world_from_cam, strict=True):
        X = to_world(Wv, pts[f])
        all_ref.append(X)
        visible.append(X[seen(Wv, Wc, X)])
    ref_all = voxels(np.concatenate(all_ref))
    ref_vis = voxels(np.concatenate(visible))
    cloud = o3d.io.read_point_cloud(str(run / "cloud.ply"))
    M = np.asarray(voxels(np.asarray(cloud.points, dtype=np.float64)).points)
    keep = np.zeros(len(M), bool)
    for Wv, Wc in zip(world_from_velo, world_from_cam, strict=True):
        keep |= seen(Wv, Wc, M)
    judged = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(M[keep]))
    d_pr = np.asarray(judged.compute_point_cloud_distance(ref_all))
    d_rp = np.asarray(ref_vis.compute_point_cloud_distance(judged))

    mine = {"error_median_m": float(np.median(d_pr)), "error_mean_m": float(np.mean(d_pr))}
    for t in TOLERANCES:
        p, r = float(np.mean(d_pr <= t)), float(np.mean(d_rp <= t))
        mine[t] = (p, r, 2 * p * r / (p + r) if p + r else 0.0)
    theirs = json.loads((run / "metrics.json").read_text()).get("map_lidar")
    print(f"run {run}: {len(scans)} scans, {len(M[keep])} map voxels judged, "
          f"{len(ref_vis.points)} reference voxels for recall")
    print("tolerance | this check P / R / F (%) | tsmap eval P / R / F (%)")
    worst = 0.0
    for t in TOLERANCES:
        p, r, f = (100 * x for x in mine[t])
        line = f"{t:9.1f} | {p:5.1f} / {r:5.1f} / {f:5.1f}"
        if theirs:
            at = theirs["at"][f"{t:g}"]
            q = [100 * at[k] for k in ("precision", "recall", "fscore")]
            worst = max(worst, abs(p - q[0]), abs(r - q[1]), abs(f - q[2]))
            line += f"        | {q[0]:5.1f} / {q[1]:5.1f} / {q[2]:5.1f}"
        print(line)
    print(f"median error {mine['error_median_m']:.3f} m, mean {mine['error_mean_m']:.3f} m"
          + (f" | tsmap: {theirs['error_median_m']:.3f} m, {theirs['error_mean_m']:.3f} m"
             if theirs else ""))
    if theirs:
        print(f"largest difference: {worst:.2f} points")


if __name__ == "__main__":
    main()
