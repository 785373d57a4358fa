"""The pose graph (tsmap.pose.loop.graph): loops closed, wrong loops rejected, the gauge,
odometry-only graphs, configuration errors, resume, and the frames between keyframes."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
from tsmap.core.errors import ConfigError, TsmapError
from tsmap.core.geometry import invert, make_pose, relative_pose, rotation_from_axis_angle
from tsmap.pose.loop.graph import (
    GTSAM_MISSING,
    GraphConfig,
    PoseGraph,
    _adjoint,
    correct_frames,
    gtsam_available,
    loop_information,
    odometry_information,
)


def square(laps: int = 1, side_m: float = 50.0, step_m: float = 1.0) -> np.ndarray:
    """Camera poses round a square (x right, y down, z forward: the turns are about -y, to
    the left), a node every ``step_m``; the last node of each lap is the start pose."""
    per_side = int(round(side_m / step_m))
    poses, T = [], np.eye(4)
    for _ in range(4 * laps):
        for _ in range(per_side):
            poses.append(T.copy())
            T = T @ make_pose(None, [0.0, 0.0, step_m])
        T = T @ make_pose(rotation_from_axis_angle([0.0, -np.pi / 2, 0.0]))
    poses.append(T.copy())
    return np.stack(poses)


def drifted(truth: np.ndarray, yaw_deg: float = 0.01, scale: float = 0.01) -> np.ndarray:
    """Odometry with a systematic drift, each step turned a little and a little too long (by
    default 1 deg and 1 % per 100 m, about twice the stereo VO's drift on the block)."""
    odo = [truth[0].copy()]
    bias = make_pose(rotation_from_axis_angle([0.0, np.radians(yaw_deg), 0.0]))
    for k in range(1, len(truth)):
        rel = relative_pose(truth[k - 1], truth[k])
        rel[:3, 3] *= 1.0 + scale
        odo.append(odo[-1] @ rel @ bias)
    return np.stack(odo)


def chain(odo: np.ndarray, config: GraphConfig) -> PoseGraph:
    g = PoseGraph(config)
    for k, T in enumerate(odo):
        g.add_node(k, T)
        if k:
            rel = relative_pose(odo[k - 1], T)
            g.add_odometry(k - 1, k, rel, odometry_information(rel, config))
    return g


def positions(result, n: int) -> np.ndarray:
    return np.stack([result.poses[k][:3, 3] for k in range(n)])


def test_square_loop_closed():
    truth = square()
    odo = drifted(truth)
    g = chain(odo, GraphConfig())
    n = len(truth)
    g.add_loop(0, n - 1, np.eye(4))  # the last node is back at the start
    before = np.linalg.norm(odo[:, :3, 3] - truth[:, :3, 3], axis=1).max()
    res = g.optimize()
    p = positions(res, n)
    assert res.loops_kept == [(0, n - 1)]
    assert before > 1.4  # 1.53 m: the drift the loop has to take out (the gap is 1.25 m)
    # The loop closes to its own noise (measured 1.1 mm, bound 3 mm).
    assert np.linalg.norm(p[-1] - p[0]) < 3e-3
    # A single loop spreads a systematic drift along the square: what is left is the
    # drift's shape (max error measured 0.83 m, bound 0.9).
    assert np.linalg.norm(p - truth[:, :3, 3], axis=1).max() < 0.9
    assert res.cost_after < res.cost_before


def two_laps_with_loops(kernel: str = "dcs"):
    truth = square(laps=2, side_m=20.0)
    odo = drifted(truth)
    config = GraphConfig(loop_kernel=kernel)
    g = chain(odo, config)
    lap = (len(truth) - 1) // 2
    true_loops = [(k - lap, k) for k in range(lap, 2 * lap + 1, 5)]
    return truth, odo, g, lap, true_loops


@pytest.mark.parametrize("kernel", ["dcs", "gnc", "cauchy"])
def test_wrong_loop_among_true_ones_is_rejected(kernel):
    truth, odo, g, lap, true_loops = two_laps_with_loops(kernel)
    for i, j in true_loops:
        g.add_loop(i, j, relative_pose(truth[i], truth[j]))
    clean = g.optimize()
    # A repeated facade: a second-lap node matched to the first-lap node 2 m before its
    # true place, claimed to be 1 m before it. The odometry alone cannot tell (it passes
    # the gate); the loops around it can.
    wrong = (true_loops[2][0] - 2, true_loops[2][1])
    g.add_loop(*wrong, make_pose(None, [0.0, 0.0, 1.0]))
    res = g.optimize()
    assert wrong not in res.loops_gated
    assert res.loops_rejected == [wrong]
    assert sorted(res.loops_kept) == sorted(true_loops)
    p, q = positions(res, len(truth)), positions(clean, len(truth))
    # Set aside, it does not pull: the poses are those without it (measured 0, bound 1 mm).
    assert np.abs(p - q).max() < 1e-3


def test_without_a_kernel_the_wrong_loop_takes_a_true_one_with_it():
    # What the kernel is for: by least squares the wrong loop pulls the true loop at the
    # same node out of place, and both are set aside.
    truth, odo, g, lap, true_loops = two_laps_with_loops("none")
    for i, j in true_loops:
        g.add_loop(i, j, relative_pose(truth[i], truth[j]))
    g.optimize()
    wrong = (true_loops[2][0] - 2, true_loops[2][1])
    g.add_loop(*wrong, make_pose(None, [0.0, 0.0, 1.0]))
    res = g.optimize()
    assert sorted(res.loops_rejected) == sorted([wrong, true_loops[2]])


def test_lone_wrong_loop_is_gated():
    truth = square()
    odo = drifted(truth)
    g = chain(odo, GraphConfig())
    # Nodes 30 m of path apart claimed to be the same place, with no other loop to
    # contradict it: the odometry's own uncertainty rejects it.
    g.add_loop(10, 40, np.eye(4))
    res = g.optimize()
    assert res.loops_gated == [(10, 40)]
    assert res.loop_gate[0] > 100 * GraphConfig().gate_chi2  # measured 1.7e4
    np.testing.assert_allclose(positions(res, len(odo)), odo[:, :3, 3], atol=1e-9)


def test_the_gate_does_not_depend_on_how_edges_are_written():
    truth = square()
    odo = drifted(truth)
    claim = make_pose(rotation_from_axis_angle([0.0, 0.02, 0.0]), [0.3, 0.0, 1.0])
    forward = chain(odo, GraphConfig())
    forward.add_loop(10, 40, claim)
    # The same loop and the same odometry, each edge written the other way round, with its
    # covariance turned round too (inv(Z exp(xi)) = inv(Z) exp(-Ad(Z) xi)).
    config = GraphConfig()
    backward = PoseGraph(config)
    for k, T in enumerate(odo):
        backward.add_node(k, T)
        if k:
            Z = relative_pose(odo[k - 1], T)
            A = _adjoint(Z)
            cov = A @ np.linalg.inv(odometry_information(Z, config)) @ A.T
            backward.add_odometry(k, k - 1, invert(Z), np.linalg.inv(cov))
    A = _adjoint(claim)
    loop_cov = A @ np.linalg.inv(loop_information(config)) @ A.T
    backward.add_loop(40, 10, invert(claim), np.linalg.inv(loop_cov))
    a, b = forward.optimize().loop_gate[0], backward.optimize().loop_gate[0]
    assert a > 1000.0  # 1.6e4: 30 m of path claimed to be 1 m
    # First-order propagation either way: 2.5e-6 relative apart (the error's second order;
    # the edges' information not turned round puts them 2.3e-4 apart).
    assert b == pytest.approx(a, rel=1e-5)


def test_first_node_fixed():
    truth = square()
    offset = make_pose(rotation_from_axis_angle([0.1, 0.5, -0.2]), [3.0, -1.0, 7.0])
    odo = offset @ drifted(truth)
    g = chain(odo, GraphConfig())
    g.add_loop(0, len(odo) - 1, np.eye(4))
    res = g.optimize()
    np.testing.assert_array_equal(res.poses[0], odo[0])
    # ... and the loop closes there (measured 1.1 mm, as without the offset; bound 3 mm).
    assert np.linalg.norm(res.poses[len(odo) - 1][:3, 3] - odo[0][:3, 3]) < 3e-3


def test_odometry_only_graph_returns_the_odometry():
    odo = drifted(square())
    res = chain(odo, GraphConfig()).optimize()
    got = np.stack([res.poses[k] for k in range(len(odo))])
    np.testing.assert_allclose(got, odo, atol=1e-9)
    assert res.loops_kept == [] and res.loops_rejected == []


@pytest.mark.parametrize(("key", "value"), [
    ("loop_kernel", "tukey"), ("loop_kernel_chi2", 0.0),
    ("gate_chi2", -1.0), ("reject_chi2", float("nan")), ("odometry_translation_rw", -0.1),
    ("loop_translation_sigma_m", 0.0), ("max_iterations", 0),
])
def test_bad_config_names_the_key(key, value):
    with pytest.raises(ConfigError) as err:
        GraphConfig(**{key: value})
    assert err.value.key == key
    assert str(err.value).startswith(f"{key}=")


def test_no_odometry_noise_at_all_is_refused():
    with pytest.raises(ConfigError) as err:
        GraphConfig(odometry_translation_floor_m=0.0, odometry_translation_rw=0.0)
    assert err.value.key == "odometry_translation_floor_m"


def test_missing_gtsam_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gtsam", None)
    assert not gtsam_available()
    # Refused when the graph is made, not at the first loop in the middle of a run.
    with pytest.raises(TsmapError) as err:
        PoseGraph(GraphConfig())
    assert str(err.value) == GTSAM_MISSING
    assert "pip install 'tsmap[loop]'" in GTSAM_MISSING and "--loop off" in GTSAM_MISSING


def test_odometry_information_grows_like_a_random_walk():
    cfg = GraphConfig()
    # Turning about the direction of travel, so that two halves travel exactly twice as far.
    half = make_pose(rotation_from_axis_angle([0.0, 0.0, np.radians(5.0)]), [0.0, 0.0, 1.0])
    info_half = odometry_information(half, cfg)
    info_whole = odometry_information(half @ half, cfg)
    var_half, var_whole = 1.0 / np.diag(info_half), 1.0 / np.diag(info_whole)
    floors = np.array([np.radians(cfg.odometry_rotation_floor_deg) ** 2] * 3
                      + [cfg.odometry_translation_floor_m ** 2] * 3)
    # Twice the travel and the turn: twice the variance above the floor.
    np.testing.assert_allclose(var_whole - floors, 2.0 * (var_half - floors), rtol=1e-9)
    assert np.all(var_half > floors)


def test_snapshot_restore_round_trip():
    truth, odo, g, lap, true_loops = two_laps_with_loops()
    for i, j in true_loops[:3]:
        g.add_loop(i, j, relative_pose(truth[i], truth[j]))
    g.add_loop(10, 40, np.eye(4))  # gated: its state must survive too
    g.optimize()
    arrays = g.snapshot()
    again = PoseGraph(GraphConfig())
    again.restore({k: v.copy() for k, v in arrays.items()})
    for key, value in again.snapshot().items():
        np.testing.assert_array_equal(value, arrays[key], err_msg=key)
    # Both go on the same way.
    for graph in (g, again):
        for i, j in true_loops[3:]:
            graph.add_loop(i, j, relative_pose(truth[i], truth[j]))
    a, b = g.optimize(), again.optimize()
    assert a.loops_kept == b.loops_kept and a.loops_gated == b.loops_gated == [(10, 40)]
    for k in a.poses:
        np.testing.assert_array_equal(a.poses[k], b.poses[k])


def test_restore_refuses_a_bad_snapshot():
    g = chain(drifted(square()), GraphConfig())
    arrays = g.snapshot()
    with pytest.raises(ValueError, match="edge_information has shape"):
        PoseGraph().restore({**arrays, "edge_information": arrays["edge_information"][:-1]})
    with pytest.raises(ValueError, match="missing node_estimate"):
        PoseGraph().restore({k: v for k, v in arrays.items() if k != "node_estimate"})


def test_nodes_added_after_a_correction_follow_it():
    truth = square()
    odo = drifted(truth)
    n = len(odo) - 10
    g = chain(odo[:n], GraphConfig())
    g.add_loop(0, n - 1, relative_pose(truth[0], truth[n - 1]))
    res = g.optimize()
    g.add_node(n, odo[n])
    moved = res.poses[n - 1] @ invert(odo[n - 1]) @ odo[n]
    np.testing.assert_allclose(g.poses()[n], moved, atol=1e-12)


def test_correct_frames_anchor_and_interpolate():
    truth = square(step_m=0.5)
    odo = drifted(truth)
    kf = np.arange(0, len(odo), 3)
    # A correction that changes along the path: keyframes put on the truth.
    opt = truth[kf]
    anchor = correct_frames(odo, kf, opt, "anchor")
    inter = correct_frames(odo, kf, opt, "interpolate")
    np.testing.assert_allclose(anchor[kf], opt, atol=1e-12)
    np.testing.assert_allclose(inter[kf], opt, atol=1e-12)
    # Anchored frames keep their odometry motion from their keyframe.
    f, k = kf[4] + 2, kf[4]
    np.testing.assert_allclose(relative_pose(anchor[k], anchor[f]),
                               relative_pose(odo[k], odo[f]), atol=1e-12)
    err_a = np.linalg.norm(anchor[:, :3, 3] - truth[:, :3, 3], axis=1).max()
    err_i = np.linalg.norm(inter[:, :3, 3] - truth[:, :3, 3], axis=1).max()
    # Interpolating both neighbours' corrections halves the in-between error here
    # (measured 3.6 mm against 6.9 mm).
    assert err_i < 0.6 * err_a
    with pytest.raises(ValueError, match="keyframe frames must increase"):
        correct_frames(odo, kf[::-1], opt)


def test_loop_without_information_uses_the_config_sigmas():
    truth = square()
    config = dataclasses.replace(GraphConfig(), loop_translation_sigma_m=0.1)
    g = chain(drifted(truth), config)
    g.add_loop(0, len(truth) - 1, np.eye(4))
    info = g.snapshot()["edge_information"][-1]
    np.testing.assert_allclose(np.diag(info)[3:], 1.0 / 0.1 ** 2)
