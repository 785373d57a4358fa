"""Trajectory metrics: Umeyama recovery, agreement with evo, drift and KITTI segments."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from tsmap.core.geometry import make_pose, rotation_from_axis_angle
from tsmap.pose.metrics import (
    endpoint_drift,
    kitti_segment_errors,
    trajectory_metrics,
    umeyama_alignment,
)


def _random_walk(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    out = [T]
    for _ in range(n - 1):
        step = make_pose(rotation_from_axis_angle(rng.normal(scale=0.03, size=3)),
                         [rng.normal(scale=0.1), rng.normal(scale=0.05), 1.0 + rng.normal(0, 0.1)])
        T = T @ step
        out.append(T)
    return np.array(out)


def _noisy(poses: np.ndarray, seed: int = 1, t_sigma=0.05, r_sigma=0.01) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for P in poses:
        noise = make_pose(rotation_from_axis_angle(rng.normal(scale=r_sigma, size=3)),
                          rng.normal(scale=t_sigma, size=3))
        out.append(P @ noise)
    return np.array(out)


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_known_transform(with_scale):
    rng = np.random.default_rng(3)
    src = rng.normal(scale=10.0, size=(50, 3))
    R = rotation_from_axis_angle([0.3, -1.2, 0.5])
    t = np.array([4.0, -2.0, 7.5])
    s = 1.7 if with_scale else 1.0
    dst = s * src @ R.T + t
    R2, t2, s2 = umeyama_alignment(src, dst, with_scale=with_scale)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    assert s2 == pytest.approx(s, abs=1e-12)
    assert np.linalg.det(R2) == pytest.approx(1.0)


def test_umeyama_rejects_reflection():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(20, 3))
    dst = src * np.array([1, 1, -1])  # a mirror image: best proper rotation, not the mirror
    R, _, _ = umeyama_alignment(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ate_rpe_agree_with_evo():
    from evo.core import metrics as em
    from evo.core.trajectory import PosePath3D

    gt = _random_walk(80)
    # A rigid offset + noise: ATE must undo the offset by alignment.
    offset = make_pose(rotation_from_axis_angle([0.1, 0.4, -0.2]), [3.0, -1.0, 2.0])
    est = offset[None] @ _noisy(gt)
    m = trajectory_metrics(est, gt)

    ref = PosePath3D(poses_se3=list(gt))
    e = PosePath3D(poses_se3=list(est))
    e_rigid = copy.deepcopy(e)
    e_rigid.align(ref, correct_scale=False)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, e_rigid))
    assert m["ate"]["rmse"] == pytest.approx(ape.get_statistic(em.StatisticsType.rmse), abs=1e-6)
    assert m["ate"]["mean"] == pytest.approx(ape.get_statistic(em.StatisticsType.mean), abs=1e-6)
    assert m["ate"]["median"] == pytest.approx(ape.get_statistic(em.StatisticsType.median),
                                               abs=1e-6)
    assert m["ate"]["max"] == pytest.approx(ape.get_statistic(em.StatisticsType.max), abs=1e-6)

    e_sim = copy.deepcopy(e)
    e_sim.align(ref, correct_scale=True)
    ape.process_data((ref, e_sim))
    assert m["ate_sim3"]["rmse"] == pytest.approx(ape.get_statistic(em.StatisticsType.rmse),
                                                  abs=1e-6)

    for relation, key in ((em.PoseRelation.translation_part, "translation_m"),
                          (em.PoseRelation.rotation_angle_deg, "rotation_deg")):
        rpe = em.RPE(relation, delta=1, delta_unit=em.Unit.frames, all_pairs=False)
        rpe.process_data((ref, e))
        for stat, name in ((em.StatisticsType.rmse, "rmse"), (em.StatisticsType.mean, "mean"),
                           (em.StatisticsType.median, "median")):
            assert m["rpe"][key][name] == pytest.approx(rpe.get_statistic(stat), abs=1e-6)


def test_perfect_estimate_has_zero_error():
    gt = _random_walk(30)
    m = trajectory_metrics(gt, gt)
    assert m["ate"]["rmse"] < 1e-9 and m["rpe"]["translation_m"]["rmse"] < 1e-9
    assert m["drift"]["percent"] < 1e-9


def test_drift_hand_made():
    # 10 straight 1 m steps along z; the estimate ends 0.3 m left and 0.4 m short.
    gt = np.array([make_pose(translation=[0, 0, i]) for i in range(11)])
    est = gt.copy()
    est[-1, :3, 3] = [-0.3, 0.0, 9.6]
    d = endpoint_drift(est, gt)
    assert d["path_length_m"] == pytest.approx(10.0)
    assert d["endpoint_m"] == pytest.approx(0.5)
    assert d["percent"] == pytest.approx(5.0)
    # Re-anchoring: the same trajectories moved to another world give the same drift.
    W = make_pose(rotation_from_axis_angle([0, 1.0, 0]), [5, 0, 1])
    d2 = endpoint_drift(W[None] @ est, make_pose(translation=[1, 2, 3])[None] @ gt)
    assert d2["percent"] == pytest.approx(5.0)


def test_kitti_segments_on_scaled_straight_line():
    # 1000 m along z, the estimate 2 % too long: translation error 2 %, rotation 0.
    gt = np.array([make_pose(translation=[0, 0, i]) for i in range(1001)])
    est = gt.copy()
    est[:, 2, 3] *= 1.02
    k = kitti_segment_errors(est, gt)
    assert k["translation_pct"] == pytest.approx(2.0, rel=1e-9)
    assert k["rotation_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    assert set(k["per_length"]) == {f"{L}m" for L in range(100, 900, 100)}
    # A constant yaw rate: rotation error per 100 m is the rate.
    est2 = np.array([make_pose(rotation_from_axis_angle([0, np.radians(0.01) * i, 0]),
                               [0, 0, i]) for i in range(1001)])
    k2 = kitti_segment_errors(est2, gt)
    assert k2["rotation_deg_per_100m"] == pytest.approx(1.0, rel=1e-6)


def test_short_sequence_omits_kitti_with_reason_and_is_json():
    gt = _random_walk(20)
    m = trajectory_metrics(_noisy(gt), gt)
    assert m["kitti"]["translation_pct"] is None
    assert "shorter" in m["kitti"]["reason"]
    assert "50m" not in m["rpe_distance"] and "5m" in m["rpe_distance"]
    json.dumps(m, allow_nan=False)


def test_invalid_frames_are_left_out():
    gt = _random_walk(30)
    est = gt.copy()
    est[10] = make_pose(translation=[100, 100, 100])  # a wild pose marked invalid
    valid = np.ones(30, bool)
    valid[10] = False
    m = trajectory_metrics(est, gt, valid)
    assert m["valid_frames"] == 29
    assert m["ate"]["rmse"] < 1e-9 and m["rpe"]["translation_m"]["rmse"] < 1e-9
    assert m["rpe"]["translation_m"]["count"] == 27
    m_all = trajectory_metrics(est, gt)
    assert m_all["ate"]["rmse"] > 1.0
