"""KISS-ICP on stereo depth: range rule, surfel map, registration on exact synthetic depth,
the disparity offset, failure handling, and the VO+KISS fusion and its decisions."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert, make_pose, relative_pose
from tsmap.core.types import DepthFrame, StereoCalib, StereoFrame
from tsmap.pose.base import update_with_depth
from tsmap.pose.metrics import trajectory_metrics

pytest.importorskip("kiss_icp")

from tsmap.pose.combined import VoKissConfig, VoKissOdometry  # noqa: E402
from tsmap.pose.kiss import (  # noqa: E402
    KissIcpConfig,
    KissIcpOdometry,
    StereoSurfelMap,
    disparity_edges,
    stereo_max_depth,
)

KITTI_DRIVE = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti_raw"
               / "2011_09_26" / "2011_09_26_drive_0009_sync")

# Exact depth has no matching noise; 0.12 px puts the range at ~39 m for this camera
# (480 px wide: fx * b = 150 px m).
EXACT = dict(disparity_sigma_px=0.12)

KITTI_CALIB = StereoCalib(fx=721.5377, fy=721.5377, cx=609.6, cy=172.9, baseline_m=0.5327,
                          width=1242, height=375)


def test_stereo_max_depth_rule():
    z = stereo_max_depth(KITTI_CALIB, 0.5, 1.0)
    assert z == pytest.approx(27.72, abs=0.01)
    assert stereo_max_depth(KITTI_CALIB, 0.5, 2.0) == pytest.approx(39.21, abs=0.01)
    # The defaults (0.3 px, 1.2 m) keep the same 39 m window on KITTI.
    c = KissIcpConfig()
    assert stereo_max_depth(KITTI_CALIB, c.disparity_sigma_px, c.max_depth_sigma_m) == \
        pytest.approx(39.21, abs=0.01)
    # At that depth the stereo noise sigma_z = z^2 sigma_d / (fx b) is the bound.
    assert z * z * 0.5 / (KITTI_CALIB.fx * KITTI_CALIB.baseline_m) == pytest.approx(1.0)
    with pytest.raises(ConfigError):
        stereo_max_depth(KITTI_CALIB, 0.0, 1.0)


@pytest.mark.parametrize("field, value", [("stride", 0), ("grids", 0),
                                          ("disparity_sigma_px", 0.0), ("voxel_size_m", -1.0),
                                          ("min_surfel_frames", 0),
                                          ("disparity_offset_edge_px", 0.0),
                                          ("disparity_offset_edge_margin_px", -1),
                                          ("disparity_offset_min_px", 4.0)])
def test_kiss_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field) as err:
        KissIcpConfig(**{field: value})
    assert err.value.key == field
    # dataclasses.replace builds the config again, so the check runs there too.
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(KissIcpConfig(), **{field: value})


@pytest.mark.parametrize("field, value", [("gate_sigmas", 0.0), ("vo_sigma_deg", -1.0),
                                          ("vo_reference_inliers", 0)])
def test_vo_kiss_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field) as err:
        VoKissConfig(**{field: value})
    assert err.value.key == field


def _plane_points(rng, n, z, sigma):
    """Points of the frontal plane at depth ``z`` over x, y in [0, 0.4), noisy along z
    (clipped to 3 sigma, so they stay in the voxel)."""
    xy = rng.uniform(0.0, 0.4, size=(n, 2))
    return np.column_stack([xy, z + np.clip(rng.normal(0.0, sigma, n), -3 * sigma, 3 * sigma)])


def _noise6(n, sigma):
    """Noise covariances (upper triangles) of points noisy along z only."""
    out = np.zeros((n, 6))
    out[:, 2] = sigma ** 2
    return out


def test_surfel_map_weighs_precise_views_and_counts_frames():
    rng = np.random.default_rng(0)
    grid = StereoSurfelMap(0.5)
    # The voxel [2.0, 2.5) m seen from far (sigma 5 cm, biased +10 cm) and from near (1 cm).
    far = _plane_points(rng, 200, 2.3, 0.05)
    near = _plane_points(rng, 200, 2.2, 0.01)
    grid.add(far, np.full(200, 0.05 ** -2), _noise6(200, 0.05))
    grid.add(near, np.full(200, 0.01 ** -2), _noise6(200, 0.01))
    assert len(grid) == 1 and grid.frames[0] == 2 and grid.count[0] == 400
    s = grid.surfels(min_points=3, min_frames=2, max_planarity=0.3)
    assert len(s) == 1
    # The information-weighted mean follows the near view, not the plain mean (2.25 m).
    assert s.mean[0, 2] == pytest.approx(2.2, abs=0.006)
    assert abs(s.normal[0, 2]) == pytest.approx(1.0, abs=1e-3)
    # Thickness along the normal: that of the near view, not the 5 cm + 10 cm of the far one.
    assert 0 < s.variance[0] < 0.03 ** 2
    # Not yet seen in three frames: not used.
    assert len(grid.surfels(min_points=3, min_frames=3, max_planarity=0.3)) == 0
    # Far voxels go, near ones stay.
    grid.add(np.array([[50.0, 0.0, 0.0]]), np.ones(1), _noise6(1, 0.1))
    assert len(grid) == 2
    grid.remove_far(np.zeros(3), 10.0)
    assert len(grid) == 1


def test_surfel_map_needs_a_flat_voxel():
    rng = np.random.default_rng(1)
    grid = StereoSurfelMap(0.5)
    blob = rng.uniform(0.0, 0.45, size=(300, 3))  # fills the voxel: no plane
    grid.add(blob, np.ones(300), _noise6(300, 0.01))
    assert len(grid.surfels(min_points=3, min_frames=1, max_planarity=0.3)) == 0


def test_surfel_map_follows_the_disparity_offset():
    rng = np.random.default_rng(2)
    grid = StereoSurfelMap(0.5)
    pts = _plane_points(rng, 300, 2.2, 0.01)
    grad = np.tile([0.0, 0.0, -0.3], (300, 1))  # every point 0.3 m nearer per px of offset
    grid.add(pts, np.ones(300), _noise6(300, 0.01), grad)
    before = grid.surfels(min_points=3, min_frames=1, max_planarity=0.3)
    np.testing.assert_allclose(before.mean_grad, [[0.0, 0.0, -0.3]], atol=1e-12)
    grid.shift(0.5)
    after = grid.surfels(min_points=3, min_frames=1, max_planarity=0.3)
    # The surfel moves by its derivative times the change; its shape stays.
    np.testing.assert_allclose(after.mean - before.mean, [[0.0, 0.0, -0.15]], atol=1e-9)
    np.testing.assert_allclose(after.variance, before.variance, rtol=1e-6)
    np.testing.assert_allclose(np.abs(after.normal), np.abs(before.normal), atol=1e-9)


def test_disparity_edges_by_hand():
    pytest.importorskip("cv2")
    # A 10 px step between columns 19 and 20 on a road-like ramp of 0.3 px per row (which
    # spans 0.6 px in a 3 x 3 neighbourhood: no edge), and a hole that is no edge either.
    rows = np.arange(30, dtype=np.float32)[:, None]
    d = np.where(np.arange(40)[None, :] < 20, 20.0, 30.0) + 0.3 * rows
    valid = np.ones(d.shape, dtype=bool)
    valid[5:8, 5:8] = False
    edge = disparity_edges(d, valid, 1.0, 0)
    assert np.flatnonzero(edge.any(axis=0)).tolist() == [19, 20]
    grown = disparity_edges(d, valid, 1.0, 3)
    assert np.flatnonzero(grown.any(axis=0)).tolist() == list(range(16, 24))
    assert not disparity_edges(d, valid, 11.0, 3).any()


def test_kiss_offset_points_leave_the_edges_out(street_run):
    pytest.importorskip("cv2")
    f, d = street_run.frames[0], street_run.depths[0]
    cfg = KissIcpConfig(max_depth_m=1e6, min_depth_m=0.01, stride=1)
    every = KissIcpOdometry(cfg).points(f, d)
    away = KissIcpOdometry(cfg).points(f, d, away_from_edges=True)
    keep = d.valid & (d.depth_m > 0) & ~disparity_edges(d.disparity, d.valid, 1.0, 3)
    assert len(away) == int(keep.sum()) < len(every)
    off = KissIcpConfig(max_depth_m=1e6, min_depth_m=0.01, stride=1,
                        disparity_offset_edge_px=None)
    assert len(KissIcpOdometry(off).points(f, d, away_from_edges=True)) == len(every)


def test_robust_mean_ignores_the_odd_pair():
    from tsmap.pose.kiss import robust_mean

    assert robust_mean([0.5, 0.52, 0.48, 3.0], 0.15) == pytest.approx(0.5, abs=0.01)
    assert robust_mean([0.2], 0.15) == 0.2


@pytest.fixture(scope="module")
def kitti_size_street():
    """18 frames (~19 m) of the static synthetic street at KITTI's size (fx b = 384 px m)."""
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic

    seq = make_synthetic(SyntheticConfig(scene="street", frames=18, dynamic=False))
    return [seq[i] for i in range(len(seq))], np.asarray(seq.gt_poses())


def _short(frame, offset_px):
    """The frame's exact depth from disparities ``offset_px`` short (KITTI raw's fault)."""
    from tsmap.core.geometry import disparity_to_depth

    d = frame.gt_disparity.astype(np.float64)
    disp = np.where(d > 0, d - offset_px, 0.0).astype(np.float32)
    z = disparity_to_depth(disp, frame.calib.fx, frame.calib.baseline_m)
    return DepthFrame(disp, z, z > 0)


@pytest.mark.parametrize("offset", [0.0, 0.4])
def test_pair_fit_finds_the_offset_wherever_the_estimate_stood(kitti_size_street, offset):
    """Two exact views 6 frames (6.7 m) apart: the fit of motion and offset together finds
    the offset the disparities lack, from an estimate of 0 or of 0.8 px (measured: 0.006 /
    0.016 px for 0, 0.403 / 0.406 px for 0.4)."""
    frames, poses = kitti_size_street
    truth = invert(poses[0]) @ poses[6]
    for start in (0.0, 0.8):
        odo = KissIcpOdometry(KissIcpConfig(disparity_offset_px=start, **EXACT))
        odo.update(frames[0], _short(frames[0], offset))
        pts = odo.points(frames[6], _short(frames[6], offset))
        found, information, fitted = odo.estimate_offset(pts, truth)
        assert found == pytest.approx(offset, abs=0.04), start
        assert information > 1000
        assert np.linalg.norm(fitted[:3, 3] - truth[:3, 3]) < 0.05


def test_registration_bias_is_nil_on_exact_depth_and_sees_a_wrong_offset(kitti_size_street):
    """bench/kiss_kitti.py --bias: a map built at the exact poses and each frame registered
    from its own. Exact depth: every frame stays put (measured on 7 frames: -0.001 deg,
    +0.7 mm lateral, -2.4 mm forward). Disparities 0.4 px short, registered as they are:
    every depth is too long, the more so the farther, and each frame comes out ahead of where
    it was (measured: +53 mm)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from kiss_kitti import registration_bias

    frames, poses = kitti_size_street
    frames, poses = frames[:8], poses[:8]
    spec = "kiss[disparity_sigma_px=0.12]"
    exact = registration_bias(spec, frames, [_short(f, 0.0) for f in frames], poses, parts=1)
    (part,) = exact["parts"]
    assert part["frames"] == [1, 7]
    assert abs(part["yaw_deg_mean"]) < 0.01
    assert abs(part["lateral_mm_mean"]) < 3 and abs(part["forward_mm_mean"]) < 5
    short = registration_bias(spec, frames, [_short(f, 0.4) for f in frames], poses, parts=1)
    assert short["parts"][0]["forward_mm_mean"] > 25
    with pytest.raises(SystemExit, match="expected a kiss source"):
        registration_bias("vo", frames, [], poses)


def test_kiss_estimates_the_offset_and_registers_again_with_it(kitti_size_street):
    """Disparities 0.5 px short throughout: the estimate finds it once two first views have
    pairs (frame 16), the frames before are registered again, and the drift stays near that
    of exact depth (measured 0.19 %, 0.06 % exact; estimate 0.515 px); without the estimate
    the path is 3.5 % too long. On exact depth the estimate stays below what is applied.
    The frames registered again are handed back with their new poses (by frame index), which
    lie nearer the truth than those given out first (measured: 0.03 m at worst, against
    0.60 m)."""
    frames, poses = kitti_size_street
    runs, pending, revised, given = {}, {}, {}, {}
    for offset, estimate in ((0.5, True), (0.5, False), (0.0, True)):
        odo = KissIcpOdometry(KissIcpConfig(estimate_disparity_offset=estimate, **EXACT))
        assert odo.offset_pending == estimate
        est, pending[offset, estimate], got = [], [], {}
        for f in frames:
            est.append(odo.update(f, _short(f, offset)))
            pending[offset, estimate].append(odo.offset_pending)
            for index, pose in odo.take_revised_poses().items():
                assert index < f.index  # earlier frames only
                got[index] = pose
        assert odo.take_revised_poses() == {}
        revised[offset, estimate] = got
        assert all(e.valid for e in est)
        given[offset, estimate] = np.array([e.world_from_cam for e in est])
        drift = trajectory_metrics(given[offset, estimate], poses)["drift"]["percent"]
        runs[offset, estimate] = (odo, drift)
    odo, drift = runs[0.5, True]
    assert odo.disparity_offset_px == pytest.approx(0.5, abs=0.05)
    again = sorted(revised[0.5, True])
    assert len(again) >= 10 and again == list(range(len(again)))
    first = np.linalg.norm(given[0.5, True][again, :3, 3] - poses[again, :3, 3], axis=1)
    better = np.linalg.norm(np.array([revised[0.5, True][i][:3, 3] for i in again])
                            - poses[again, :3, 3], axis=1)
    assert better.max() < 0.5 * first.max()
    assert revised[0.5, False] == {} and revised[0.0, True] == {}
    assert odo.stats["replayed_frames"] >= odo.config.disparity_offset_min_gap
    assert drift < 0.4 and runs[0.5, False][1] > 2.5
    exact, drift = runs[0.0, True]
    assert abs(exact.offset_estimate) < 0.05 and exact.disparity_offset_px == 0.0
    assert "replayed_frames" not in exact.stats and drift < 0.3
    # The pipeline holds depth back while the estimate may still arrive: until it is applied,
    # or (never applied) for as long as the first frames are held for registering again.
    applied = pending[0.5, True].index(False)
    assert 10 <= applied < len(frames) and not any(pending[0.5, True][applied:])
    assert not any(pending[0.5, False]) and all(pending[0.0, True])


def test_kiss_registers_again_with_what_the_applied_offset_brings_in(kitti_size_street):
    """When the offset is applied, the first frames are registered again with the very points
    a source given that offset from the start registers, the far ones the old offset put
    beyond the range window included; and their voxels keep their derivative by the offset,
    so that they follow it when it moves on."""
    frames, _ = kitti_size_street
    odo = KissIcpOdometry(KissIcpConfig(**EXACT))
    replayed = []
    register = odo.register

    def recording(points_cam, *args, **kwargs):
        if odo._first.replaying:
            replayed.append((np.array(points_cam), odo.disparity_offset_px))
        return register(points_cam, *args, **kwargs)

    odo.register = recording
    for f in frames:
        odo.update(f, _short(f, 0.5))
        if replayed:
            break
    assert replayed, "the offset was never applied"
    points, offset = replayed[0]
    given = KissIcpOdometry(KissIcpConfig(disparity_offset_px=offset,
                                          estimate_disparity_offset=False, **EXACT))
    expected = given.points(frames[0], _short(frames[0], 0.5))
    inside = points[points[:, 2] <= given.max_depth_m]
    # Same pixels in the same order; the source's depth is float32, the rescaled float64.
    assert len(inside) == len(expected)
    np.testing.assert_allclose(inside, expected, rtol=1e-5)
    # The test means something only if the old offset's window cut points the new one has.
    at_old = KissIcpOdometry(KissIcpConfig(estimate_disparity_offset=False, **EXACT))
    assert len(expected) > len(at_old.points(frames[0], _short(frames[0], 0.5))) + 50
    for grid in odo.local_map.grids:
        assert np.all(np.linalg.norm(grid.mg, axis=1) > 0)


def test_kiss_continues_with_an_offset_it_had_applied(kitti_size_street):
    """A resumed run's re-started source registers with the offset the run had reached from
    its first frame (no 16 frames without it, nothing to register again)."""
    frames, poses = kitti_size_street
    odo = KissIcpOdometry(KissIcpConfig(**EXACT))
    odo.continue_with_offset(0.5)
    given = KissIcpOdometry(KissIcpConfig(disparity_offset_px=0.5,
                                          estimate_disparity_offset=False, **EXACT))
    np.testing.assert_array_equal(odo.points(frames[0], _short(frames[0], 0.5)),
                                  given.points(frames[0], _short(frames[0], 0.5)))
    est = [odo.update(f, _short(f, 0.5)) for f in frames]
    drift = trajectory_metrics(np.array([e.world_from_cam for e in est]),
                               poses)["drift"]["percent"]
    assert drift < 0.3 and "replayed_frames" not in odo.stats
    assert odo.disparity_offset_px == pytest.approx(0.5, abs=0.05)
    # A source told to keep a fixed offset keeps it.
    fixed = KissIcpOdometry(KissIcpConfig(estimate_disparity_offset=False, **EXACT))
    fixed.continue_with_offset(0.5)
    assert fixed.disparity_offset_px == 0.0


def test_vo_kiss_takes_vo_offset_and_estimates_none():
    assert not VoKissOdometry().kiss.config.estimate_disparity_offset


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
    # Measured: drift 0.35 %, ATE 0.021 m, per-frame rotation 0.06 deg over 32 m.
    assert m["path_length_m"] > 25
    assert m["ate"]["rmse"] < 0.06
    assert m["drift"]["percent"] < 1.0
    assert m["rpe"]["rotation_deg"]["rmse"] < 0.15
    assert odo.max_depth_m == pytest.approx(38.8, abs=0.2)
    assert odo.voxel_size_m == pytest.approx(0.388, abs=0.002)
    # The prior is the last estimated motion as cur_from_prev.
    np.testing.assert_allclose(
        odo.prior(len(est)), relative_pose(est[-1].world_from_cam, est[-2].world_from_cam),
        atol=1e-9)


def test_kiss_starts_from_the_given_guess(street_run):
    # Frame 1 moves ~1.1 m along the street, where the clouds slide: without a guess (and
    # without the forward bootstrap) ICP starts at rest and stays near it; from the true pose
    # it stays at the truth.
    f, d, P = street_run.frames, street_run.depths, street_run.poses
    assert np.linalg.norm(P[1][:3, 3]) > 1.0
    results = {}
    for name, guess in (("none", None), ("truth", P[1])):
        odo = KissIcpOdometry(KissIcpConfig(**EXACT, bootstrap_forward_m=()))
        odo.update(f[0], d[0])
        e = odo.update(f[1], d[1], initial_guess=guess)
        results[name] = np.linalg.norm(e.world_from_cam[:3, 3] - P[1][:3, 3])
    assert results["truth"] < 0.15  # measured 0.09 m
    assert results["none"] > 0.5


def test_kiss_rotation_prior_alone_holds_the_rotation(street_run):
    # A prior on the rotation only (the information vo+kiss gives when it weighs VO's
    # rotation): the rotation is held at the guess, the position is left to the data. Without
    # a prior ICP turns a 0.5 deg wrong guess back to the truth.
    from tsmap.core.geometry import rotation_angle, rotation_from_axis_angle

    f, d, P = street_run.frames, street_run.depths, street_run.poses
    wrong = P[2] @ make_pose(rotation_from_axis_angle([0.0, math.radians(0.5), 0.0]))
    held = np.diag([0.0] * 3 + [math.radians(1e-3) ** -2] * 3)
    turned, moved = {}, {}
    for name, prior in (("free", None), ("held", held)):
        odo = KissIcpOdometry(KissIcpConfig(**EXACT))
        odo.update(f[0], d[0])
        odo.update(f[1], d[1], initial_guess=P[1])
        pts = odo.points(f[2], d[2])
        shifted = wrong @ make_pose(translation=[0.2, 0.0, 0.0])  # 0.2 m to the right
        reg = odo.align(pts, shifted, prior_information=prior)
        assert odo.check(reg, shifted)
        turned[name] = math.degrees(rotation_angle(invert(shifted) @ reg.world_from_cam))
        moved[name] = np.linalg.norm(reg.world_from_cam[:3, 3] - shifted[:3, 3])
    assert turned["free"] > 0.3
    assert turned["held"] < 0.01
    assert moved["held"] > 0.1  # the position still follows the data


def test_kiss_bootstrap_finds_the_first_motion(street_run):
    f, d, P = street_run.frames, street_run.depths, street_run.poses
    odo = KissIcpOdometry(KissIcpConfig(**EXACT))
    odo.update(f[0], d[0])
    e = odo.update(f[1], d[1])
    assert np.linalg.norm(e.world_from_cam[:3, 3] - P[1][:3, 3]) < 0.15  # measured 0.09 m
    reg = odo.last_registration
    assert reg is not None and reg.inliers > 0.3 * reg.points  # measured 0.50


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


def test_kiss_range_stride_and_disparity_offset(street_run):
    f, d = street_run.frames[0], street_run.depths[0]
    near = KissIcpOdometry(KissIcpConfig(max_depth_m=10.0, stride=1)).points(f, d)
    assert near[:, 2].max() <= 10.0 and near[:, 2].min() >= 1.0
    strided = KissIcpOdometry(KissIcpConfig(max_depth_m=10.0, stride=2)).points(f, d)
    assert len(strided) < 0.3 * len(near)
    # The offset is added to the disparity: z = fx b / (d + offset) at every pixel.
    shifted = KissIcpOdometry(KissIcpConfig(max_depth_m=1e6, min_depth_m=0.01, stride=7,
                                            disparity_offset_px=0.5)).points(f, d)
    plain = KissIcpOdometry(KissIcpConfig(max_depth_m=1e6, min_depth_m=0.01,
                                          stride=7)).points(f, d)
    assert len(shifted) == len(plain)
    fb = f.calib.fx * f.calib.baseline_m
    np.testing.assert_allclose(shifted[:, 2], fb / (fb / plain[:, 2] + 0.5), rtol=1e-5)
    # Depth the pipeline already corrected is registered as it is, never shifted twice.
    from tsmap.core.geometry import with_disparity_offset

    corrected = with_disparity_offset(d, 0.5, f.calib.fx, f.calib.baseline_m)
    again = KissIcpOdometry(KissIcpConfig(max_depth_m=1e6, min_depth_m=0.01, stride=7,
                                          disparity_offset_px=0.5)).points(f, corrected)
    np.testing.assert_allclose(again, shifted, rtol=1e-5)


def test_kiss_skips_the_columns_matched_over_part_of_the_range(street_run):
    import dataclasses

    f, d = street_run.frames[0], street_run.depths[0]
    cfg = KissIcpConfig(max_depth_m=1e6, min_depth_m=0.01, stride=1)
    cut = dataclasses.replace(d, partial_search_columns=100)
    every = KissIcpOdometry(cfg).points(f, d)
    some = KissIcpOdometry(cfg).points(f, cut)
    # Exactly the valid pixels of columns >= 100 remain, whichever they are.
    assert len(some) == int((d.valid & (d.depth_m > 0))[:, 100:].sum()) < len(every)
    u = f.calib.fx * some[:, 0] / some[:, 2] + f.calib.cx
    assert u.min() >= 100 - 0.5

def _noisy(run, sigma_px: float, seed: int = 0) -> list[DepthFrame]:
    """Exact disparity plus Gaussian noise, as a stereo matcher's depth would be."""
    rng = np.random.default_rng(seed)
    out = []
    for f in run.frames:
        d = f.gt_disparity.astype(np.float64)
        noisy = np.where(d > 0, d + rng.normal(0.0, sigma_px, d.shape), 0.0)
        z = np.where(noisy > 0.5, f.calib.fx * f.calib.baseline_m / np.maximum(noisy, 1e-6), 0)
        out.append(DepthFrame(noisy.astype(np.float32), z.astype(np.float32), z > 0))
    return out


def test_vo_kiss_fuses_on_the_synthetic_street(street_run):
    pytest.importorskip("cv2")
    from tsmap.pose.stereo_vo import StereoVO

    vo = StereoVO()
    vo_est = [vo.update(f, None).world_from_cam for f in street_run.frames]
    src = VoKissOdometry(VoKissConfig(), kiss_config=KissIcpConfig(**EXACT))
    est, winners = [], []
    for f, d in zip(street_run.frames, street_run.depths, strict=True):
        before = src.update(f, None)
        after = src.update(f, d)
        # The correction starts from VO and stays within the jump bounds.
        rel = invert(before.world_from_cam) @ after.world_from_cam
        assert np.linalg.norm(rel[:3, 3]) <= 0.5 + 1e-9
        # VO's rotation is kept (vo_sigma_deg None).
        assert math.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1))) < 1e-3
        est.append(after.world_from_cam)
        winners.append(src.frame_label(after))
    assert winners[0] == "vo" and winners[1:].count("fused") >= len(winners) - 3
    assert src.stats["winner_fused"] == winners.count("fused")
    m = trajectory_metrics(np.array(est), street_run.poses)
    m_vo = trajectory_metrics(np.array(vo_est), street_run.poses)
    # Measured: both 1.57 % at this low resolution; never worse than VO by more than noise.
    assert m["drift"]["percent"] <= m_vo["drift"]["percent"] + 0.05
    assert m["ate"]["rmse"] <= m_vo["ate"]["rmse"] + 0.01


def test_vo_kiss_lets_kiss_carry_frames_vo_loses(street_run):
    pytest.importorskip("cv2")
    src = VoKissOdometry(VoKissConfig(), kiss_config=KissIcpConfig(**EXACT))
    frames, depths, P = street_run.frames, street_run.depths, street_run.poses
    blind = set(range(6, 9))  # blank images: no corners to track, the depth is intact
    out, winners = [], []
    for i, (f, d) in enumerate(zip(frames[:12], depths[:12], strict=True)):
        if i in blind:
            grey = np.full_like(f.left, 128)
            f = StereoFrame(index=f.index, timestamp_s=f.timestamp_s, left=grey, right=grey,
                            calib=f.calib)
        src.update(f, None)
        out.append(src.update(f, d))
        winners.append(src.frame_label(out[-1]))
    assert [winners[i] for i in sorted(blind)] == ["kiss"] * len(blind)
    assert all(e.valid for e in out)
    err = [np.linalg.norm(e.world_from_cam[:3, 3] - p[:3, 3])
           for e, p in zip(out, P, strict=False)]
    # The trajectory stays on the street through and after the gap (measured: 0.30 m).
    assert max(err) < 0.5
    assert src.stats["winner_kiss"] == len(blind) and src.stats["vo_invalid"] >= len(blind)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kiss_first_motion_on_very_noisy_depth(street_run, seed):
    """0.2 px of disparity noise (0.52 px on KITTI): every forward start of the first
    registration fits the road and the walls about as well as the start at rest, and the
    rest start had the most inliers overall, so the camera stayed put
    (docs/experiments/kiss-icp-on-stereo.md). Judged by the surfaces facing the camera,
    measured 2.9 / 2.6 / 4.5 % drift, under the bound of 8 %."""
    depths = _noisy(street_run, 0.2, seed=seed)
    odo = KissIcpOdometry(KissIcpConfig(disparity_sigma_px=0.2))
    est = [odo.update(f, d).world_from_cam for f, d in zip(street_run.frames, depths,
                                                           strict=True)]
    first = np.linalg.norm(est[1][:3, 3] - est[0][:3, 3])
    true_first = np.linalg.norm(street_run.poses[1][:3, 3] - street_run.poses[0][:3, 3])
    assert abs(first - true_first) < 0.3 * true_first
    assert trajectory_metrics(np.array(est), street_run.poses)["drift"]["percent"] < 8.0


@pytest.mark.slow
def test_kiss_and_vo_kiss_on_kitti_sgbm():
    """The real drive (51 frames, ~55 m, OXTS truth) on SGBM depth; bench/kiss_kitti.py
    compares the sources against the Velodyne chain. OXTS's first heading is off by about a
    degree, so most of the drift measured against it here is the ground truth's: the bounds
    hold kiss, with the disparity offset it estimates, well under what it drifts without one,
    and vo+kiss to VO (docs/experiments/kiss-icp-on-stereo.md has the figures)."""
    if not KITTI_DRIVE.is_dir():
        pytest.skip(f"KITTI drive not found at {KITTI_DRIVE}")
    pytest.importorskip("cv2")
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.pose.stereo_vo import StereoVO

    seq = KittiRawSequence(KITTI_DRIVE)
    frames = [seq[i] for i in range(len(seq))]
    sgbm = SgbmEstimator()
    depths = [sgbm(f) for f in frames]
    gt = np.asarray(seq.gt_poses())
    results = {}
    for name, src in (("kiss", KissIcpOdometry()), ("vo+kiss", VoKissOdometry()),
                      ("vo", StereoVO())):
        est = [update_with_depth(src, f, d) for f, d in zip(frames, depths, strict=True)]
        assert all(e.valid for e in est)
        results[name] = trajectory_metrics(np.array([e.world_from_cam for e in est]), gt)
    assert results["kiss"]["drift"]["percent"] < 3.0
    assert results["kiss"]["ate"]["rmse"] < 0.6
    assert (results["vo+kiss"]["drift"]["percent"]
            <= results["vo"]["drift"]["percent"] + 0.1)
