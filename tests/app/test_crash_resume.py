"""Internal errors mid-run: the run is saved as partial, the CLI speaks one line (exit 1),
crash.log holds the traceback, and --resume finishes with the poses of an uninterrupted run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tsmap.app.cli import main
from tsmap.fusion.export import read_ply
from tsmap.fusion.tsdf import TsdfMap

FRAMES = 40


def _config(tmp_path: Path) -> Path:
    cfg = tmp_path / "synth.yaml"
    cfg.write_text("source:\n  synthetic:\n"
                   f"    frames: {FRAMES}\n    height: 128\n    width: 384\n    seed: 4\n"
                   "pipeline:\n  checkpoint_every: 25\n")
    return cfg


def _run_args(tmp_path: Path, out: Path) -> list[str]:
    return ["run", "synthetic", "--config", str(_config(tmp_path)), "--pose", "vo",
            "--depth", "sgbm", "--voxel", "0.2", "--out", str(out)]


def _fail_fusion_at(monkeypatch, frame: int) -> None:
    real = TsdfMap.integrate

    def integrate(self, *args, **kwargs):
        if self.num_integrated == frame:  # every frame is fused: call N is frame N
            raise RuntimeError("injected fusion failure")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(TsdfMap, "integrate", integrate)


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("tsmap:") and "error" in line]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("whole")
    out = tmp / "run"
    assert main(_run_args(tmp, out)) == 0
    return out


@pytest.mark.parametrize("crash_at", [20, 32])  # before and after the first checkpoint (25)
def test_internal_error_saves_a_partial_run_and_resume_matches(tmp_path, monkeypatch, capsys,
                                                               uninterrupted, crash_at):
    out = tmp_path / "run"
    _fail_fusion_at(monkeypatch, crash_at)
    code = main(_run_args(tmp_path, out))
    _, err = capsys.readouterr()
    assert code == 1
    assert "Traceback" not in err
    lines = _error_lines(err)
    assert len(lines) == 1, err
    line = lines[0]
    assert f"internal error at frame {crash_at}" in line
    assert "RuntimeError: injected fusion failure" in line
    assert f"{crash_at} frames saved" in line
    assert f"traceback in {out / 'crash.log'}" in line
    assert f"tsmap run --resume {out}" in line
    log = (out / "crash.log").read_text()
    assert "Traceback" in log and "injected fusion failure" in log and "integrate" in log
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "partial" and manifest["frames_done"] == crash_at
    assert len(np.loadtxt(out / "poses_kitti.txt").reshape(-1, 12)) == crash_at
    assert (out / "resume_state.npz").is_file()

    monkeypatch.undo()
    assert main(["run", "--resume", str(out)]) == 0
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "complete" and manifest["frames_done"] == FRAMES
    assert "saved state restored" in manifest["note"]
    assert not (out / "resume_state.npz").exists()
    # The resumed VO is the uninterrupted one: the same poses, written the same.
    assert (out / "poses_kitti.txt").read_text() == (uninterrupted / "poses_kitti.txt").read_text()
    # ... and so the same map (the failed frame was not fused before the error).
    a, b = read_ply(out / "cloud.ply"), read_ply(uninterrupted / "cloud.ply")
    assert len(a.points) == len(b.points)
    key = lambda p: np.unique(np.round(p, 4), axis=0)  # noqa: E731
    np.testing.assert_array_equal(key(a.points), key(b.points))


def test_debug_prints_the_traceback_of_an_internal_error(tmp_path):
    """In a subprocess (a real console): --debug lets the traceback through, exit code 1."""
    out = tmp_path / "run"
    script = (
        "import sys\n"
        "from tsmap.fusion.tsdf import TsdfMap\n"
        "def boom(self, *a, **k):\n"
        "    raise RuntimeError('injected fusion failure')\n"
        "TsdfMap.integrate = boom\n"
        "from tsmap.app.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n")
    args = [*_run_args(tmp_path, out), "--frames", "3"]
    res = subprocess.run([sys.executable, "-c", script, *args, "--debug"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 1
    assert "Traceback" in res.stderr and "injected fusion failure" in res.stderr
    assert (out / "crash.log").is_file()
    assert json.loads((out / "run.json").read_text())["status"] == "partial"


def test_internal_error_outside_a_run_is_one_line(capsys, monkeypatch):
    import tsmap.app.datasets.detect as detect

    def broken(*args, **kwargs):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(detect, "describe", broken)
    code = main(["info", "synthetic"])
    _, err = capsys.readouterr()
    assert code == 1 and "Traceback" not in err
    (line,) = [x for x in err.splitlines() if x.strip()]
    assert line.startswith("tsmap: internal error (ZeroDivisionError: injected); traceback in ")
    log = Path(line.rsplit("traceback in ", 1)[1])
    assert "ZeroDivisionError" in log.read_text()
    log.unlink()


def test_internal_error_in_the_final_evaluation_keeps_the_run_complete(tmp_path, monkeypatch,
                                                                       capsys):
    import tsmap.app.evaluate as evaluate

    def broken(*args, **kwargs):
        raise KeyError("injected")

    monkeypatch.setattr(evaluate, "evaluate_run", broken)
    out = tmp_path / "run"
    code = main([*_run_args(tmp_path, out), "--frames", "3"])
    _, err = capsys.readouterr()
    assert code == 1 and "Traceback" not in err
    (line,) = _error_lines(err)
    assert "internal error in the evaluation (KeyError: 'injected')" in line
    assert f"the run is complete in {out}" in line and f"tsmap eval {out}" in line
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    assert "KeyError" in (out / "crash.log").read_text()
    assert (out / "mesh.ply").is_file() and not (out / "resume_state.npz").exists()
