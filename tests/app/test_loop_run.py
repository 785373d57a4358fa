"""Loop closure in ``tsmap run``: when it is on, what a run without a loop keeps exactly as
before, what a correction moves (records, map, files), and a resume that continues the
closer. Loops found on real revisits: tests/pose/test_places.py, the graph:
tests/pose/test_pose_graph.py, the map rebuilt: tests/fusion/test_reintegrate.py."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from tsmap.app.cli import main
from tsmap.app.pipeline import MappingRun
from tsmap.core.geometry import invert

FRAMES = 12


@pytest.fixture(scope="module")
def street(tmp_path_factory) -> Path:
    from tsmap.app.synth import synth_command

    return synth_command(out=tmp_path_factory.mktemp("street"), frames=FRAMES, scene="street",
                         size="128x384", seed=7)


def _args(drive: Path, out: Path, *more: str) -> list[str]:
    cfg = out.parent / f"{out.name}.yaml"
    cfg.write_text("pipeline:\n  checkpoint_every: 5\n")
    return ["run", str(drive), "--config", str(cfg), "--depth", "gt", "--voxel", "0.2",
            "--out", str(out), *more]


def _poses(path: Path) -> np.ndarray:
    rows = np.loadtxt(path).reshape(-1, 3, 4)
    return np.concatenate([rows, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(rows), 1, 1))], 1)


def _points(run: Path) -> np.ndarray:
    from tsmap.fusion.export import read_ply

    return np.asarray(read_ply(run / "cloud.ply").points, np.float64)


def _sorted_rows(a) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return a[np.lexsort(a.T[::-1])]


def _force_loop(monkeypatch, at_keyframe: int, world_shift: np.ndarray) -> None:
    """Keyframe ``at_keyframe`` "recognises" keyframe 0 (the first frame, at the origin),
    claiming it stands ``world_shift`` away from where its odometry puts it."""
    from tsmap.pose.loop import places

    real = places.PlaceRecognizer.detect

    def detect(self, kf):
        decision = real(self, kf)
        if kf.id != at_keyframe:
            return decision
        claimed = np.eye(4)
        claimed[:3, 3] = world_shift
        match = places.LoopMatch(query_id=kf.id, match_id=0, query_frame=kf.frame_index,
                                 match_frame=0, match_from_query=claimed @ kf.world_from_cam,
                                 inliers=99)
        return places.LoopDecision(accepted=match, rejected=[])

    monkeypatch.setattr(places.PlaceRecognizer, "detect", detect)


def test_loop_mode_follows_the_pose_source(street, tmp_path, capsys):
    """auto: on for odometry (keeps the frames, writes both trajectories and loop.json), off
    for ground-truth poses; --loop on with a pose source that does not drift is one line,
    exit 2, nothing written."""
    on = tmp_path / "on"
    assert main(_args(street, on, "--frames", "4")) == 0
    assert (on / "map_frames").is_dir() and (on / "loop.json").is_file()
    assert (on / "poses_odometry_kitti.txt").is_file()
    assert "loop" in json.loads((on / "metrics.json").read_text())
    gt = tmp_path / "gt"
    assert main(_args(street, gt, "--frames", "4", "--pose", "gt")) == 0
    assert not (gt / "map_frames").exists() and not (gt / "loop.json").exists()
    assert not (gt / "poses_odometry_kitti.txt").exists()
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert main(_args(street, bad, "--pose", "gt", "--loop", "on")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--loop on" in err[0] and "'gt'" in err[0]
    assert not bad.exists()
    assert main(_args(street, bad, "--loop", "sometimes")) == 2
    assert "--loop 'sometimes'" in capsys.readouterr().err


def test_a_run_without_a_loop_is_the_run_without_loop_closure(street, tmp_path):
    """No loop found: the same poses to the byte, the same map (as sets: the grid lists its
    blocks in an order of its own from run to run); only the frame store, the odometry
    trajectory (equal to the poses) and loop.json are added."""
    on, off = tmp_path / "on", tmp_path / "off"
    assert main(_args(street, on)) == 0
    assert main(_args(street, off, "--loop", "off")) == 0
    loop = json.loads((on / "loop.json").read_text())
    assert loop["loops_accepted"] == 0 and loop["keyframes"] >= 4
    assert (on / "poses_kitti.txt").read_bytes() == (off / "poses_kitti.txt").read_bytes()
    assert ((on / "poses_odometry_kitti.txt").read_bytes()
            == (on / "poses_kitti.txt").read_bytes())
    from tsmap.fusion.export import read_ply

    for name in ("cloud.ply", "mesh.ply"):
        x, y = read_ply(on / name), read_ply(off / name)
        if name == "mesh.ply":
            assert len(x.triangles) == len(y.triangles)
            x, y = x.vertices, y.vertices
        else:
            x, y = np.hstack([x.points, x.colors]), np.hstack([y.points, y.colors])
        assert np.array_equal(_sorted_rows(x), _sorted_rows(y)), name
    assert not (off / "map_frames").exists() and not (off / "loop.json").exists()


def test_a_correction_moves_the_trajectory_and_rebuilds_the_map(street, tmp_path,
                                                                monkeypatch):
    """A loop accepted at keyframe 4 that puts it 0.3 m off its odometry: the graph bends the
    trajectory (the odometry one is kept beside it), the map is rebuilt at the corrected
    poses (the same map a run fed those poses fuses), and loop.json says so."""
    shift = np.array([0.3, 0.0, 0.0])
    _force_loop(monkeypatch, at_keyframe=4, world_shift=shift)
    run = tmp_path / "loop"
    assert main(_args(street, run)) == 0
    monkeypatch.undo()
    loop = json.loads((run / "loop.json").read_text())
    assert loop["loops_accepted"] == 1
    (fix,) = loop["corrections"]
    # Moved less than loop.rebuild_shift_m: rebuilt once, before the export.
    assert fix["map_frames"] == 0 and fix["max_shift_m"] > 0.05
    assert loop["final_rebuild"]["frames"] == FRAMES
    odo, cor = _poses(run / "poses_odometry_kitti.txt"), _poses(run / "poses_kitti.txt")
    at = loop["loops"][0]["frame"]
    moved = np.linalg.norm(cor[:, :3, 3] - odo[:, :3, 3], axis=1)
    assert moved[0] < 1e-9  # the first keyframe is the graph's anchor
    # The loop's keyframe moves most of the way to where the loop puts it (the odometry
    # edges pull back), frames after it by the same correction.
    toward = (cor[at, :3, 3] - odo[at, :3, 3]) @ (shift / np.linalg.norm(shift))
    assert 0.5 * 0.3 < toward <= 0.3 + 1e-6, toward
    after = cor[at:] @ invert(odo[at:])
    assert np.allclose(after, after[0], atol=1e-9)
    # The rebuilt map is the map of the corrected poses: a run fed them (as a pose file,
    # without loop closure) fuses the same points but for the store's 1 mm depth steps.
    fed = tmp_path / "fed"
    assert main(_args(street, fed, "--pose", f"file:{run / 'poses_kitti.txt'}")) == 0
    from tsmap.fusion.evaluate import nearest_distance

    a, b = _points(run), _points(fed)
    assert abs(len(a) - len(b)) <= 0.01 * len(b)
    d = nearest_distance(a, b)
    assert np.quantile(d, 0.99) < 0.01, np.quantile(d, 0.99)  # 1 cm at 0.2 m voxels
    # The map moved with the trajectory: the odometry's map is not that one.
    odo_run = tmp_path / "odo"
    assert main(_args(street, odo_run, "--loop", "off")) == 0
    assert np.quantile(nearest_distance(a, _points(odo_run)), 0.99) > 0.05
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["loop"]["loops_accepted"] == 1
    assert "trajectory_odometry" in metrics and "Loop closure" in (run / "report.md").read_text()
    # The map before correction, fused again from the frame store at the odometry, scores
    # as the run without loop closure (whose poses are that odometry) but for the store's
    # 1 mm depth steps; no scratch folder is left behind.
    before = metrics["map_odometry"]["accuracy_mean_m"]
    off = json.loads((odo_run / "metrics.json").read_text())["map"]["accuracy_mean_m"]
    assert abs(before - off) < 1e-3, (before, off)
    assert abs(before - metrics["map"]["accuracy_mean_m"]) > 5e-3
    assert not list(run.glob(".odometry-map-*"))


def test_a_resumed_run_continues_the_closer(street, tmp_path, monkeypatch):
    """Ctrl-C after 7 frames (after the checkpoint at 5), then --resume: the closer's
    keyframes and the poses are those of the run that was not interrupted."""
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(_args(street, whole)) == 0
    real = MappingRun.step
    calls = []

    def step(self, *args, **kwargs):
        rec = real(self, *args, **kwargs)
        calls.append(args[0])
        if len(calls) == 7:
            os.kill(os.getpid(), signal.SIGINT)
        return rec

    monkeypatch.setattr(MappingRun, "step", step)
    assert main(_args(street, cut)) == 130
    monkeypatch.undo()
    assert main(["run", "--resume", str(cut)]) == 0
    a, b = (json.loads((r / "loop.json").read_text()) for r in (whole, cut))
    assert a["keyframes"] == b["keyframes"] and a["loops"] == b["loops"]
    assert np.allclose(_poses(whole / "poses_kitti.txt"), _poses(cut / "poses_kitti.txt"),
                       atol=1e-9)


def test_without_gtsam_auto_turns_loop_closure_off_and_on_refuses(street, tmp_path, capsys,
                                                                   monkeypatch):
    """GTSAM is the optional extra ``loop``: without it ``auto`` maps without loop closure
    and says so, ``--loop on`` is one line naming the extra, exit 2, nothing written."""
    import builtins

    real_import = builtins.__import__

    def no_gtsam(name, *args, **kwargs):
        if name == "gtsam" or name.startswith("gtsam."):
            raise ImportError("No module named 'gtsam'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_gtsam)
    auto = tmp_path / "auto"
    assert main(_args(street, auto, "--frames", "3")) == 0
    err = capsys.readouterr().err
    assert "loop closure off" in err and "tsmap[loop]" in err
    assert not (auto / "loop.json").exists() and not (auto / "map_frames").exists()
    on = tmp_path / "on"
    assert main(_args(street, on, "--frames", "3", "--loop", "on")) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "tsmap[loop]" in lines[0]
    assert not on.exists()
