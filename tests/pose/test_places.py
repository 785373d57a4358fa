"""Place recognition (tsmap.pose.loop.places): PnP verification against the exact relative
pose, rejection of a place that is not a revisit, the consecutive-agreement rule, the
snapshot round trip and the config checks. Small synthetic block and street frames with
exact depth (a few seconds of rendering)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from tsmap.app.datasets.synthetic import make_synthetic
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert, make_pose, rotation_angle, rotation_from_axis_angle
from tsmap.pose.loop.places import PlaceConfig, PlaceRecognizer

H, W = 188, 621  # the size of the loop drives in docs/experiments/loop-closure.md


class Frames:
    """Grey left image, exact depth and pose of a synthetic sequence's frames, cached."""

    def __init__(self, seq):
        self.seq = seq
        self.poses = seq.gt_poses()
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __getitem__(self, i: int):
        if i not in self._cache:
            r = self.seq.render(i)
            self._cache[i] = (cv2.cvtColor(r.left, cv2.COLOR_RGB2GRAY), r.depth.copy())
        return self._cache[i]


@pytest.fixture(scope="module")
def block():
    """Two laps of the block: frame lap + i is frame i's pose seen again (new sensor noise)."""
    seq = make_synthetic(scene="block", laps=2, height=H, width=W, seed=5)
    return Frames(seq), seq._world.lap_frames


@pytest.fixture(scope="module")
def street():
    return Frames(make_synthetic(scene="street", frames=40, height=H, width=W, seed=3))


def recognizer(frames, **overrides) -> PlaceRecognizer:
    cal = frames.seq.calib
    return PlaceRecognizer(PlaceConfig(**overrides), cal.K, cal.baseline_m)


def describe(pr, frames, kf_id, i, pose=None):
    gray, depth = frames[i]
    return pr.describe(kf_id, i, gray, depth, frames.poses[i] if pose is None else pose)


def pose_error(estimate, truth) -> tuple[float, float]:
    e = invert(truth) @ estimate
    return float(np.linalg.norm(e[:3, 3])), float(np.degrees(rotation_angle(e)))


def test_describe_keeps_keypoints_with_their_depth(block):
    frames, _ = block
    pr = recognizer(frames)
    kf = describe(pr, frames, 0, 0)
    n = len(kf.keypoints)
    assert 500 <= n <= pr.config.features  # 850-ish ORB corners at 188x621
    assert kf.descriptors.shape == (n, 32) and kf.descriptors.dtype == np.uint8
    has = np.isfinite(kf.points_cam[:, 0])
    assert 0.2 * n < has.sum() < n  # the sky and far facades have no point within 30 m
    assert (kf.points_cam[has, 2] <= pr.config.max_depth_m).all()
    # each 3D point projects back onto its keypoint (nearest-pixel depth: within 0.5 px)
    p = kf.points_cam[has].astype(np.float64)
    uv = (frames.seq.calib.K @ (p / p[:, 2:]).T).T[:, :2]
    assert np.abs(uv - kf.keypoints[has]).max() < 1e-3
    with pytest.raises(ValueError, match="depth_m"):
        pr.describe(1, 1, frames[1][0], frames[1][1][:-1], np.eye(4))


@pytest.mark.parametrize("match,query_offset,bound_m,bound_deg", [
    # same pose one lap later: measured 0.006 m / 0.025 deg
    (0, 0, 0.03, 0.1),
    # 1 m and 2 m apart one lap later: measured 0.10-0.18 m / 0.26-0.46 deg (ORB corners
    # sit ~1 px from the exact projection at this size); bound 2x the worst
    (2, 1, 0.35, 1.0),
    (0, 2, 0.35, 1.0)])
def test_verification_recovers_the_relative_pose(block, match, query_offset, bound_m,
                                                 bound_deg):
    frames, lap = block
    pr = recognizer(frames)
    m = describe(pr, frames, 0, match)
    q = describe(pr, frames, 1, lap + query_offset)
    r = pr.verify(q, m)
    assert not isinstance(r, dict), r
    assert r.inliers >= pr.config.min_inliers and r.inliers <= r.matches
    truth = invert(frames.poses[match]) @ frames.poses[lap + query_offset]
    dt, dr = pose_error(r.match_from_query, truth)
    assert dt < bound_m and dr < bound_deg, (dt, dr)
    info = r.information
    assert info.shape == (6, 6) and np.allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0


def test_information_is_the_reprojection_jacobian_in_the_graph_convention():
    """J^T J / sigma^2 with J the derivative of the inliers' pixels under match_from_query @
    Exp(d), d = [rotation vector, translation] (the pose graph's right perturbation), against
    central differences."""
    from scipy.spatial.transform import Rotation

    K = np.array([[360.0, 0.0, 300.0], [0.0, 360.0, 90.0], [0.0, 0.0, 1.0]])
    pr = PlaceRecognizer(PlaceConfig(information_sigma_px=2.0, information_floor_m=0.0,
                                     information_floor_deg=0.0), K, 0.5)
    M = make_pose(Rotation.from_rotvec([0.05, 0.3, -0.02]).as_matrix(), [1.0, 0.2, 3.0])
    X_match = np.random.default_rng(1).uniform([-5, -2, 4], [5, 2, 20], (6, 3))

    def pixels(match_from_query):
        q = invert(match_from_query)
        p = X_match @ q[:3, :3].T + q[:3, 3]
        return ((p @ K.T)[:, :2] / p[:, 2:]).ravel()

    def right(d):
        T = make_pose(Rotation.from_rotvec(d[:3]).as_matrix(), d[3:])
        return M @ T

    h = 1e-6
    J = np.stack([(pixels(right(h * e)) - pixels(right(-h * e))) / (2 * h)
                  for e in np.eye(6)], axis=1)
    q = invert(M)
    info = pr._information(X_match @ q[:3, :3].T + q[:3, 3])
    np.testing.assert_allclose(info, J.T @ J / 2.0 ** 2, rtol=1e-6,
                               atol=1e-6 * np.abs(info).max())
    # the floors add their noise to the covariance
    floored = PlaceRecognizer(PlaceConfig(information_sigma_px=2.0, information_floor_m=0.1,
                                          information_floor_deg=0.3), K, 0.5)
    cov = np.linalg.inv(floored._information(X_match @ q[:3, :3].T + q[:3, 3]))
    floor = np.diag([np.radians(0.3) ** 2] * 3 + [0.1 ** 2] * 3)
    np.testing.assert_allclose(cov - floor, np.linalg.inv(J.T @ J / 2.0 ** 2), rtol=1e-5,
                               atol=1e-9)


def test_a_place_that_is_not_a_revisit_is_rejected(street, block):
    pr = recognizer(street)
    # 27 m further down the same (repetitive, procedural) street, and the block's start
    # against the street's: no pose explains enough matches
    a = describe(pr, street, 0, 0)
    for q in (describe(pr, street, 1, 30), describe(pr, block[0], 1, 0)):
        r = pr.verify(q, a)
        assert isinstance(r, dict), (r.inliers, r.matches)
        assert r["test"] in ("matches", "pnp", "inliers")
        assert r["inliers"] < pr.config.min_inliers


def revisit_run(block, odometry_shift=None, **overrides):
    """Lap-one keyframes at frames 0, 2, ..., 10, then queries one lap later at frames
    1, 3, 5, ... with a drifted odometry (3 m and 4 degrees of yaw off the truth); the
    ``odometry_shift`` {query number: 4x4} moves one query's odometry pose further."""
    frames, lap = block
    cfg = dict(recent_keyframes=3, min_path_m=0.0, min_path_ratio=0.0, vocabulary_keyframes=4)
    cfg.update(overrides)
    pr = recognizer(frames, **cfg)
    for k, i in enumerate(range(0, 12, 2)):
        assert pr.detect(describe(pr, frames, k, i)).accepted is None
    drift = make_pose(rotation_from_axis_angle([0.0, np.radians(4.0), 0.0]), [3.0, 0.0, 1.0])
    decisions = []
    for n, i in enumerate(range(lap + 1, lap + 10, 2)):
        pose = drift @ frames.poses[i]
        if odometry_shift and n in odometry_shift:
            pose = pose @ odometry_shift[n]
        decisions.append(pr.detect(describe(pr, frames, 6 + n, i, pose)))
    return pr, decisions


def test_a_loop_is_accepted_after_consecutive_agreeing_matches(block):
    frames, lap = block
    pr, decisions = revisit_run(block, consecutive=3, min_loop_gap=1)
    # the first two queries verify but wait for the chain
    for d in decisions[:2]:
        assert d.accepted is None and d.verified
        assert {r["test"] for r in d.rejected} >= {"consecutive"}
    d = decisions[2]
    assert d.accepted is not None and d.accepted.chain >= 3
    m = d.accepted
    truth = invert(frames.poses[m.match_frame]) @ frames.poses[m.query_frame]
    dt, dr = pose_error(m.match_from_query, truth)
    assert dt < 0.35 and dr < 1.0, (dt, dr)  # the bound of the 1-2 m verification above
    assert abs(m.match_frame - (m.query_frame - lap)) <= 4
    assert pr.stats["accepted"] == sum(d.accepted is not None for d in decisions)
    assert pr.stats["rejected"]["consecutive"] >= 2
    # indexed keyframes keep only what verification reads: keypoints with a 3D point
    assert all(np.isfinite(k.points_cam).all() and len(k.descriptors) == len(k.points_cam)
               for k in pr.keyframes)


def test_an_inconsistent_odometry_breaks_the_chain(block):
    # the second query's odometry 1.5 m off to the side: its matches disagree with the first
    # query's (cycle error ~1.5 m > consistency_m), so the chain starts again there
    shift = {1: make_pose(translation=[1.5, 0.0, 0.0])}
    pr, decisions = revisit_run(block, odometry_shift=shift, consecutive=3, min_loop_gap=1)
    assert "consistency" in {r["test"] for r in decisions[1].rejected}
    assert decisions[1].accepted is None
    # the third query disagrees with the second as well (the shift is the second's): the
    # chain starts again at the third, and the third, fourth and fifth agree
    assert "consistency" in {r["test"] for r in decisions[2].rejected}
    assert all(d.accepted is None for d in decisions[:4])
    assert decisions[4].accepted is not None
    assert pr.stats["rejected"]["consistency"] >= 1


def test_spacing_between_accepted_loops(block):
    pr, decisions = revisit_run(block, consecutive=2, min_loop_gap=3)
    accepted = [k for k, d in enumerate(decisions) if d.accepted is not None]
    assert accepted and np.diff(accepted).min(initial=3) >= 3
    assert pr.stats["rejected"]["spacing"] >= 1


def test_snapshot_round_trip(block):
    frames, lap = block
    pr, _ = revisit_run(block, consecutive=3, min_loop_gap=1)
    arrays = pr.snapshot()
    assert all(isinstance(v, np.ndarray) for v in arrays.values())
    back = recognizer(frames, **{k: getattr(pr.config, k) for k in (
        "recent_keyframes", "min_path_m", "min_path_ratio", "vocabulary_keyframes",
        "consecutive", "min_loop_gap")})
    back.restore({k: v.copy() for k, v in arrays.items()})
    again = back.snapshot()
    assert arrays.keys() == again.keys()
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], again[k], err_msg=k)
    # both continue the same way: the next query gets the same decision
    i = lap + 11
    pose = invert(frames.poses[0]) @ frames.poses[i]  # any odometry; the same for both
    a = pr.detect(describe(pr, frames, len(pr.keyframes), i, pose))
    b = back.detect(describe(back, frames, len(back.keyframes), i, pose))
    assert [(m.match_id, m.inliers, m.chain) for m in a.verified] == [
        (m.match_id, m.inliers, m.chain) for m in b.verified]
    assert a.rejected == b.rejected
    assert (a.accepted is None) == (b.accepted is None)


def test_detect_wants_ids_in_order(block):
    frames, _ = block
    pr = recognizer(frames)
    with pytest.raises(ValueError, match="keyframe id 3"):
        pr.detect(describe(pr, frames, 3, 0))


@pytest.mark.parametrize("key,value", [
    ("features", 0), ("recent_keyframes", 0), ("min_inliers", 3), ("consecutive", 0),
    ("min_path_m", -1.0), ("min_path_ratio", float("nan")), ("ratio", 1.5),
    ("min_inlier_ratio", 0.0), ("consistency_m", 0.0), ("max_depth_m", -5.0),
    ("vocabulary_words", 1), ("candidates", 2.5), ("match_gap", -1), ("features", True)])
def test_bad_config_values_name_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"^{key}=") as err:
        PlaceConfig(**{key: value})
    assert err.value.key == key
