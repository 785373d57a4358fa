"""Every way ``tsmap run --resume`` continues a run, end to end on synthetic drives written
to disk, each against an uninterrupted run of the same input: a pose source that re-starts
(``kiss``, ``vo+kiss``, ``file:``), the network's temporal state, a hard kill at every point
of a checkpoint, an unusable ``resume_state.npz``, and a run that is already complete.

The measurements behind the bounds: docs/experiments/resume-paths.md.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from tsmap.app.cli import main
from tsmap.app.pipeline import MappingRun

FRAMES = 12
STOP = 7
"""Ctrl-C after this many frames: after the checkpoint at 5, before the one at 10."""


def _drive(tmp_path_factory, name: str, size: str, seed: int, frames: int = FRAMES) -> Path:
    from tsmap.app.synth import synth_command

    return synth_command(out=tmp_path_factory.mktemp(name), frames=frames, scene="street",
                         size=size, seed=seed)


@pytest.fixture(scope="module")
def street(tmp_path_factory) -> Path:
    """188 x 621, about the smallest street on which KISS-ICP holds its track (at 128 x 384
    its uninterrupted ATE is metres); seed 8, a street on which a re-started KISS-ICP that
    started at rest lost it at the resume point."""
    return _drive(tmp_path_factory, "street", "188x621", seed=8)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """128 x 384 for the ``vo`` runs: small and quick, and VO holds the street (ATE 0.13 m)."""
    return _drive(tmp_path_factory, "small", "128x384", seed=7)


def _config(folder: Path, extra: str = "") -> Path:
    cfg = folder / "resume.yaml"
    cfg.write_text("pipeline:\n  checkpoint_every: 5\n" + extra)
    return cfg


def _args(drive: Path, cfg: Path, out: Path, pose: str, depth: str = "sgbm",
          *more: str) -> list[str]:
    return ["run", str(drive), "--config", str(cfg), "--pose", pose, "--depth", depth,
            "--voxel", "0.2", "--out", str(out), *more]


def _ctrl_c_after(monkeypatch, frames: int) -> None:
    """Ctrl-C once ``frames`` frames are processed: the loop finishes that frame, saves the
    run as partial and exits 130."""
    real = MappingRun.step
    calls = []

    def step(self, *args, **kwargs):
        rec = real(self, *args, **kwargs)
        calls.append(args[0])
        if len(calls) == frames:
            os.kill(os.getpid(), signal.SIGINT)
        return rec

    monkeypatch.setattr(MappingRun, "step", step)


def _manifest(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


def _metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def _poses(run: Path) -> np.ndarray:
    rows = np.loadtxt(run / "poses_kitti.txt").reshape(-1, 3, 4)
    return np.concatenate([rows, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(rows), 1, 1))], 1)


def _apart(a: Path, b: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: how far apart the two runs put the camera (m) and its rotation (deg)."""
    pa, pb = _poses(a), _poses(b)
    assert pa.shape == pb.shape
    dpos = np.linalg.norm(pa[:, :3, 3] - pb[:, :3, 3], axis=1)
    # ||Ra - Rb|| = 2 sqrt(2) sin(angle / 2): unlike the trace's arccos, exact near zero.
    chord = np.linalg.norm(pa[:, :3, :3] - pb[:, :3, :3], axis=(1, 2))
    drot = np.degrees(2 * np.arcsin(np.clip(chord / (2 * np.sqrt(2)), 0.0, 1.0)))
    return dpos, drot


def _cloud(run: Path) -> np.ndarray:
    """cloud.ply's points and colours, one row each, sorted: the map as a set (a resumed
    grid, loaded from tsdf.npz, lists its blocks in another order)."""
    from tsmap.fusion.export import read_ply

    cloud = read_ply(run / "cloud.ply")
    rows = np.hstack([cloud.points.astype(np.float64), cloud.colors.astype(np.float64)])
    return rows[np.lexsort(rows.T[::-1])]


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning: ")]


# ------------------------------------------------------------------ re-started pose sources

@pytest.mark.parametrize("pose", ["kiss", "vo+kiss", "file"])
def test_a_restarted_pose_source_continues_the_uninterrupted_run(street, tmp_path, monkeypatch,
                                                                 pose):
    """The sources that keep no resume state re-start on the last saved frame, their output
    mapped onto its saved pose (kiss also from the run's last motion). ``file:`` poses are
    exact but for the saved pose's text round trip; kiss and vo+kiss re-start with an empty
    map (and vo+kiss's VO with no keyframes), so their poses after the resume point are
    those of another estimate, as close as a fresh start on that frame gets."""
    spec = f"file:{street / 'gt' / 'poses_kitti.txt'}" if pose == "file" else pose
    cfg = _config(tmp_path)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(_args(street, cfg, whole, spec)) == 0
    _ctrl_c_after(monkeypatch, STOP)
    assert main(_args(street, cfg, cut, spec)) == 130
    monkeypatch.undo()
    saved = _lines(cut / "poses_kitti.txt")
    assert len(saved) == STOP and _manifest(cut)["status"] == "partial"

    assert main(["run", "--resume", str(cut)]) == 0
    manifest = _manifest(cut)
    assert manifest["status"] == "complete" and manifest["frames_done"] == FRAMES
    assert "re-started on the last saved frame" in manifest["note"]
    # The saved frames stay as they were, and were the uninterrupted run's: up to the stop
    # both computed the same.
    assert _lines(cut / "poses_kitti.txt")[:STOP] == saved == _lines(whole / "poses_kitti.txt")[
        :STOP]
    dpos, drot = _apart(whole, cut)
    a, b = _metrics(whole), _metrics(cut)
    ta, tb, ma, mb = a["trajectory"], b["trajectory"], a["map"], b["map"]
    if pose == "file":
        # The re-started source anchors at the saved pose as poses_kitti.txt holds it (13
        # digits): measured 5e-13 m apart; the map is the same (vertices, accuracy).
        assert dpos.max() < 1e-9 and drot.max() < 1e-9
        assert mb["num_vertices"] == ma["num_vertices"]
        assert mb["accuracy_mean_m"] == pytest.approx(ma["accuracy_mean_m"], abs=1e-9)
        assert mb["completeness"] == pytest.approx(ma["completeness"], abs=1e-9)
        return
    # Measured at this stop: kiss 0.12 m / 0.69 deg, vo+kiss 0.031 m / 0.056 deg (stops 4, 7
    # and 10 on this and a second drive: kiss 0.046-0.29 m, vo+kiss 0.019-0.12 m); a kiss
    # re-started at rest, not from the run's last motion, lost its track here: 2.0 m.
    pos_max, rot_max = {"kiss": (0.3, 1.5), "vo+kiss": (0.1, 0.3)}[pose]
    assert dpos.max() < pos_max and drot.max() < rot_max, (dpos, drot)
    # The trajectory error stays the uninterrupted run's (measured: kiss 0.143 -> 0.103 m,
    # vo+kiss 0.034 -> 0.035 m; the lost track: 0.90 m) ...
    assert tb["ate_rmse_m"] < ta["ate_rmse_m"] + {"kiss": 0.05, "vo+kiss": 0.02}[pose], (ta, tb)
    # ... and so does the map (measured: accuracy kiss -0.008 m, vo+kiss -0.004 m, under a
    # twentieth of the voxel; completeness -0.004 and +0.000; the lost track: +0.15 m, -0.06).
    assert abs(mb["accuracy_mean_m"] - ma["accuracy_mean_m"]) < 0.02, (ma, mb)
    assert abs(mb["completeness"] - ma["completeness"]) < 0.01, (ma, mb)
    if pose == "vo+kiss":
        # The disparity offset is VO's running estimate: the re-started VO goes on from the
        # one the run had reached (measured -0.12 px), not from the configured 0 px.
        with (cut / "frames.csv").open() as fh:
            offsets = [float(r["disparity_offset_px"]) for r in csv.DictReader(fh)]
        assert abs(offsets[STOP - 1]) > 0.05 and offsets[STOP] == offsets[STOP - 1], offsets


# ------------------------------------------------------------------ the network's state

@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return _drive(tmp_path_factory, "tiny", "96x320", seed=5, frames=6)


@pytest.mark.slow
def test_the_network_resumes_in_temporal_mode(tiny, tmp_path, monkeypatch):
    """TemporalStereo (bundled weights) reuses the past frame's features, costs and
    disparity; a resume rebuilds that state on the last saved frame (warmed up, not fused),
    so the first resumed frame's depth is built on one frame of history, not on the whole
    run's. VO's state is saved: the poses are the uninterrupted run's, bit for bit."""
    # The network at the frames' own size, in fp32 on every machine; the left-right check's
    # second forward is single-pair, so it is left out: the state is the temporal pass's.
    cfg = _config(tmp_path, "depth:\n  network:\n    network_size: null\n"
                  "    lr_check: false\n")
    stop = 3

    def args(out: Path) -> list[str]:
        return _args(tiny, cfg, out, "vo", "temporalstereo", "--precision", "fp32")

    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(args(whole)) == 0
    _ctrl_c_after(monkeypatch, stop)
    assert main(args(cut)) == 130
    monkeypatch.undo()
    assert main(["run", "--resume", str(cut)]) == 0
    manifest = _manifest(cut)
    assert manifest["status"] == "complete" and manifest["depth"] == "temporalstereo"
    assert "saved state restored" in manifest["note"]
    assert "mode: temporal" in (cut / "config.yaml").read_text()
    assert (cut / "poses_kitti.txt").read_text() == (whole / "poses_kitti.txt").read_text()

    def epe(run: Path) -> np.ndarray:
        with (run / "frames.csv").open() as fh:
            return np.array([float(r["epe"]) for r in csv.DictReader(fh)])

    ea, eb = epe(whole), epe(cut)
    np.testing.assert_array_equal(eb[:stop], ea[:stop])  # computed before the stop
    # The first resumed frame has one frame of history (measured EPE 0.52 px, against 0.44
    # uninterrupted): far better than none (the first frame's 0.88 px), and the difference
    # fades as the state fills (0.03 px and -0.02 px on the next two).
    assert eb[stop] < ea[0] - 0.2, (ea, eb)
    assert np.abs(eb[stop:] - ea[stop:]).max() < 0.2, (ea, eb)  # measured 0.08 px
    # ... and the map is the uninterrupted one but for those frames (measured: accuracy
    # -0.005 m, a fortieth of the voxel; completeness -0.007).
    a, b = _metrics(whole)["map"], _metrics(cut)["map"]
    assert abs(b["accuracy_mean_m"] - a["accuracy_mean_m"]) < 0.02, (a, b)
    assert abs(b["completeness"] - a["completeness"]) < 0.02, (a, b)


# ------------------------------------------------------------------ a hard kill

_KILL_AT = """
import os, signal, sys
where, nth = sys.argv[1], int(sys.argv[2])
if where == "frame":
    from tsmap.app.pipeline.step import MappingRun as owner; name = "step"
elif where == "tables":
    import tsmap.app.pipeline.outputs as owner; name = "write_tables"
elif where == "map":
    from tsmap.fusion.tsdf import TsdfMap as owner; name = "save"
elif where == "manifest":
    from tsmap.app.runfolder import RunManifest as owner; name = "save"
else:
    import tsmap.app.pipeline.resume as owner; name = "write"
real, calls = getattr(owner, name), []
def kill(*args, **kwargs):
    calls.append(1)
    if len(calls) == nth:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(*args, **kwargs)
setattr(owner, name, kill)
from tsmap.app.cli import main
sys.exit(main(sys.argv[3:]))
"""
"""A ``tsmap run`` that SIGKILLs itself on the nth call of one function: a kill as sudden as
the OOM killer's (no handler runs, nothing is saved), at a chosen point."""


@pytest.fixture(scope="module")
def vo_whole(small, tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("vo_whole")
    out = tmp / "run"
    assert main(_args(small, _config(tmp), out, "vo")) == 0
    return out


# (where, nth call, frames the saved run.json says are done, whether VO's saved state
# matches them): the second checkpoint (frame 10) killed before each of its files, and a
# kill mid-frame. run.json is saved at the start, then at each checkpoint.
KILLS = {
    "mid-frame": ("frame", 8, 5, True),
    "before frames.csv": ("tables", 2, 5, True),
    "before tsdf.npz": ("map", 2, 5, True),
    "before run.json": ("manifest", 3, 5, False),
    "before resume_state.npz": ("resume_state", 2, 10, False),
}


@pytest.mark.parametrize("kill", list(KILLS))
def test_a_hard_kill_resumes_to_the_uninterrupted_run(small, vo_whole, tmp_path, capsys, kill):
    """SIGKILL leaves run.json saying "running" with the last checkpoint's frames; a kill
    in the middle of a checkpoint leaves some of its files written and others not. The
    resume continues from what the map holds: exactly (VO's state restored) where the kill
    came before the map, after the map's frames (VO re-started) where it came after."""
    where, nth, saved, exact = KILLS[kill]
    out = tmp_path / "run"
    child = subprocess.run([sys.executable, "-c", _KILL_AT, where, str(nth),
                            *_args(small, _config(tmp_path), out, "vo")],
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == -signal.SIGKILL, child.stderr
    manifest = _manifest(out)
    assert manifest["status"] == "running" and manifest["frames_done"] == saved
    written = _lines(out / "poses_kitti.txt")
    assert len(written) == (5 if where == "frame" else 10)  # the kill's checkpoint wrote them

    capsys.readouterr()
    assert main(["run", "--resume", str(out)]) == 0
    err = capsys.readouterr().err
    manifest = _manifest(out)
    assert manifest["status"] == "complete" and manifest["frames_done"] == FRAMES
    assert not (out / "resume_state.npz").exists()
    whole = _lines(vo_whole / "poses_kitti.txt")
    poses = _lines(out / "poses_kitti.txt")
    assert len(poses) == FRAMES
    if exact:
        assert "saved state restored" in manifest["note"] and not _warnings(err)
        # The uninterrupted run's poses, bit for bit, and its map: both went on from the
        # same checkpoint (every waiting depth fused), with the same state.
        assert poses == whole
        np.testing.assert_array_equal(_cloud(out), _cloud(vo_whole))
        return
    # The map and tables hold 10 frames: the run goes on after them, with VO re-started on
    # the last (its saved state is of frame 5), and says so in one line.
    assert "re-started on the last saved frame" in manifest["note"]
    expected = [f"warning: {out / 'resume_state.npz'}: resume state unusable (saved after 5 "
                "frames, the run's files after 10); the pose source re-starts on the last "
                "saved frame instead"]
    if where == "manifest":
        expected.insert(0, f"warning: {out}: the run was stopped after saving the map of "
                        "frame 9, before run.json; continuing after it")
    assert _warnings(err) == expected
    assert poses[:10] == written[:10] == whole[:10]
    dpos, drot = _apart(vo_whole, out)
    # VO re-started on frame 9 (no keyframes, no bundle window): measured 0.031 m and
    # 0.11 deg apart on frames 10 and 11, ATE 0.133 -> 0.134 m, map accuracy +0.003 m.
    assert dpos.max() < 0.1 and drot.max() < 0.3, (dpos, drot)
    a, b = _metrics(vo_whole), _metrics(out)
    assert b["trajectory"]["ate_rmse_m"] < a["trajectory"]["ate_rmse_m"] + 0.02
    assert abs(b["map"]["accuracy_mean_m"] - a["map"]["accuracy_mean_m"]) < 0.02


# ------------------------------------------------------------------ an unusable resume state

@pytest.fixture(scope="module")
def vo_partial(small, tmp_path_factory) -> Path:
    """A vo run stopped by Ctrl-C after 7 of 12 frames, its resume state saved."""
    tmp = tmp_path_factory.mktemp("vo_partial")
    out = tmp / "run"
    with pytest.MonkeyPatch.context() as mp:
        _ctrl_c_after(mp, STOP)
        assert main(_args(small, _config(tmp), out, "vo")) == 130
    assert (out / "resume_state.npz").is_file()
    return out


def _npz(arrays: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _damaged_member(good: bytes) -> bytes:
    """The archive with one byte of its first array's data changed (its CRC no longer fits)."""
    import io

    with zipfile.ZipFile(io.BytesIO(good)) as z:
        info = z.infolist()[0]
    # The member's data follow its 30-byte local header, name and extra field.
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    data = bytearray(good)
    data[start + info.file_size - 1] ^= 0xFF
    return bytes(data)


def _corrupt(good: bytes, arrays: dict, how: str) -> tuple[bytes, str]:
    """(the file's new bytes, the reason the resume gives)."""
    if how == "text":
        return b"resume state\n" * 20, "not a complete .npz archive"
    if how == "empty":
        return b"", "not a complete .npz archive"
    if how == "truncated":
        return good[:len(good) // 2], "not a complete .npz archive"
    if how == "damaged":
        return _damaged_member(good), "BadZipFile: Bad CRC-32 for file 'frames_done.npy'"
    if how == "no loop state":
        return (_npz({k: v for k, v in arrays.items() if k != "world_from_source"}),
                "no 'world_from_source' array")
    # "another source": arrays no StereoVO wrote
    return (_npz({**{k: v for k, v in arrays.items() if not k.startswith("pose.")},
                  "pose.last_pose": np.eye(4)}),
            "the pose source's state does not fit (KeyError: 'stats')")


@pytest.mark.parametrize("how", ["text", "empty", "truncated", "damaged", "no loop state",
                                 "another source"])
def test_an_unusable_resume_state_restarts_the_pose_source(vo_partial, vo_whole, tmp_path,
                                                           capsys, how):
    """The saved poses, tables and map are all a resume needs; the resume state only makes
    it exact. A file that cannot be read or does not fit is named in one line with what is
    wrong, the pose source re-starts on the last saved frame, and the run completes: the
    frames the user had are kept as they were."""
    out = tmp_path / "run"
    shutil.copytree(vo_partial, out)
    path = out / "resume_state.npz"
    good = path.read_bytes()
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    data, why = _corrupt(good, arrays, how)
    path.write_bytes(data)
    saved = _lines(out / "poses_kitti.txt")
    assert len(saved) == STOP

    capsys.readouterr()
    assert main(["run", "--resume", str(out)]) == 0
    err = capsys.readouterr().err
    assert _warnings(err) == [f"warning: {path}: resume state unusable ({why}); the pose source "
                              "re-starts on the last saved frame instead"]
    assert "Traceback" not in err
    manifest = _manifest(out)
    assert manifest["status"] == "complete" and manifest["frames_done"] == FRAMES
    assert "re-started on the last saved frame" in manifest["note"]
    assert not path.exists()  # a complete run resumes nothing
    poses = _lines(out / "poses_kitti.txt")
    assert poses[:STOP] == saved == _lines(vo_whole / "poses_kitti.txt")[:STOP]
    dpos, drot = _apart(vo_whole, out)
    # Every variant re-starts VO on frame 6 alike: measured 0.087 m and 0.20 deg apart by
    # the last frame, five frames on.
    assert dpos.max() < 0.2 and drot.max() < 0.5, (dpos, drot)


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``folder``: its bytes and modification time."""
    return {str(f.relative_to(folder)): (f.read_bytes(), f.stat().st_mtime_ns)
            for f in sorted(folder.rglob("*")) if f.is_file()}


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("tsmap: ")]
    assert len(lines) == 1, err
    return lines[0]


def test_files_of_different_runs_are_refused_and_left_alone(vo_partial, vo_whole, tmp_path,
                                                          capsys):
    """A map that holds frames the tables do not (another run's tsdf.npz) cannot be
    continued: one line naming the folder, exit 2, and nothing is written."""
    out = tmp_path / "run"
    shutil.copytree(vo_partial, out)
    shutil.copy(vo_whole / "tsdf.npz", out / "tsdf.npz")
    before = _snapshot(out)
    capsys.readouterr()
    assert main(["run", "--resume", str(out)]) == 2
    assert _error_line(capsys.readouterr().err) == (
        f"tsmap: error: {out}: tsdf.npz holds 12 frames, frames.csv 7 fused frames of the 7 "
        "run.json says are saved; the files are of different runs, cannot resume")
    assert _snapshot(out) == before


def test_an_empty_map_file_is_an_error_naming_it(vo_partial, tmp_path, capsys):
    """An empty tsdf.npz (numpy runs out of data: EOFError, which click would report as a
    Ctrl-C) is named in one line, exit 2, and the run's files are left as they were."""
    out = tmp_path / "run"
    shutil.copytree(vo_partial, out)
    (out / "tsdf.npz").write_bytes(b"")
    before = _snapshot(out)
    capsys.readouterr()
    assert main(["run", "--resume", str(out)]) == 2
    line = _error_line(capsys.readouterr().err)
    assert line.startswith(f"tsmap: error: {out / 'tsdf.npz'}: not a readable .npz TSDF file")
    assert _snapshot(out) == before


def test_a_read_that_runs_out_of_data_is_an_internal_error_not_an_interrupt(tmp_path, capsys,
                                                                           monkeypatch):
    """click turns an EOFError raised in a command into Abort, the Ctrl-C exception: tsmap
    reports it as the internal error it is (exit 1, its traceback in a file), not as an
    interrupt (exit 130)."""
    from tsmap.app import runfolder

    def load(cls, run_dir):
        raise EOFError("No data left in file")

    monkeypatch.setattr(runfolder.RunManifest, "load", classmethod(load))
    (tmp_path / "run.json").write_text("{}")
    capsys.readouterr()
    assert main(["run", "--resume", str(tmp_path)]) == 1
    line = _error_line(capsys.readouterr().err)
    assert line.startswith("tsmap: internal error (EOFError: No data left in file); "
                           "traceback in ")
    log = Path(line.rsplit("traceback in ", 1)[1])
    assert "EOFError" in log.read_text()
    log.unlink()


# ------------------------------------------------------------------ a complete run

def test_resuming_a_complete_run_changes_nothing(vo_whole, tmp_path, capsys):
    """A complete run has nothing to resume: one line saying so, exit 2 (the input is not a
    resumable run), and every file as it was, byte for byte and untouched."""
    out = tmp_path / "run"
    shutil.copytree(vo_whole, out)
    before = _snapshot(out)
    assert _manifest(out)["status"] == "complete" and "mesh.ply" in before
    capsys.readouterr()
    assert main(["run", "--resume", str(out)]) == 2
    assert _error_line(capsys.readouterr().err) == (
        f"tsmap: error: {out}: run is already complete; nothing to resume")
    assert _snapshot(out) == before
