"""End-to-end runs of the pipeline: outputs, metrics, every pose source, interruption, resume."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tsmap.app.cli import main

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
DRIVE = SHARED / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0009_sync"

SMALL = ["--voxel", "0.2"]


def synth_config(tmp_path: Path, frames: int, height: int = 128, width: int = 384,
                 extra: str = "") -> Path:
    cfg = tmp_path / "synth.yaml"
    cfg.write_text(
        "source:\n  synthetic:\n"
        f"    frames: {frames}\n    height: {height}\n    width: {width}\n    seed: 3\n"
        "pipeline:\n  checkpoint_every: 5\n" + extra)
    return cfg


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def ply_vertex_count(path: Path) -> int:
    header = path.read_bytes()[:2000].split(b"end_header")[0].decode("ascii", "replace")
    for line in header.splitlines():
        if line.startswith("element vertex"):
            return int(line.split()[-1])
    raise AssertionError(f"{path}: no vertex element")


def test_synthetic_gt_depth_gt_pose_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "synthetic", "--config", str(synth_config(tmp_path, 8)), "--pose", "gt",
                 "--depth", "gt", "--out", str(out), "--save-disparity", *SMALL])
    assert code == 0
    for name in ("run.json", "config.yaml", "poses_kitti.txt", "poses_tum.txt", "cloud.ply",
                 "mesh.ply", "tsdf.npz", "timings.csv", "frames.csv", "metrics.json",
                 "report.md", "plot_trajectory.png"):
        assert (out / name).is_file(), name
    assert len(list((out / "disparity").glob("*.png"))) == 8
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "complete" and manifest["frames_done"] == 8
    timings = read_csv(out / "timings.csv")
    assert len(timings) == 8 and {"frame", "depth", "total"} <= set(timings[0])
    assert ply_vertex_count(out / "mesh.ply") > 1000
    metrics = json.loads((out / "metrics.json").read_text())
    # Ground-truth poses and depth: the trajectory is exact and the map accurate.
    assert metrics["trajectory"]["ate_rmse_m"] < 1e-6
    assert metrics["disparity"]["all"]["epe"] < 0.01
    voxel = metrics["map"]["voxel_size_m"]
    assert voxel == pytest.approx(0.2)
    assert metrics["map"]["accuracy_mean_m"] < 0.5 * voxel
    assert metrics["map"]["completeness"] > 0.8
    # The resolved config reloads and reproduces the flags.
    assert "pose:\n  source: gt" in (out / "config.yaml").read_text()
    # tsmap eval recomputes the same numbers from the files alone.
    assert main(["eval", str(out)]) == 0
    again = json.loads((out / "metrics.json").read_text())
    assert again["trajectory"]["ate_rmse_m"] == pytest.approx(metrics["trajectory"]["ate_rmse_m"],
                                                              abs=1e-9)
    assert again["map"]["accuracy_mean_m"] == pytest.approx(metrics["map"]["accuracy_mean_m"])


def test_synthetic_drive_from_disk_scores_its_map_like_the_world_in_memory(tmp_path):
    """``tsmap synth`` then ``tsmap run <drive>``: the map is scored from gt/ on disk (this
    used to end in an AttributeError), as the same world mapped in memory is."""
    data = tmp_path / "data"
    assert main(["synth", str(data), "--frames", "8", "--scene", "street", "--size", "128x384",
                 "--seed", "3"]) == 0
    drive = data / "2011_01_01" / "2011_01_01_drive_0001_sync"
    disk, memory = tmp_path / "disk", tmp_path / "memory"
    assert main(["run", str(drive), "--pose", "gt", "--depth", "gt", "--out", str(disk),
                 *SMALL]) == 0
    assert main(["run", "synthetic", "--config", str(synth_config(tmp_path, 8)), "--pose", "gt",
                 "--depth", "gt", "--out", str(memory), *SMALL]) == 0
    a = json.loads((disk / "metrics.json").read_text())["map"]
    b = json.loads((memory / "metrics.json").read_text())["map"]
    assert a["num_samples"] > 1000
    # Disk differs from memory only by the 1/256 px quantisation of the disparity PNGs.
    assert a["completeness"] == pytest.approx(b["completeness"], abs=0.01)
    assert a["accuracy_mean_m"] == pytest.approx(b["accuracy_mean_m"], abs=0.005)


@pytest.mark.parametrize("pose", ["vo", "kiss", "vo+kiss", "identity"])
def test_synthetic_every_pose_source(tmp_path, pose):
    out = tmp_path / pose.replace("+", "_")
    code = main(["run", "synthetic", "--config", str(synth_config(tmp_path, 6, 188, 621)),
                 "--pose", pose, "--depth", "sgbm", "--out", str(out), *SMALL])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    poses = np.loadtxt(out / "poses_kitti.txt").reshape(-1, 3, 4)
    assert poses.shape[0] == 6
    np.testing.assert_allclose(poses[0], np.eye(4)[:3], atol=1e-9)
    traj = metrics["trajectory"]
    if pose == "identity":
        # Never moving: the endpoint error is the true straight-line distance travelled.
        from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic

        gt = make_synthetic(SyntheticConfig(frames=6, height=188, width=621, seed=3)).gt_poses()
        assert traj["endpoint_drift_m"] == pytest.approx(np.linalg.norm(gt[-1][:3, 3]), rel=1e-6)
    else:
        # Measured (6 frames, ~5 m, SGBM): vo ATE 0.012 m, drift 0.75 %; kiss 0.053 m, 2.04 %;
        # vo+kiss 0.012 m, 0.75 % (VO's pose with ICP's gated correction). kiss's bounds are
        # wider: over five ICP steps it follows small changes of the depth
        # (docs/experiments/kiss-icp-on-stereo.md, "What each stereo setting bought").
        ate_max, drift_max = {"vo": (0.03, 1.5), "kiss": (0.1, 3.0), "vo+kiss": (0.03, 1.5)}[pose]
        assert traj["ate_rmse_m"] < ate_max, traj
        assert traj["endpoint_drift_pct"] < drift_max, traj
    # Which source gave each frame's pose: frames.csv and metrics.json agree.
    column = [r["pose_source"] for r in read_csv(out / "frames.csv")]
    counts = metrics["pose_sources"]["counts"]
    assert metrics["pose_sources"]["per_frame"] == column and sum(counts.values()) == 6
    if pose == "vo+kiss":
        assert set(counts) <= {"vo", "fused", "kiss", "prior"} and counts.get("fused", 0) >= 3
    else:
        assert counts == {pose: 6}


def _ply_rows(path: Path) -> list[bytes]:
    """A binary PLY's vertex records, sorted (the order of the map's blocks may differ)."""
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    count = ply_vertex_count(path)
    size = len(body) // count
    return sorted(body[i * size:(i + 1) * size] for i in range(count))


def test_depth_made_ahead_gives_the_serial_run_to_the_bit(tmp_path):
    runs = {}
    for overlap in ("false", "true"):
        out = tmp_path / f"overlap_{overlap}"
        code = main(["run", "synthetic", "--config", str(synth_config(tmp_path, 12, 188, 621)),
                     "--pose", "vo", "--depth", "sgbm", "--out", str(out), "--save-disparity",
                     "--set", f"pipeline.overlap_depth={overlap}", *SMALL])
        assert code == 0
        runs[overlap] = out
    serial, ahead = runs["false"], runs["true"]
    for name in ("poses_kitti.txt", "poses_odometry_kitti.txt"):
        assert (serial / name).read_bytes() == (ahead / name).read_bytes(), name
    pngs = sorted(p.name for p in (serial / "disparity").glob("*.png"))
    assert len(pngs) == 12
    for name in pngs:
        assert (serial / "disparity" / name).read_bytes() == \
            (ahead / "disparity" / name).read_bytes(), name
    assert _ply_rows(serial / "cloud.ply") == _ply_rows(ahead / "cloud.ply")
    a, b = read_csv(serial / "frames.csv"), read_csv(ahead / "frames.csv")
    assert [r["frame"] for r in a] == [r["frame"] for r in b] == [str(i) for i in range(12)]
    # Made ahead, a frame's wall time is less than its stages' sum (the depth ran beside them);
    # serial, it is at least that sum.
    stages = ("load", "pose", "depth", "adapt", "loop", "fusion", "viewer", "write")
    for name, out in runs.items():
        rows = read_csv(out / "timings.csv")[1:]
        gaps = [float(r["total"]) - sum(float(r[k]) for k in stages) for r in rows]
        if name == "false":
            assert min(gaps) > -0.5, gaps  # the rounding of timings.csv's 0.01 ms
        else:
            assert np.median(gaps) < 0, gaps


def test_file_pose_source_reproduces_the_file(tmp_path):
    first = tmp_path / "a"
    cfg = synth_config(tmp_path, 5)
    assert main(["run", "synthetic", "--config", str(cfg), "--pose", "gt", "--depth", "gt",
                 "--out", str(first), *SMALL]) == 0
    second = tmp_path / "b"
    assert main(["run", "synthetic", "--config", str(cfg), "--pose",
                 f"file:{first / 'poses_kitti.txt'}", "--depth", "gt", "--out", str(second),
                 *SMALL]) == 0
    np.testing.assert_allclose(np.loadtxt(second / "poses_kitti.txt"),
                               np.loadtxt(first / "poses_kitti.txt"), atol=1e-9)


def test_keyframe_fusion_fuses_fewer_frames(tmp_path):
    out = tmp_path / "kf"
    cfg = synth_config(tmp_path, 8, extra="  fuse: keyframes\n  keyframe_translation_m: 2.0\n")
    assert main(["run", "synthetic", "--config", str(cfg), "--pose", "gt", "--depth", "gt",
                 "--out", str(out), *SMALL]) == 0
    fused = [int(r["fused"]) for r in read_csv(out / "frames.csv")]
    assert fused[0] == 1 and 1 < sum(fused) < len(fused)


def test_existing_run_needs_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    cfg = synth_config(tmp_path, 3)
    args = ["run", "synthetic", "--config", str(cfg), "--pose", "gt", "--depth", "gt",
            "--out", str(out), *SMALL]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    assert "previous tsmap run" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0


def test_unreachable_viewer_falls_back_to_save(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "synthetic", "--config", str(synth_config(tmp_path, 3)), "--pose", "gt",
                 "--depth", "gt", "--viewer", "connect", "--viewer-url",
                 "rerun+http://127.0.0.1:9/proxy", "--out", str(out), *SMALL])
    assert code == 0
    assert "falling back to save" in capsys.readouterr().err
    assert (out / "recording.rrd").stat().st_size > 0


def test_unreadable_frame_mid_sequence_is_skipped(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path / "data", n=6)
    bad = sorted((drive / "image_03" / "data").glob("*.png"))[3]
    bad.write_bytes(b"\x89PNG truncated")
    out = tmp_path / "run"
    code = main(["run", str(drive), "--pose", "identity", "--depth", "sgbm", "--out", str(out),
                 "--voxel", "0.5"])
    assert code == 0
    manifest = json.loads((out / "run.json").read_text())
    assert [s["index"] for s in manifest["skipped"]] == [3]
    assert bad.name in manifest["skipped"][0]["reason"]
    assert len(read_csv(out / "frames.csv")) == 5


def _tsmap_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "tsmap.app.cli", *args]


def test_sigint_leaves_valid_files_and_resume_finishes(tmp_path):
    out = tmp_path / "run"
    cfg = synth_config(tmp_path, 40)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_tsmap_cmd("run", "synthetic", "--config", str(cfg), "--pose", "gt",
                                       "--depth", "gt", "--out", str(out), *SMALL),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.time() + 120
        # Interrupt once a few frames are done (the first checkpoint lands at frame 5).
        while time.time() < deadline and not (out / "poses_kitti.txt").is_file():
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = output.decode(errors="replace")
    assert proc.returncode == 130, text
    assert "PARTIAL" in text and "--resume" in text
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "partial"
    done = manifest["frames_done"]
    assert 0 < done < 40
    poses = np.loadtxt(out / "poses_kitti.txt").reshape(-1, 12)
    assert len(poses) == done == len(read_csv(out / "timings.csv"))
    assert ply_vertex_count(out / "mesh.ply") > 0
    with np.load(out / "tsdf.npz") as z:
        assert len(z.files) > 0

    res = subprocess.run(_tsmap_cmd("run", "--resume", str(out)), capture_output=True,
                         text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "complete" and manifest["frames_done"] == 40
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 40
    # Ground-truth poses continue seamlessly across the resume point.
    assert metrics["trajectory"]["ate_rmse_m"] < 1e-6


@pytest.mark.skipif(not DRIVE.is_dir(), reason=f"KITTI drive not found at {DRIVE}")
@pytest.mark.parametrize("pose", ["vo", "kiss", "vo+kiss", "gt", "identity"])
def test_kitti_first_frames_every_pose_source(tmp_path, pose):
    out = tmp_path / pose.replace("+", "_")
    code = main(["run", str(DRIVE), "--frames", "4", "--pose", pose, "--depth", "sgbm",
                 "--out", str(out), "--voxel", "0.2"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 4
    assert "disparity" in metrics  # frame 0 has a Velodyne scan
    assert metrics["disparity"]["all"]["n"] > 10_000
    if pose not in ("identity",):
        # ~1 m per frame on this drive; online poses must agree with OXTS to decimetres.
        assert metrics["trajectory"]["ate_rmse_m"] < 0.2, metrics["trajectory"]
    assert ply_vertex_count(out / "mesh.ply") > 10_000
    # The pair's disparity offset: VO's running estimate corrects the estimated depth once
    # its first bundle adjustment has run (0.10 px after frame 2 on this drive); the sources
    # that do not estimate it, and ground truth, leave the depth alone.
    offsets = [float(r["disparity_offset_px"]) for r in read_csv(out / "frames.csv")]
    assert offsets[0] == 0.0
    if pose in ("vo", "vo+kiss"):
        assert 0.02 < offsets[-1] < 1.0, offsets
        assert metrics["disparity_offset_px"]["per_frame"] == offsets
        assert "disparity offset added" in (out / "report.md").read_text()
    else:
        assert offsets == [0.0] * 4 and "disparity_offset_px" not in metrics


@pytest.mark.skipif(not DRIVE.is_dir(), reason=f"KITTI drive not found at {DRIVE}")
def test_depth_waits_for_the_offset_estimate_before_fusion(tmp_path, monkeypatch):
    """While VO's disparity-offset estimate is still moving, a frame is fused with the
    estimate of ``fuse_delay_frames`` frames later (the last ones with the final one); with a
    fixed offset nothing waits. Every recorded frame ends up in the map either way."""
    from tsmap.fusion.tsdf import TsdfMap

    # Each integration moves the clock on by one second: a frame's fusion stage then tells
    # whose integrations it was charged with (its own only, whenever it ran).
    shift = [0.0]
    clock, integrate = time.perf_counter, TsdfMap.integrate

    def integrate_for_a_second(self, *args, **kwargs):
        result = integrate(self, *args, **kwargs)
        shift[0] += 1.0
        return result

    monkeypatch.setattr(time, "perf_counter", lambda: clock() + shift[0])
    monkeypatch.setattr(TsdfMap, "integrate", integrate_for_a_second)

    def run(name: str, extra: str) -> list[dict]:
        cfg = tmp_path / f"{name}.yaml"
        cfg.write_text("pipeline:\n  checkpoint_every: 100\n" + extra)
        out = tmp_path / name
        assert main(["run", str(DRIVE), "--frames", "8", "--pose", "vo", "--depth", "sgbm",
                     "--config", str(cfg), "--out", str(out), *SMALL]) == 0
        assert TsdfMap.load(out / "tsdf.npz").num_integrated == 8
        # One integration's second in every frame's fusion stage (the rest of it is the real
        # time, well under a second).
        assert [int(float(r["fusion"]) // 1000) for r in read_csv(out / "timings.csv")] == \
            [1] * 8
        return read_csv(out / "frames.csv")

    rows = run("delayed", "  fuse_delay_frames: 3\n")
    own = [r["disparity_offset_px"] for r in rows]
    assert float(own[0]) == 0.0 and float(own[-1]) > 0.02  # the estimate moves
    assert [r["map_offset_px"] for r in rows] == [own[min(i + 3, 7)] for i in range(8)]
    rows = run("at_once", "  fuse_delay_frames: 0\n")
    assert [r["map_offset_px"] for r in rows] == [r["disparity_offset_px"] for r in rows]
    rows = run("fixed", "  fuse_delay_frames: 3\ndepth:\n  disparity_offset_px: 0.3\n")
    assert {r["map_offset_px"] for r in rows} == {r["disparity_offset_px"] for r in rows} == {
        "0.3000"}


def test_fixed_disparity_offset_reaches_depth_files_and_spares_ground_truth(tmp_path):
    import cv2

    cfg = synth_config(tmp_path, 3, extra="depth:\n  disparity_offset_px: 0.25\n")
    runs = {}
    for method in ("sgbm", "gt"):
        out = tmp_path / method
        assert main(["run", "synthetic", "--config", str(cfg), "--pose", "gt", "--depth",
                     method, "--out", str(out), "--save-disparity", *SMALL]) == 0
        runs[method] = out
    plain = tmp_path / "plain"
    assert main(["run", "synthetic", "--config", str(synth_config(tmp_path, 3)), "--pose", "gt",
                 "--depth", "sgbm", "--out", str(plain), "--save-disparity", *SMALL]) == 0

    def disparity(run):
        return cv2.imread(str(run / "disparity" / "000002.png"), cv2.IMREAD_UNCHANGED) / 256.0

    assert {r["disparity_offset_px"] for r in read_csv(runs["sgbm"] / "frames.csv")} == {"0.2500"}
    assert {r["disparity_offset_px"] for r in read_csv(runs["gt"] / "frames.csv")} == {"0.0000"}
    shifted, unshifted = disparity(runs["sgbm"]), disparity(plain)
    both = (shifted > 0) & (unshifted > 0)
    assert both.mean() > 0.5
    np.testing.assert_allclose(shifted[both] - unshifted[both], 0.25, atol=1 / 256 + 1e-6)


def test_disparity_offset_out_of_range_is_a_config_error(tmp_path, capsys):
    cfg = synth_config(tmp_path, 3, extra="depth:\n  disparity_offset_px: 40\n")
    assert main(["run", "synthetic", "--config", str(cfg), "--out", str(tmp_path / "x")]) == 2
    assert "disparity_offset_px" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.skipif(not DRIVE.is_dir(), reason=f"KITTI drive not found at {DRIVE}")
def test_depth_waits_while_the_pose_source_says_its_offset_may_still_arrive(tmp_path,
                                                                           monkeypatch):
    """KISS-ICP applies its offset estimate only once it is sure (two views agree): until
    then every frame's depth waits, then the usual delay holds."""
    from tsmap.app.pipeline import MappingRun
    from tsmap.fusion.tsdf import TsdfMap
    from tsmap.pose.kiss import KissIcpOdometry

    monkeypatch.setattr(KissIcpOdometry, "offset_pending",
                        property(lambda self: self.local_map.frames < 4))
    waiting, real = [], MappingRun.step

    def step(self, *args, **kwargs):
        rec = real(self, *args, **kwargs)
        waiting.append(len(self.fusion))
        return rec

    monkeypatch.setattr(MappingRun, "step", step)
    cfg = tmp_path / "delay.yaml"
    cfg.write_text("pipeline:\n  checkpoint_every: 100\n  fuse_delay_frames: 2\n")
    out = tmp_path / "run"
    assert main(["run", str(DRIVE), "--frames", "8", "--pose", "kiss", "--depth", "sgbm",
                 "--config", str(cfg), "--out", str(out), *SMALL]) == 0
    assert waiting == [1, 2, 3, 2, 2, 2, 2, 2]
    assert TsdfMap.load(out / "tsdf.npz").num_integrated == 8


def test_poses_the_pose_source_revises_reach_the_trajectory_and_the_map(tmp_path,
                                                                        monkeypatch):
    """KISS-ICP registers its first frames again once it applies its offset and hands their
    new poses back (take_revised_poses): the run's trajectory takes them, and so do the
    depths still waiting to be fused; frames not revised keep theirs."""
    from tsmap.core.geometry import make_pose
    from tsmap.fusion.tsdf import TsdfMap
    from tsmap.pose.kiss import KissIcpOdometry

    new = {i: make_pose(translation=[10.0 + i, 0.0, 0.0]) for i in range(3)}
    calls = []

    def take(self):
        calls.append(self.local_map.frames)
        return dict(new) if len(calls) == 4 else {}  # on frame 3: frames 0-2 revised

    fused, integrate = [], TsdfMap.integrate

    def recording(self, depth_m, color, calib, world_from_cam, weight=None, frame_index=None):
        fused.append(np.array(world_from_cam))
        return integrate(self, depth_m, color, calib, world_from_cam, weight=weight,
                         frame_index=frame_index)

    monkeypatch.setattr(KissIcpOdometry, "take_revised_poses", take)
    monkeypatch.setattr(TsdfMap, "integrate", recording)
    out = tmp_path / "run"
    # At this size ICP holds few poses; the test is about where the poses go, not ICP.
    cfg = synth_config(tmp_path, 5, extra="  fuse_invalid_poses: true\n")
    assert main(["run", "synthetic", "--config", str(cfg), "--pose", "kiss", "--depth", "sgbm",
                 "--out", str(out), *SMALL]) == 0
    assert len(calls) == 5
    poses = np.loadtxt(out / "poses_kitti.txt").reshape(-1, 3, 4)
    for i, pose in new.items():
        np.testing.assert_allclose(poses[i], pose[:3], atol=1e-6)
    assert all(abs(p[0, 3]) < 5.0 for p in poses[3:])  # not revised: kiss's own
    # Every depth waits while kiss's estimate may still arrive (the whole run here).
    assert len(fused) == 5
    for i, pose in new.items():
        np.testing.assert_allclose(fused[i], pose, atol=1e-9)


def test_negative_fusion_delay_is_a_config_error(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("pipeline:\n  fuse_delay_frames: -1\n")
    assert main(["run", "synthetic", "--config", str(cfg), "--out", str(tmp_path / "x")]) == 2
    assert "pipeline.fuse_delay_frames=-1" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_long_run_memory_stays_flat(tmp_path):
    """500 frames at low resolution: resident memory after warm-up must not keep growing."""
    out = tmp_path / "long"
    cfg = synth_config(tmp_path, 500, 96, 320,
                       extra="  checkpoint_every: 100\ntsdf:\n  rolling_radius_m: 30.0\n")
    res = subprocess.run(_tsmap_cmd("run", "synthetic", "--config", str(cfg), "--pose", "gt",
                                    "--depth", "gt", "--out", str(out), "--voxel", "0.2"),
                         capture_output=True, text=True, timeout=1500)
    assert res.returncode == 0, res.stderr[-2000:]
    rss = np.array([float(r["rss_mib"]) for r in read_csv(out / "frames.csv")])
    n = len(rss)
    assert n == 500
    warm = rss[n // 5: 2 * n // 5].mean()
    late = rss[4 * n // 5:].mean()
    assert late < warm * 1.15 + 50, (warm, late)
