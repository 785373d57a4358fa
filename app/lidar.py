"""LiDAR references: a source's own laser scans, placed in a run's world, to judge its map.

Where a source has LiDAR (KITTI raw ``velodyne_points/``, KITTI odometry ``velodyne/``), the
scans of the frames a run mapped become an independent reference for the fused map and for
the trajectory:

1. Motion compensation (KITTI raw only; the odometry benchmark's scans are compensated
   already). A sweep takes 0.1 s while the car moves about a metre, so each point is moved to
   where the sensor was when it faced forward (mid-sweep, when KITTI triggers the cameras),
   under a constant velocity taken from the seed trajectory. Point times come from the
   azimuth: the HDL-64E turns clockwise seen from above, starting and ending facing
   backwards (``timestamps_start/end.txt`` bound the sweep).
2. Poses. KITTI odometry with a poses file: the ground truth. Otherwise an ICP chain:
   consecutive scans are registered point-to-plane (Open3D, coarse to fine), starting from the
   seed's relative motion (the source's ground truth, e.g. OXTS, when present; else the run's
   own poses). The chain is anchored at the run's pose of the first scan frame, so a pose
   error of the run does not move the reference (beyond that one rigid anchor, exact when the
   first scan is the run's first frame, as on a drive mapped from its start).
3. The reference cloud: every scan's points in the run's world through ``cam_from_lidar``.

The same chain is a trajectory reference (``trajectory_lidar`` in metrics.json), independent of
both the run and OXTS.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from tsmap.core import ConfigError
from tsmap.core.geometry import axis_angle_from_rotation, invert, transform_points

log = logging.getLogger("tsmap.app")

__all__ = ["LidarEvalConfig", "LidarReference", "build_lidar_reference", "has_lidar"]


@dataclass
class LidarEvalConfig:
    """The map-against-LiDAR evaluation (``eval.lidar`` in the config)."""

    # --- user settings
    enabled: bool = True
    """Score the map against the source's LiDAR when the source has scans."""
    range_max_m: float = 25.0
    """Region: farthest distance from a scan's sensor (and depth in that frame's camera) at
    which a point counts; beyond it the scans thin out to rings metres apart on the road."""
    tolerances_m: list[float] = field(default_factory=lambda: [0.1, 0.2, 0.5])
    """Distances at which precision, recall and F-score are reported."""

    # --- advanced
    range_min_m: float = 3.0
    """Region: nearest distance from a scan's sensor at which a point counts (the cameras
    see no nearer than about 3 m over the bonnet)."""
    elevation_deg: list[float] | None = None
    """Region: the LiDAR's vertical field of view [lowest, highest] in degrees; None takes
    the sensor's own (HDL-64E: -24.8 to +2.0)."""
    voxel_m: float = 0.05
    """Both clouds are averaged on voxels of this size before scoring, so neither side's
    point density weighs in."""
    deskew: bool = True
    """Compensate the sensor's motion during a sweep (KITTI raw)."""
    icp_voxel_m: float = 0.25
    """ICP chain: voxel size of the scans being registered."""
    icp_distances_m: list[float] = field(default_factory=lambda: [1.0, 0.5, 0.25])
    """ICP chain: correspondence distances of the coarse-to-fine point-to-plane passes."""
    icp_range_m: list[float] = field(default_factory=lambda: [3.0, 60.0])
    """ICP chain: sensor range of the points used for registration."""

    def __post_init__(self) -> None:
        if not 0 <= self.range_min_m < self.range_max_m:
            raise ConfigError.field("range_max_m", self.range_max_m,
                                    f"greater than range_min_m={self.range_min_m}")
        if self.elevation_deg is not None and (len(self.elevation_deg) != 2 or
                                               not self.elevation_deg[0] < self.elevation_deg[1]):
            raise ConfigError.field("elevation_deg", self.elevation_deg,
                                    "[lowest, highest] degrees, lowest < highest")
        if not self.voxel_m > 0:
            raise ConfigError.field("voxel_m", self.voxel_m, "a positive number of metres")
        if not self.tolerances_m or min(self.tolerances_m) <= 0:
            raise ConfigError.field("tolerances_m", self.tolerances_m,
                                    "a list of positive distances")
        if not self.icp_voxel_m > 0:
            raise ConfigError.field("icp_voxel_m", self.icp_voxel_m, "a positive number of metres")
        if not self.icp_distances_m or min(self.icp_distances_m) <= 0:
            raise ConfigError.field("icp_distances_m", self.icp_distances_m,
                                    "a list of positive distances")
        if len(self.icp_range_m) != 2 or not 0 <= self.icp_range_m[0] < self.icp_range_m[1]:
            raise ConfigError.field("icp_range_m", self.icp_range_m, "[nearest, farthest] metres")


@dataclass
class LidarReference:
    """LiDAR scans of some of a run's frames, in the run's world."""

    positions: list[int]
    """Sequence positions of the frames whose scans are used."""
    world_from_cam: np.ndarray
    """S x 4 x 4: the reference's left-camera poses at those frames, in the run's world."""
    cam_from_lidar: np.ndarray
    """4 x 4: left camera from the LiDAR sensor."""
    scans: list[np.ndarray]
    """Per frame, N x 3 points in the sensor frame (motion compensated to the image time)."""
    method: str
    """How the poses were found: ``icp_chain`` or ``ground_truth``."""
    elevation_deg: tuple[float, float]
    """The sensor's vertical field of view."""
    deskewed: bool = False
    """Whether the scans were motion compensated here."""
    icp_fitness: list[float] = field(default_factory=list)
    """ICP chain: inlier share of each registration (one per consecutive pair)."""

    @property
    def world_from_lidar(self) -> np.ndarray:
        return self.world_from_cam @ self.cam_from_lidar

    def world_points(self) -> np.ndarray:
        """All scans' points in the run's world (N x 3 float64)."""
        parts = [transform_points(T, s) for T, s in zip(self.world_from_lidar, self.scans,
                                                        strict=True)]
        return np.concatenate(parts) if parts else np.zeros((0, 3))


def has_lidar(sequence) -> bool:
    """Whether the source has LiDAR scans."""
    return len(sequence.lidar_frames()) > 0


# ---------------------------------------------------------------------------- deskew


def _velocity(seed: dict[int, np.ndarray], times: np.ndarray, position: int,
              cam_from_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(angular rad/s, linear m/s) of the sensor at ``position``, in its own frame, from the
    seed poses of the neighbouring frames (central difference where both exist)."""
    a = position - 1 if position - 1 in seed else position
    b = position + 1 if position + 1 in seed else position
    if a == b or times[b] == times[a]:
        return None
    Wa = seed[a] @ cam_from_lidar
    Wb = seed[b] @ cam_from_lidar
    M = invert(Wa) @ Wb  # sensor(a) from sensor(b): the motion over the interval
    dt = float(times[b] - times[a])
    # Re-express the interval's motion in the sensor frame at ``position`` (it differs from
    # frame a's by at most one frame's rotation, a second-order effect that is kept anyway).
    Wp = seed[position] @ cam_from_lidar
    R = (invert(Wp) @ Wa)[:3, :3]
    omega = R @ axis_angle_from_rotation(M[:3, :3]) / dt
    vel = R @ M[:3, 3] / dt
    return omega, vel


def deskew_scan(points: np.ndarray, sweep: tuple[float, float], target_time: float,
                omega: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Move each point of a clockwise sweep to the sensor frame at ``target_time``.

    A point at azimuth a = atan2(y, x) was measured at
    t = start + (pi - a) / (2 pi) * (end - start): the sweep starts facing backwards and
    passes the left side before the front. Under a constant twist (omega, velocity) the
    sensor at t is, seen from the sensor at the target time, displaced by
    tau * (omega x p + velocity) with tau = t - target_time, to first order (the second-order
    term is below a millimetre for a car's motion over one sweep).
    """
    P = np.asarray(points, dtype=np.float64)[:, :3]
    start, end = sweep
    az = np.arctan2(P[:, 1], P[:, 0])
    t = start + (np.pi - az) / (2.0 * np.pi) * (end - start)
    tau = (t - target_time)[:, None]
    return P + tau * (np.cross(np.broadcast_to(omega, P.shape), P) + velocity)


# --------------------------------------------------------------------------- ICP chain


def _icp_cloud(points: np.ndarray, cfg: LidarEvalConfig):
    import open3d as o3d

    r = np.linalg.norm(points, axis=1)
    keep = (r >= cfg.icp_range_m[0]) & (r <= cfg.icp_range_m[1])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[keep]))
    pc = pc.voxel_down_sample(cfg.icp_voxel_m)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * cfg.icp_voxel_m,
                                                             max_nn=30))
    return pc


def icp_chain(scans: list[np.ndarray], seed_motions: list[np.ndarray],
              cfg: LidarEvalConfig) -> tuple[np.ndarray, list[float]]:
    """world_from_lidar of each scan (the first at identity) by registering each scan to
    the one before it, point-to-plane, from ``seed_motions[k]`` = lidar_k from lidar_k+1.

    Returns the poses (S x 4 x 4) and each registration's fitness (inlier share at the
    finest distance).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = [_icp_cloud(s, cfg) for s in scans]
    poses = [np.eye(4)]
    fitness = []
    for k in range(1, len(scans)):
        T = np.asarray(seed_motions[k - 1], dtype=np.float64)
        result = None
        for dist in cfg.icp_distances_m:
            result = reg.registration_icp(
                clouds[k], clouds[k - 1], float(dist), T,
                reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=50))
            T = np.asarray(result.transformation)
        fitness.append(float(result.fitness) if result is not None else 0.0)
        poses.append(poses[-1] @ T)
    return np.stack(poses), fitness


# ----------------------------------------------------------------------------- build


def build_lidar_reference(sequence, positions: list[int], run_world_from_cam: np.ndarray,
                          config: LidarEvalConfig | None = None) -> LidarReference | None:
    """The LiDAR reference of the frames at ``positions`` that have scans (None if none).

    ``run_world_from_cam[i]`` is the run's pose of ``positions[i]``: it anchors the reference
    and seeds the chain when the source has no ground-truth poses.
    """
    cfg = config or LidarEvalConfig()
    if not has_lidar(sequence):
        return None
    run_pose = {int(p): np.asarray(T, dtype=np.float64)
                for p, T in zip(positions, run_world_from_cam, strict=True)}
    scan_pos = [p for p in sequence.lidar_frames() if p in run_pose]
    if not scan_pos:
        return None
    cam_from_lidar = np.asarray(sequence.cam_from_lidar, dtype=np.float64)
    gt = sequence.gt_poses()
    seed = ({i: gt[i] for i in range(len(gt))} if gt is not None else run_pose)
    times = np.asarray(sequence.timestamps(), dtype=np.float64)

    scans = []
    deskewed = False
    for p in scan_pos:
        pts = np.asarray(sequence.lidar_scan(p), dtype=np.float64)[:, :3]
        sweep = sequence.lidar_sweep(p)
        if cfg.deskew and sweep is not None:
            vel = _velocity(seed, times, p, cam_from_lidar)
            if vel is not None:
                # KITTI fires the cameras as the sensor faces forward, mid-sweep, so the scan
                # is deskewed to that instant; the images' own time stamps are logged later
                # (docs/experiments/map-accuracy.md, "The LiDAR reference").
                pts = deskew_scan(pts, sweep, 0.5 * (sweep[0] + sweep[1]), *vel)
                deskewed = True
        scans.append(pts)

    elevation = tuple(cfg.elevation_deg or sequence.lidar_elevation_deg or (-24.8, 2.0))
    use_gt = sequence.format == "kitti_odometry" and gt is not None
    fitness: list[float] = []
    if use_gt:
        rel = [invert(gt[scan_pos[0]]) @ gt[p] for p in scan_pos]
        method = "ground_truth"
    else:
        lidar_from_cam = invert(cam_from_lidar)
        motions = [lidar_from_cam @ invert(seed[a]) @ seed[b] @ cam_from_lidar
                   for a, b in zip(scan_pos[:-1], scan_pos[1:], strict=True)]
        chain, fitness = icp_chain(scans, motions, cfg)
        rel = [cam_from_lidar @ T @ lidar_from_cam for T in chain]
        method = "icp_chain"
    anchor = run_pose[scan_pos[0]]
    world_from_cam = np.stack([anchor @ T for T in rel])
    log.info("LiDAR reference: %d scans, %s%s", len(scan_pos), method,
             ", motion compensated" if deskewed else "")
    return LidarReference(positions=scan_pos, world_from_cam=world_from_cam,
                          cam_from_lidar=cam_from_lidar, scans=scans, method=method,
                          elevation_deg=(float(elevation[0]), float(elevation[1])),
                          deskewed=deskewed, icp_fitness=fitness)


# ----------------------------------------------------------------------------- score


@dataclass
class MapLidarScore:
    """The map against a LiDAR reference: metrics and what the pictures need."""

    metrics: dict
    """precision/recall/F per tolerance, error stats, the region (metrics.json ``map_lidar``)."""
    map_in_region: np.ndarray
    """N bool: which of the map's (voxel-averaged) points lie in the region."""
    map_error_m: np.ndarray
    """N float: each of those points' distance to the region's reference (inf outside)."""
    reference_in_region: np.ndarray
    """M x 3: the reference points recall counts (world, voxel-averaged)."""
    reference_all: np.ndarray
    """K x 3: every scan's returns (world, voxel-averaged), which precision measures to."""
    map_points: np.ndarray
    """N x 3: the map's voxel-averaged points (world)."""
    calib: object
    """The left camera (StereoCalib) whose images bound the region."""


def score_map(points: np.ndarray, reference: LidarReference, calib,
              config: LidarEvalConfig | None = None) -> MapLidarScore:
    """Score map points (world, N x 3) against ``reference`` inside the stated region."""
    from tsmap.fusion.evaluate import (
        compare_to_reference,
        lidar_region,
        nearest_distance,
        voxel_mean,
    )

    cfg = config or LidarEvalConfig()
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rng = (cfg.range_min_m, cfg.range_max_m)
    K, W, H = calib.K, calib.width, calib.height
    # The reference: each scan's own returns that its frame's camera has in view. A return
    # is something the sensor saw from there, and the camera sits beside it, so this keeps
    # what the camera could see and drops what only the LiDAR's other directions reach.
    parts = []
    for W_l, W_c, scan in zip(reference.world_from_lidar, reference.world_from_cam,
                              reference.scans, strict=True):
        X = transform_points(W_l, scan)
        parts.append(X[lidar_region(X, W_l[None], W_c[None], K, W, H, rng,
                                    reference.elevation_deg)])
    Rr = voxel_mean(np.concatenate(parts) if parts else np.zeros((0, 3)), cfg.voxel_m)
    # The map: averaged on voxels first (cheaper; only voxels on the region's border move),
    # then the points that some frame's camera and scan could both see.
    Pv = voxel_mean(P, cfg.voxel_m)
    in_map = lidar_region(Pv, reference.world_from_lidar, reference.world_from_cam, K, W, H,
                          rng, reference.elevation_deg)
    # A map point is judged against every return of every scan (the densest sampling of the
    # surfaces it may lie on), not only the returns its own frames' cameras had in view.
    Rall = voxel_mean(reference.world_points(), cfg.voxel_m)
    scores = compare_to_reference(Pv[in_map], Rr, cfg.tolerances_m, precision_reference=Rall)
    err = np.full(len(Pv), np.inf)
    if in_map.any() and len(Rall):
        err[in_map] = nearest_distance(Pv[in_map], Rall)
    scores["region"] = {
        "range_m": [cfg.range_min_m, cfg.range_max_m],
        "elevation_deg": list(reference.elevation_deg),
        "voxel_m": cfg.voxel_m,
        "definition": "precision: map points that for some scan frame lie within range_m "
                      "of the sensor, inside its vertical field of view and inside that "
                      "frame's left image, against every scan's returns; recall: each "
                      "scan's returns inside its own frame's left image within range_m",
    }
    scores["map_points_total"] = int(len(Pv))
    scores["map_share_in_region"] = float(in_map.mean()) if len(Pv) else 0.0
    scores["reference"] = {"method": reference.method, "scans": len(reference.positions),
                           "frames": [int(p) for p in reference.positions],
                           "motion_compensated": reference.deskewed,
                           "icp_fitness_min": (min(reference.icp_fitness)
                                               if reference.icp_fitness else None)}
    return MapLidarScore(metrics=scores, map_in_region=in_map, map_error_m=err,
                         reference_in_region=Rr, reference_all=Rall, map_points=Pv,
                         calib=calib)


def trajectory_against_lidar(reference: LidarReference, positions: list[int],
                             est_world_from_cam: np.ndarray,
                             gt_world_from_cam: np.ndarray | None) -> dict | None:
    """The run's trajectory (and the source's ground truth, e.g. OXTS) at the scan frames
    against the LiDAR chain, every trajectory anchored at the first scan frame."""
    from tsmap.pose.metrics import trajectory_metrics

    if len(reference.positions) < 2:
        return None
    where = {int(p): i for i, p in enumerate(positions)}
    idx = [where[p] for p in reference.positions]
    ref = reference.world_from_cam

    def anchored(T):
        return np.stack([invert(T[0]) @ x for x in T])

    def headline(m):
        drift = m.get("drift") or {}
        return {"frames": m.get("frames"), "path_length_m": m.get("path_length_m"),
                "ate_rmse_m": (m.get("ate") or {}).get("rmse"),
                "endpoint_drift_m": drift.get("endpoint_m"),
                "endpoint_drift_pct": drift.get("percent"),
                "endpoint_rotation_deg": drift.get("rotation_deg")}

    out = {"reference": reference.method, "frames": [int(p) for p in reference.positions],
           "estimated": headline(trajectory_metrics(anchored(est_world_from_cam[idx]),
                                                    anchored(ref), sim3=False))}
    if gt_world_from_cam is not None:
        out["ground_truth"] = headline(trajectory_metrics(anchored(gt_world_from_cam[idx]),
                                                          anchored(ref), sim3=False))
    return out
