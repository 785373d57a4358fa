"""StereoVO: geometry pieces on analytic problems, the whole tracker on exact synthetic worlds
(a textured plane under constant velocity, the synthetic street) and on the real KITTI drive."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from tsmap.core.geometry import invert, make_pose, rotation_angle, rotation_from_axis_angle
from tsmap.core.types import DepthFrame, StereoCalib, StereoFrame
from tsmap.pose import bundle
from tsmap.pose.stereo_vo import StereoVO, StereoVOConfig

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
KITTI_DRIVE = DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0009_sync"


def _ate_rmse(est: np.ndarray, gt: np.ndarray) -> float:
    """Camera-centre RMSE after rigid Umeyama alignment (written here, independent of metrics)."""
    pe, pg = est[:, :3, 3], gt[:, :3, 3]
    me, mg = pe.mean(0), pg.mean(0)
    U, _, Vt = np.linalg.svd((pg - mg).T @ (pe - me))
    S = np.eye(3)
    S[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    R = U @ S @ Vt
    err = pg - ((pe - me) @ R.T + mg)
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


def _drift_pct(est: np.ndarray, gt: np.ndarray) -> float:
    length = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    return float(100.0 * np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) / length)


def _run(frames, config: StereoVOConfig | None = None):
    vo = StereoVO(config)
    out = [vo.update(f, None) for f in frames]
    return vo, np.stack([e.world_from_cam for e in out]), np.array([e.valid for e in out])


# ------------------------------------------------------------------ bundle / refinement


def _ba_problem(seed: int = 0, offset: float = 0.0):
    rng = np.random.default_rng(seed)
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    b = 0.54
    n = 300
    P = np.c_[rng.uniform(-15, 15, n), rng.uniform(-3, 2, n), rng.uniform(5, 60, n)]
    poses = np.stack([make_pose(rotation_from_axis_angle([0, 0.01 * k, 0]), [0, 0, -1.0 * k])
                      for k in range(5)])
    cams, pts, uv, ur = [], [], [], []
    for k in range(5):
        pc = P @ poses[k, :3, :3].T + poses[k, :3, 3]
        u, v, r = bundle.project_stereo(pc, K[0, 0], K[1, 1], K[0, 2], K[1, 2], b)
        for j in np.flatnonzero(rng.random(n) < 0.8):
            cams.append(k)
            pts.append(j)
            uv.append([u[j], v[j]])
            ur.append(r[j] + offset if rng.random() < 0.7 else np.nan)
    cams, pts = np.array(cams), np.array(pts)
    uv = np.array(uv) + rng.normal(0, 0.3, (len(cams), 2))
    ur = np.array(ur) + rng.normal(0, 0.3, len(cams))
    uv[:15] += 25.0  # gross outliers the robust loss must ignore
    start = poses.copy()
    for k in range(1, 5):
        start[k] = bundle.apply_delta(poses[k], rng.normal(0, [0.05] * 3 + [0.005] * 3))
    return K, b, poses, start, P + rng.normal(0, 0.2, P.shape), cams, pts, uv, ur


def _max_centre_error(a: np.ndarray, b: np.ndarray) -> float:
    return max(np.linalg.norm(invert(x)[:3, 3] - invert(y)[:3, 3])
               for x, y in zip(a, b, strict=True))


def test_schur_bundle_adjustment_recovers_the_window():
    K, b, poses, start, X0, cams, pts, uv, ur = _ba_problem()
    assert _max_centre_error(start, poses) > 0.04
    out, X, off = bundle.bundle_adjust_schur(start, 1, X0, cams, pts, uv, ur, K, b,
                                             iterations=10)
    assert off is None
    assert np.allclose(out[0], start[0])  # the gauge pose stays fixed
    assert _max_centre_error(out, poses) < 0.005


def test_disparity_offset_is_estimated_and_fixes_the_scale():
    K, b, poses, start, X0, cams, pts, uv, ur = _ba_problem(seed=2, offset=0.45)
    ignored, _, _ = bundle.bundle_adjust_schur(start, 1, X0, cams, pts, uv, ur, K, b,
                                               iterations=10)
    out, _, off = bundle.bundle_adjust_schur(start, 1, X0, cams, pts, uv, ur, K, b,
                                             iterations=10, disparity_offset=0.0)
    assert off == pytest.approx(0.45, abs=0.06)
    assert _max_centre_error(out, poses) < 0.006
    assert _max_centre_error(ignored, poses) > 3 * _max_centre_error(out, poses)


def test_refine_pose_is_exact_on_noise_free_stereo_points():
    rng = np.random.default_rng(4)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    P = np.c_[rng.uniform(-8, 8, 200), rng.uniform(-3, 3, 200), rng.uniform(4, 40, 200)]
    truth = make_pose(rotation_from_axis_angle([0.01, -0.02, 0.005]), [0.1, -0.05, 0.8])
    pc = P @ truth[:3, :3].T + truth[:3, 3]
    u, v, ur = bundle.project_stereo(pc, 500, 500, 320, 240, 0.5)
    ur[::3] = np.nan  # some points without a right observation
    start = bundle.apply_delta(truth, [0.05, 0.02, -0.1, 0.01, 0.005, -0.01])
    out = bundle.refine_pose(start, P, np.c_[u, v], ur, K, 0.5, iterations=10)
    assert np.abs(out - truth).max() < 1e-6
    assert np.all(bundle.stereo_errors(out, P, np.c_[u, v], ur, K, 0.5) < 1e-4)


# ------------------------------------------------------------------ constant velocity plane


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for cells, amp in ((8, 0.5), (32, 0.8), (128, 1.0), (256, 0.6)):
        noise = rng.standard_normal((cells, cells)).astype(np.float32)
        img += amp * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min())
    return (255 * img).astype(np.uint8)


def _plane_frames(n: int, cur_from_prev: np.ndarray):
    """A textured slanted wall seen by a stereo pair moving at constant velocity (exact)."""
    import cv2

    calib = StereoCalib(fx=300.0, fy=300.0, cx=159.5, cy=119.5, baseline_m=0.5, width=320,
                        height=240)
    tex = _texture(5)
    s = 0.02  # metres per texture pixel: a 20 m wall
    th = np.radians(25.0)
    e1, e2 = np.array([np.cos(th), 0, np.sin(th)]), np.array([0.0, 1.0, 0.0])
    origin = np.array([0.0, 0.0, 12.0]) - 512 * s * (e1 + e2)
    world_from_cam = np.eye(4)
    frames = []
    for i in range(n):
        cam_from_world = invert(world_from_cam)
        eyes = []
        for dx in (0.0, -calib.baseline_m):  # right eye sits at +b: points shift by -b
            T = make_pose(None, [dx, 0, 0]) @ cam_from_world
            R, t = T[:3, :3], T[:3, 3]
            H = calib.K @ np.c_[R @ e1 * s, R @ e2 * s, R @ origin + t]
            g = cv2.warpPerspective(tex, H, (calib.width, calib.height), flags=cv2.INTER_LINEAR)
            eyes.append(np.repeat(g[:, :, None], 3, axis=2))
        frames.append(StereoFrame(i, 0.1 * i, eyes[0], eyes[1], calib,
                                  gt_world_from_cam=world_from_cam.copy()))
        world_from_cam = world_from_cam @ invert(cur_from_prev)
    return frames


def test_prior_is_identity_at_start_and_the_constant_motion_after():
    motion = make_pose(rotation_from_axis_angle([0.0, np.radians(0.4), 0.0]), [0.02, 0.0, -0.3])
    frames = _plane_frames(12, motion)
    vo = StereoVO()
    assert np.array_equal(vo.prior(0), np.eye(4))
    poses = []
    for i, f in enumerate(frames):
        prior = vo.prior(i)
        if i <= 1:
            assert np.array_equal(prior, np.eye(4))
        else:
            # The prior is exactly the last estimated motion (cur_from_prev convention) ...
            assert np.allclose(prior, invert(poses[-1]) @ poses[-2], atol=1e-12)
            # ... and that is the true constant motion to the VO's accuracy (0.3 m steps at
            # 6-12 m from a single plane, the hardest case for lateral vs yaw).
            assert np.linalg.norm(prior[:3, 3] - motion[:3, 3]) < 0.015
            assert np.degrees(rotation_angle(prior @ invert(motion))) < 0.1
        est = vo.update(f)
        poses.append(est.world_from_cam)
        assert est.valid and est.source == "vo"
        assert np.linalg.norm(est.world_from_cam[:3, 3] - f.gt_world_from_cam[:3, 3]) < 0.03
    assert vo.stats["frames"] == 12 and vo.stats["invalid"] == 0
    vo.reset()
    assert np.array_equal(vo.prior(0), np.eye(4)) and vo.stats["frames"] == 0


def test_depth_frame_points_are_used_when_given():
    motion = make_pose(None, [0.0, 0.0, -0.3])
    frames = _plane_frames(6, motion)
    vo = StereoVO()
    for f in frames:
        # The exact plane disparity as a DepthFrame; blank right image: stereo cannot match.
        cam_from_world = invert(f.gt_world_from_cam)
        u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
        n_w = np.array([np.cos(np.radians(25.0 + 90.0)), 0, np.sin(np.radians(25.0 + 90.0))])
        n_c = cam_from_world[:3, :3] @ n_w
        d0 = n_c @ (cam_from_world[:3, :3] @ np.array([0.0, 0, 12]) + cam_from_world[:3, 3])
        rays = np.stack([(u - 159.5) / 300, (v - 119.5) / 300, np.ones_like(u)], -1)
        z = d0 / (rays @ n_c)
        disp = (300 * 0.5 / z).astype(np.float32)
        depth = DepthFrame(disp, z.astype(np.float32), np.isfinite(z) & (z > 0))
        g = replace(f, right=np.zeros_like(f.right))
        est = vo.update(g, depth)
        assert np.linalg.norm(est.world_from_cam[:3, 3] - f.gt_world_from_cam[:3, 3]) < 0.05


# ------------------------------------------------------------------ synthetic street


@pytest.fixture(scope="module")
def street():
    synthetic = pytest.importorskip("tsmap.app.datasets.synthetic")
    seq = synthetic.make_synthetic(synthetic.SyntheticConfig(scene="street", frames=20,
                                                             height=188, width=621, seed=3))
    return [seq[i] for i in range(len(seq))], seq.gt_poses()


def test_street_sequence_follows_the_ground_truth(street):
    frames, gt = street
    vo, est, valid = _run(frames)
    assert valid.all()
    assert vo.stats["frames"] == 20 and vo.stats["invalid"] == 0
    assert vo.stats["keyframes"] >= 2 and vo.stats["mean_inliers"] > 50
    assert np.allclose(est[0], np.eye(4))
    assert _ate_rmse(est, gt) < 0.05
    assert _drift_pct(est, gt) < 2.0


def test_blank_frame_is_flagged_and_tracking_recovers(street, caplog):
    frames, gt = street
    blank = 10
    frames = list(frames)
    f = frames[blank]
    frames[blank] = replace(f, left=np.zeros_like(f.left), right=np.zeros_like(f.right))
    with caplog.at_level(logging.WARNING, logger="tsmap.pose.vo"):
        vo, est, valid = _run(frames)
    assert not valid[blank]
    assert valid[:blank].all() and valid[blank + 2:].all()
    assert vo.stats["invalid"] >= 1 and vo.stats["frames"] == 20
    assert any(f"frame {blank}:" in r.getMessage() for r in caplog.records)
    # The invalid frame's pose is the constant-velocity extrapolation: still near the truth.
    assert np.linalg.norm(est[blank, :3, 3] - gt[blank, :3, 3]) < 0.3
    assert np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) < 0.3
    keep = valid
    assert _ate_rmse(est[keep], gt[keep]) < 0.1


def test_implausible_jump_is_rejected():
    motion = make_pose(None, [0.0, 0.0, -0.3])
    frames = _plane_frames(8, motion)
    # Frame 5 repeats frame 2: a 0.9 m jump backwards against a steady 0.3 m/frame prior.
    frames[5] = replace(frames[2], index=5)
    vo = StereoVO(StereoVOConfig(max_prior_deviation_m=0.5))
    out = [vo.update(f) for f in frames]
    assert not out[5].valid
    assert all(e.valid for i, e in enumerate(out) if i != 5)
    assert vo.stats["invalid"] == 1 and vo.stats["reinitialisations"] == 1
    # Prior pose for the rejected frame: where frame 5 truly is.
    assert np.linalg.norm(out[5].world_from_cam[:3, 3] - frames[4].gt_world_from_cam[:3, 3]
                          - [0, 0, 0.3]) < 0.05


def test_config_errors_name_the_field():
    from tsmap.core.errors import ConfigError

    for field, value in (("pnp_method", "magic"), ("min_inliers", 3), ("per_cell", 0),
                         ("max_disparity_px", 0.5)):
        with pytest.raises(ConfigError, match=field) as err:
            StereoVOConfig(**{field: value})
        assert err.value.key == field
    # The check runs on dataclasses.replace too.
    with pytest.raises(ConfigError, match="min_inliers"):
        replace(StereoVOConfig(), min_inliers=3)


# ------------------------------------------------------------------ real KITTI drive


def test_kitti_first_frames_drift():
    if not KITTI_DRIVE.is_dir():
        pytest.skip(f"KITTI raw drive not found at {KITTI_DRIVE}")
    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    seq = KittiRawSequence(KITTI_DRIVE)
    n = 15
    frames = [seq[i] for i in range(n)]
    gt = seq.gt_poses()[:n]
    vo, est, valid = _run(frames)
    assert valid.all()
    length = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    est_length = np.sum(np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1))
    assert abs(est_length / length - 1.0) < 0.02  # metric scale from the stereo baseline
    assert _drift_pct(est, gt) < 2.0
    assert _ate_rmse(est, gt) < 0.15


def test_second_call_for_the_same_frame_keeps_the_pose():
    motion = make_pose(None, [0.0, 0.0, -0.3])
    frames = _plane_frames(4, motion)
    vo = StereoVO()
    for f in frames[:3]:
        first = vo.update(f)
    again = vo.update(frames[2], None)
    assert again is first and vo.stats["frames"] == 3
    assert np.allclose(vo.prior(3)[:3, 3], motion[:3, 3], atol=0.015)


@pytest.mark.slow
def test_kitti_full_drive_matches_velodyne_icp():
    """Over the whole drive the VO must end where Velodyne ICP ends (an independent sensor;
    the OXTS ground truth of this drive is far off both; docs/experiments/map-accuracy.md,
    "The LiDAR reference")."""
    if not (KITTI_DRIVE / "velodyne_points" / "data").is_dir():
        pytest.skip(f"KITTI raw drive with Velodyne scans not found at {KITTI_DRIVE}")
    import importlib.util

    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    bench = Path(__file__).resolve().parents[2] / "bench" / "vo_kitti.py"
    spec = importlib.util.spec_from_file_location("vo_kitti_bench", bench)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    seq = KittiRawSequence(KITTI_DRIVE)
    frames = [seq[i] for i in range(len(seq))]
    gt = seq.gt_poses()
    vo, est, valid = _run(frames)
    assert valid.all()
    scans = sorted(int(p.stem) for p in (KITTI_DRIVE / "velodyne_points" / "data").glob("*.bin"))
    scans = [i for i in scans if i < len(frames)]
    lidar = mod.lidar_icp_trajectory(KITTI_DRIVE, gt, scans)
    length = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    end_err = np.linalg.norm(est[scans[-1], :3, 3] - lidar[-1, :3, 3])
    assert 100.0 * end_err / length < 0.5
    assert _ate_rmse(est[scans], lidar) < 0.15
    assert _ate_rmse(est, gt) < 0.5


def test_snapshot_restored_from_a_file_continues_bitwise(street, tmp_path):
    """A resumed run's VO, restored from the arrays a run folder stores, matches the VO that
    never stopped: same poses to the last bit, same statistics."""
    frames, _ = street
    whole = StereoVO()
    ref = [whole.update(f, None).world_from_cam for f in frames]
    first = StereoVO()
    for f in frames[:9]:
        first.update(f, None)
    np.savez(tmp_path / "vo.npz", **first.snapshot())
    with np.load(tmp_path / "vo.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    resumed = StereoVO()
    resumed.restore(arrays)
    # The last frame handed over again (as a resumed pipeline's warm-up does) keeps its pose.
    np.testing.assert_array_equal(resumed.update(frames[8], None).world_from_cam, ref[8])
    rest = [resumed.update(f, None).world_from_cam for f in frames[9:]]
    np.testing.assert_array_equal(np.stack(rest), np.stack(ref[9:]))
    assert resumed.stats["keyframes"] == whole.stats["keyframes"]
    assert resumed.stats["frames"] == whole.stats["frames"]
