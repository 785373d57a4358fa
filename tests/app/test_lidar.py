"""The LiDAR reference: sweep motion compensation, the ICP chain, the region and the scores,
on analytic scenes; the loaders' LiDAR access; and the product on the real KITTI drive."""

from __future__ import annotations

import json

import numpy as np
import pytest
from tsmap.app.lidar import (
    LidarEvalConfig,
    LidarReference,
    deskew_scan,
    icp_chain,
    score_map,
    trajectory_against_lidar,
)
from tsmap.core import StereoCalib
from tsmap.core.geometry import invert, make_pose, rotation_from_axis_angle, transform_points
from tsmap.fusion.evaluate import lidar_region

# Camera (x right, y down, z forward) from sensor (x forward, y left, z up), sensor 0.3 m
# behind and 0.1 m above the camera.
CAM_FROM_LIDAR = make_pose(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]),
                           [0.0, -0.1, -0.3])
CALIB = StereoCalib(fx=400.0, fy=400.0, cx=320.0, cy=120.0, baseline_m=0.5, width=640,
                    height=240)

# Planes n . x = d in sensor-world coordinates (x forward, y left, z up): the road, two
# walls that are not parallel to the motion, a far wall and an oblique one, so that
# point-to-plane ICP is constrained in every direction.
PLANES = [(np.array([0.0, 0.0, 1.0]), -1.7),
          (np.array([-0.1, 1.0, 0.0]) / np.hypot(0.1, 1.0), 7.0),
          (np.array([0.05, -1.0, 0.0]) / np.hypot(0.05, 1.0), 6.0),
          (np.array([1.0, 0.2, 0.0]) / np.hypot(1.0, 0.2), 45.0),
          (np.array([0.7, 0.7, 0.0]) / np.hypot(0.7, 0.7), 28.0)]


def ring_scan(world_from_sensor: np.ndarray, azimuths: int = 900, beams: int = 24
              ) -> np.ndarray:
    """A sweep of the planes from a sensor pose (points in the sensor frame)."""
    el = np.radians(np.linspace(-24.8, 2.0, beams))
    az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    R, o = world_from_sensor[:3, :3], world_from_sensor[:3, 3]
    dw = dirs @ R.T
    best = np.full(len(dirs), np.inf)
    for n, d in PLANES:
        den = dw @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - o @ n) / den
        t = np.where((t > 0.5) & np.isfinite(t), t, np.inf)
        best = np.minimum(best, t)
    ok = best < 80
    return dirs[ok] * best[ok, None]


def test_deskew_puts_every_point_where_the_sensor_saw_it_mid_sweep():
    omega = np.array([0.0, 0.0, 0.3])  # yaw rate (rad/s)
    vel = np.array([12.0, 0.5, 0.0])  # m/s, in the sensor frame
    sweep = (10.0, 10.1)
    mid = 10.05
    rng = np.random.default_rng(0)
    n = 4000
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(-0.4, 0.03, n)
    r = rng.uniform(3.0, 30.0, n)
    measured = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                         r * np.sin(el)], 1)
    # Where each point really is, in the sensor frame at mid-sweep: the sensor at the point's
    # time t sits at exp(tau [omega, vel]) relative to mid-sweep.
    t = sweep[0] + (np.pi - az) / (2 * np.pi) * (sweep[1] - sweep[0])
    tau = t - mid
    truth = np.stack([rotation_from_axis_angle(omega * k) @ p + vel * k
                      for p, k in zip(measured, tau, strict=True)])
    fixed = deskew_scan(measured, sweep, mid, omega, vel)
    err = np.linalg.norm(fixed - truth, axis=1)
    raw = np.linalg.norm(measured - truth, axis=1)
    assert err.max() < 5e-3, err.max()  # the first-order model's error over one sweep
    assert raw.max() > 0.5  # without compensation the sweep's ends are off by metres/2


def test_icp_chain_recovers_the_motion_from_a_perturbed_seed():
    truth = []
    for k in range(4):
        truth.append(make_pose(rotation_from_axis_angle([0.0, 0.0, 0.02 * k]),
                               [5.0 * k, 0.3 * k, 0.0]))
    scans = [ring_scan(T, azimuths=2000, beams=64) for T in truth]
    rel = [invert(a) @ b for a, b in zip(truth[:-1], truth[1:], strict=True)]
    rng = np.random.default_rng(1)
    seeds = [R @ make_pose(rotation_from_axis_angle(rng.normal(0, 0.01, 3)),
                           rng.normal(0, 0.25, 3)) for R in rel]
    poses, fitness = icp_chain(scans, seeds, LidarEvalConfig())
    for T, G in zip(poses, [invert(truth[0]) @ g for g in truth], strict=True):
        err = invert(G) @ T
        assert np.linalg.norm(err[:3, 3]) < 0.02
        assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 0.1
    assert min(fitness) > 0.5  # overlapping returns within 0.25 m (about 0.7 here)
    # The seed alone is off by decimetres: the test would catch a chain that ignores ICP.
    seeded = np.linalg.norm(seeds[0][:3, 3] - rel[0][:3, 3])
    assert seeded > 0.1


def _sensor_poses(n_frames: int) -> list[np.ndarray]:
    """Sensor poses in the planes' world: 4 m apart, turning slightly."""
    return [make_pose(rotation_from_axis_angle([0.0, 0.0, 0.01 * k]),
                             [4.0 * k, 0.0, 0.0]) for k in range(n_frames)]


def _reference(n_frames: int = 3) -> LidarReference:
    lidar_poses = _sensor_poses(n_frames)
    # The run's world is the first camera's frame.
    lidar_from_cam = invert(CAM_FROM_LIDAR)
    cam0 = lidar_poses[0] @ lidar_from_cam
    world_from_cam = np.stack([invert(cam0) @ T @ lidar_from_cam for T in lidar_poses])
    scans = [ring_scan(T, azimuths=2000, beams=64) for T in lidar_poses]  # an HDL-64E
    return LidarReference(positions=list(range(0, 5 * n_frames, 5)),
                          world_from_cam=world_from_cam, cam_from_lidar=CAM_FROM_LIDAR,
                          scans=scans, method="icp_chain", elevation_deg=(-24.8, 2.0))


def _dense_surface(ref: LidarReference, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The planes as a map would hold them: dense sweeps (4x the reference's azimuths, 3x
    its beams, offset between them), in the run's world."""
    pts = []
    for S, W in zip(_sensor_poses(len(ref.positions)), ref.world_from_lidar, strict=True):
        for tilt in (-0.3, 0.0, 0.3):
            R = make_pose(rotation_from_axis_angle([0.0, np.radians(tilt), 0.0]))
            dense = transform_points(R, ring_scan(S @ R, azimuths=8000, beams=64))
            pts.append(transform_points(W, dense))
    return np.concatenate(pts) + np.asarray(offset)


def test_region_keeps_what_one_frame_sees_with_both_sensors():
    ref = _reference(1)
    W_l, W_c = ref.world_from_lidar, ref.world_from_cam
    cam = lambda p: transform_points(W_c[0], np.array([p], float))  # noqa: E731
    args = (W_l, W_c, CALIB.K, CALIB.width, CALIB.height, (3.0, 25.0), (-24.8, 2.0))
    ahead = cam([0.0, 1.0, 10.0])  # 10 m ahead, 1 m below the camera: road-ish
    assert lidar_region(ahead, *args).all()
    assert not lidar_region(cam([0.0, 1.0, 27.0]), *args).any()  # beyond the range
    assert not lidar_region(cam([0.0, 1.0, -10.0]), *args).any()  # behind the camera
    assert not lidar_region(cam([0.0, -3.0, 10.0]), *args).any()  # above the beams
    assert not lidar_region(cam([0.0, 0.5, 2.0]), *args).any()  # nearer than 3 m
    assert not lidar_region(cam([12.0, 1.0, 10.0]), *args).any()  # outside the image


def test_scores_are_perfect_for_the_true_surface_and_fall_for_a_shifted_one():
    ref = _reference(3)
    good = score_map(_dense_surface(ref), ref, CALIB).metrics
    at = good["at"]["0.2"]
    # Not 1: on the road 15-25 m out an HDL-64E's rings lie metres apart, and the exact
    # surface between them is farther than 0.2 m from every return (measured 0.94 here).
    assert at["precision"] > 0.9 and at["recall"] > 0.97, good
    assert good["error_median_m"] < 0.05  # 5 cm voxel means against ring samples
    bad = score_map(_dense_surface(ref, offset=(0.0, 0.35, 0.0)), ref, CALIB).metrics
    assert bad["at"]["0.2"]["precision"] < 0.5, bad
    assert bad["at"]["0.5"]["precision"] > 0.9  # the shift is 0.35 m
    assert 0.2 < bad["error_median_m"] < 0.4
    # Recall counts reference points only: an empty map recalls nothing.
    empty = score_map(np.zeros((0, 3)), ref, CALIB).metrics
    assert empty["at"]["0.2"]["recall"] == 0.0 and empty["map_points"] == 0


def test_trajectory_against_lidar_reports_both_trajectories_from_the_first_scan():
    ref = _reference(3)
    est = ref.world_from_cam.copy()
    est[-1, 0, 3] += 0.4  # the run's last scan frame is 0.4 m off
    gt = ref.world_from_cam.copy()
    out = trajectory_against_lidar(ref, ref.positions, est, gt)
    assert out["estimated"]["endpoint_drift_m"] == pytest.approx(0.4, abs=1e-6)
    assert out["ground_truth"]["endpoint_drift_m"] == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------------------- the loaders


def test_kitti_raw_gives_scans_sweeps_and_the_camera_from_lidar_transform(tmp_path, fake):
    from tsmap.app.datasets.kitti_raw import KittiRawSequence, lidar_disparity

    pts = np.array([[10.0, 1.0, -1.0, 0.3], [8.0, -2.0, 0.2, 0.7]], np.float32)
    drive = fake.make_kitti_raw(tmp_path, n=3, velodyne={0: pts, 2: pts})
    vdir = drive / "velodyne_points"
    (vdir / "timestamps_start.txt").write_text(
        "2011-09-26 13:08:24.915000000\n\n2011-09-26 13:08:25.121000000\n")
    (vdir / "timestamps_end.txt").write_text(
        "2011-09-26 13:08:25.018000000\n\n2011-09-26 13:08:25.224000000\n")
    seq = KittiRawSequence(drive)
    assert seq.lidar_frames() == [0, 2]
    np.testing.assert_array_equal(seq.lidar_scan(2), pts)
    start, end = seq.lidar_sweep(0)
    # The images' clock starts at 13:08:24.967930880 (conftest.kitti_stamp).
    assert start == pytest.approx(0.915 - 0.967930880, abs=1e-9)
    assert end - start == pytest.approx(0.103, abs=1e-9)
    assert seq.lidar_sweep(1) is None
    # cam_from_lidar projects like the loader's own LiDAR disparity.
    X = transform_points(seq.cam_from_lidar, pts[:, :3])
    u = np.rint(seq.calib.fx * X[:, 0] / X[:, 2] + seq.calib.cx).astype(int)
    v = np.rint(seq.calib.fy * X[:, 1] / X[:, 2] + seq.calib.cy).astype(int)
    disp = lidar_disparity(pts, fake.fake_rect_from_velo(), seq.P_left, seq.calib.width,
                           seq.calib.height, seq.calib.fx_baseline)
    inside = (u >= 0) & (u < seq.calib.width) & (v >= 0) & (v < seq.calib.height)
    assert inside.any()
    np.testing.assert_allclose(disp[v[inside], u[inside]],
                               seq.calib.fx_baseline / X[inside, 2], rtol=1e-5)


# ------------------------------------------------------------------------- real data


def test_real_drive_map_and_trajectory_against_its_lidar(tmp_path, real_drive):
    """The whole drive 0009 with the defaults: the map against its own Velodyne scans."""
    from tsmap.app.cli import main

    out = tmp_path / "run"
    assert main(["run", str(real_drive), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    ml = m["map_lidar"]
    assert ml["reference"]["scans"] == 11 and ml["reference"]["motion_compensated"]
    at = ml["at"]["0.2"]
    # Floors with a margin below the default map's figures (docs/accuracy-and-speed.md,
    # "KITTI 0009, by pose source"), wide enough for a few points of run-to-run spread.
    assert at["precision"] >= 0.82, ml
    assert at["recall"] >= 0.81, ml
    assert ml["error_median_m"] <= 0.085, ml
    traj = m["trajectory_lidar"]
    # The stereo VO ends within 0.3 % of the path of the LiDAR chain; OXTS 2.5 % away.
    assert traj["estimated"]["endpoint_drift_pct"] < 0.3, traj
    assert traj["ground_truth"]["endpoint_drift_pct"] > 1.5, traj
    for name in ("map_lidar_error.png", "map_lidar_top.png"):
        assert (out / name).stat().st_size > 10_000
    assert "Map against the LiDAR" in (out / "report.md").read_text()
