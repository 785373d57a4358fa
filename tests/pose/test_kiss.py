"""KISS-ICP odometry and VO+KISS on exact synthetic depth; range rule; failure handling."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert, make_pose, relative_pose
from tsmap.core.types import DepthFrame, StereoCalib
from tsmap.pose.metrics import trajectory_metrics

pytest.importorskip("kiss_icp")

from tsmap.pose.combined import VoKissConfig, VoKissOdometry  # noqa: E402
from tsmap.pose.kiss import KissIcpConfig, KissIcpOdometry, stereo_max_depth  # noqa: E402

KITTI_DRIVE = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti_raw"
               / "2011_09_26" / "2011_09_26_drive_0009_sync")

# Exact depth has no matching noise; 0.2 px puts the range at ~39 m for this camera.
EXACT = dict(disparity_sigma_px=0.2)


def test_stereo_max_depth_rule():
    kitti = StereoCalib(fx=721.5377, fy=721.5377, cx=609.6, cy=172.9, baseline_m=0.5327,
                        width=1242, height=375)
    z = stereo_max_depth(kitti, 0.5, 1.0)
    assert z == pytest.approx(27.72, abs=0.01)
    assert stereo_max_depth(kitti, 0.5, 2.0) == pytest.approx(39.21, abs=0.01)
    # At that depth the stereo noise sigma_z = z^2 sigma_d / (fx b) is the bound.
    assert z * z * 0.5 / (kitti.fx * kitti.baseline_m) == pytest.approx(1.0)
    with pytest.raises(ConfigError):
        stereo_max_depth(kitti, 0.0, 1.0)


def _run(source, run, guesses=None):
    out = []
    for i, (f, d) in enumerate(zip(run.frames, run.depths, strict=True)):
        if guesses is None:
            out.append(source.update(f, d))
        else:
            out.append(source.update(f, d, initial_guess=guesses[i]))
    return out


def test_kiss_recovers_synthetic_street(street_run):
    odo = KissIcpOdometry(KissIcpConfig(**EXACT))
    est = _run(odo, street_run)
    assert all(e.valid for e in est) and all(e.source == "kiss" for e in est)
    np.testing.assert_array_equal(est[0].world_from_cam, np.eye(4))
    m = trajectory_metrics(np.array([e.world_from_cam for e in est]), street_run.poses)
    assert m["path_length_m"] > 25
    assert m["ate"]["rmse"] < 0.15
    assert m["drift"]["percent"] < 1.5
    assert m["rpe"]["rotation_deg"]["rmse"] < 0.5
    assert odo.max_depth_m == pytest.approx(38.8, abs=0.2)
    # The prior is the last estimated motion as cur_from_prev.
    np.testing.assert_allclose(
        odo.prior(len(est)), relative_pose(est[-1].world_from_cam, est[-2].world_from_cam),
        atol=1e-9)


def test_kiss_starts_from_the_given_guess(street_run):
    # Frame 1 moves ~1.1 m along the street, where the clouds slide: without a guess (and
    # without the forward bootstrap) ICP starts at rest and stays there; from the true pose
    # it stays at the truth.
    f, d, P = street_run.frames, street_run.depths, street_run.poses
    assert np.linalg.norm(P[1][:3, 3]) > 1.0
    results = {}
    for name, guess in (("none", None), ("truth", P[1])):
        odo = KissIcpOdometry(KissIcpConfig(**EXACT, bootstrap_forward_m=()))
        odo.update(f[0], d[0])
        e = odo.update(f[1], d[1], initial_guess=guess)
        results[name] = np.linalg.norm(e.world_from_cam[:3, 3] - P[1][:3, 3])
    assert results["truth"] < 0.1
    assert results["none"] > 0.5


def test_kiss_bootstrap_finds_the_first_motion(street_run):
    f, d, P = street_run.frames, street_run.depths, street_run.poses
    odo = KissIcpOdometry(KissIcpConfig(**EXACT))
    odo.update(f[0], d[0])
    e = odo.update(f[1], d[1])
    assert np.linalg.norm(e.world_from_cam[:3, 3] - P[1][:3, 3]) < 0.1
    assert 0 < odo.stats["bootstrap_inliers"] <= 1


def test_kiss_rejects_a_jump_and_keeps_the_guess(street_run):
    odo = KissIcpOdometry(KissIcpConfig(**EXACT, max_deviation_m=0.05))
    f, d = street_run.frames, street_run.depths
    odo.update(f[0], d[0])
    wrong = street_run.poses[1] @ make_pose(translation=[0.0, 0.0, 0.6])  # ICP moves it back
    e = odo.update(f[1], d[1], initial_guess=wrong)
    assert not e.valid
    np.testing.assert_array_equal(e.world_from_cam, wrong)
    assert odo.stats["diverged"] == 1 and odo.stats["invalid"] == 1


def test_kiss_too_few_points_is_invalid(street_run):
    odo = KissIcpOdometry(KissIcpConfig(**EXACT))
    f, d = street_run.frames[0], street_run.depths[0]
    odo.update(f, d)
    empty = DepthFrame(disparity=np.zeros_like(d.disparity), depth_m=np.zeros_like(d.depth_m),
                       valid=np.zeros_like(d.valid))
    e = odo.update(street_run.frames[1], empty)
    assert not e.valid and odo.stats["too_few_points"] == 1
    with pytest.raises(ValueError):
        odo.update(f, None)
    odo.reset()
    assert odo.stats["frames"] == 0
    np.testing.assert_array_equal(odo.update(f, d).world_from_cam, np.eye(4))


def test_kiss_range_and_stride_limit_points(street_run):
    f, d = street_run.frames[0], street_run.depths[0]
    near = KissIcpOdometry(KissIcpConfig(max_depth_m=10.0, stride=1)).points(f, d)
    assert near[:, 2].max() <= 10.0 and near[:, 2].min() >= 1.0
    strided = KissIcpOdometry(KissIcpConfig(max_depth_m=10.0, stride=2)).points(f, d)
    assert len(strided) < 0.3 * len(near)


def test_vo_kiss_on_synthetic_street(street_run):
    pytest.importorskip("cv2")
    src = VoKissOdometry(VoKissConfig(), kiss_config=KissIcpConfig(**EXACT))
    n = 15
    est = []
    for f, d in zip(street_run.frames[:n], street_run.depths[:n], strict=True):
        before = src.update(f, None)
        after = src.update(f, d)
        # The refinement starts from VO and stays within the jump bounds.
        rel = invert(before.world_from_cam) @ after.world_from_cam
        assert np.linalg.norm(rel[:3, 3]) <= 0.5 + 1e-9
        assert math.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1))) <= 3.0
        est.append(after)
    assert src.stats["icp_used"] >= n - 1
    m = trajectory_metrics(np.array([e.world_from_cam for e in est]), street_run.poses[:n])
    assert m["ate"]["rmse"] < 0.2 and m["drift"]["percent"] < 2.0


@pytest.mark.slow
def test_kiss_and_vo_kiss_on_kitti_sgbm():
    """The real drive (51 frames, ~55 m, OXTS truth) on SGBM depth; see bench/kiss_kitti.py.
    Measured: KISS drift 2.7 %, ATE 0.23 m; VO+KISS drift 2.4 %, ATE 0.10 m."""
    if not KITTI_DRIVE.is_dir():
        pytest.skip(f"KITTI drive not found at {KITTI_DRIVE}")
    pytest.importorskip("cv2")
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.depth.sgbm import SgbmEstimator

    seq = KittiRawSequence(KITTI_DRIVE)
    frames = [seq[i] for i in range(len(seq))]
    sgbm = SgbmEstimator()
    depths = [sgbm(f) for f in frames]
    gt = np.asarray(seq.gt_poses())
    results = {}
    for name, src in (("kiss", KissIcpOdometry()), ("vo+kiss", VoKissOdometry())):
        est = []
        for f, d in zip(frames, depths, strict=True):
            if src.before_depth:
                src.update(f, None)
            est.append(src.update(f, d))
        assert all(e.valid for e in est)
        results[name] = trajectory_metrics(np.array([e.world_from_cam for e in est]), gt)
    assert results["kiss"]["drift"]["percent"] < 4.0
    assert results["kiss"]["ate"]["rmse"] < 0.4
    assert results["vo+kiss"]["drift"]["percent"] < 3.5
    assert results["vo+kiss"]["ate"]["rmse"] < 0.2
