"""The CLI on every user-error case: one line on stderr naming the culprit, exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from tsmap.app.cli import main
from tsmap.core import ConfigError


def run_cli(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one error line, got: {err!r}"
    assert lines[0].startswith("tsmap: error: ")
    return lines[0]


HEAVY = ("torch", "open3d", "kiss_icp", "rerun", "cv2")
"""The imports that would make ``tsmap --help`` slow (each takes a second or more)."""


def test_help_lists_commands_and_imports_nothing_heavy():
    res = subprocess.run([sys.executable, "-m", "tsmap.app.cli", "--help"], capture_output=True,
                         text=True, check=True)
    for command in ("run", "info", "synth", "eval", "bench"):
        assert command in res.stdout
    # Answering --help (of tsmap and of a command) must not import torch, open3d, ...: those
    # are imported inside the code that needs them.
    for args in (["--help"], ["run", "--help"]):
        probe = subprocess.run(
            [sys.executable, "-c", "import sys\nfrom tsmap.app.cli import main\n"
             f"code = main({args!r})\n"
             f"print(code, sorted(m for m in {HEAVY!r} if m in sys.modules))"],
            capture_output=True, text=True, check=True)
        assert probe.stdout.splitlines()[-1] == "0 []", (args, probe.stdout[-500:])


def test_version(capsys):
    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and out.startswith("tsmap ")


def test_unknown_option_is_one_line(capsys):
    code, _, err = run_cli(capsys, "run", "--bogus")
    assert code == 2 and "--bogus" in one_line_error(err)


def test_missing_source_path(capsys, tmp_path):
    missing = tmp_path / "nowhere"
    code, _, err = run_cli(capsys, "info", str(missing))
    assert code == 2 and str(missing) in one_line_error(err)


def test_unknown_layout_lists_the_layouts(capsys, tmp_path):
    (tmp_path / "junk.txt").write_text("x")
    code, _, err = run_cli(capsys, "run", str(tmp_path), "--out", str(tmp_path / "o"))
    line = one_line_error(err)
    assert code == 2
    for layout in ("kitti_raw", "kitti_odometry", "tartanair", "generic"):
        assert layout in line
    assert not (tmp_path / "o").exists(), "no run folder may be left for a failed start"


def test_missing_calibration_names_the_file(capsys, tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3)
    (drive.parent / "calib_cam_to_cam.txt").unlink()
    code, _, err = run_cli(capsys, "info", str(drive))
    assert code == 2 and "calib_cam_to_cam.txt" in one_line_error(err)


def test_frames_beyond_sequence_says_valid_range(capsys, tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3)
    code, _, err = run_cli(capsys, "run", str(drive), "--frames", "10", "--out",
                           str(tmp_path / "o"), "--depth", "sgbm")
    line = one_line_error(err)
    assert code == 2 and "--frames 10" in line and "3" in line
    code, _, err = run_cli(capsys, "run", str(drive), "--start", "7", "--out",
                           str(tmp_path / "o2"))
    assert code == 2 and "0..2" in one_line_error(err)


@pytest.mark.parametrize("flag,value", [("--pose", "slam"), ("--depth", "magic"),
                                        ("--viewer", "vr"), ("--mode", "batch"),
                                        ("--device", "tpu"), ("--precision", "fp8")])
def test_unknown_flag_values(capsys, tmp_path, flag, value):
    code, _, err = run_cli(capsys, "run", "synthetic", flag, value, "--out", str(tmp_path / "o"))
    line = one_line_error(err)
    assert code == 2 and flag in line and value in line


def test_out_folder_that_is_not_a_run_is_refused(capsys, tmp_path):
    precious = tmp_path / "mine"
    precious.mkdir()
    (precious / "thesis.tex").write_text("do not lose me")
    code, _, err = run_cli(capsys, "run", "synthetic", "--out", str(precious), "--frames", "2")
    line = one_line_error(err)
    assert code == 2 and "not a tsmap run" in line and "--overwrite" in line
    assert (precious / "thesis.tex").read_text() == "do not lose me"
    assert sorted(p.name for p in precious.iterdir()) == ["thesis.tex"]


def test_weights_missing_and_wrong_architecture(capsys, tmp_path):
    code, _, err = run_cli(capsys, "run", "synthetic", "--weights", str(tmp_path / "w.ckpt"),
                           "--out", str(tmp_path / "o"))
    assert code == 2 and "w.ckpt" in one_line_error(err)
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not a checkpoint at all")
    code, _, err = run_cli(capsys, "run", "synthetic", "--weights", str(bogus), "--frames", "2",
                           "--out", str(tmp_path / "o2"))
    assert code == 2 and "bogus.pt" in one_line_error(err)


def test_temporalstereo_without_any_weights_is_refused(capsys, tmp_path, monkeypatch):
    from tsmap.app import estimators

    monkeypatch.setattr(estimators, "BUNDLED_WEIGHTS", tmp_path / "gone" / "default.pt")
    code, _, err = run_cli(capsys, "run", "synthetic", "--depth", "temporalstereo", "--frames",
                           "2", "--out", str(tmp_path / "o"))
    assert code == 2 and "--weights" in one_line_error(err)
    assert not (tmp_path / "o").exists()


def test_bundled_weights_load_and_auto_stays_sgbm(tmp_path):
    import json

    from tsmap.app.estimators import BUNDLED_WEIGHTS, resolve_method
    from tsmap.depth.checkpoint import load_checkpoint

    assert BUNDLED_WEIGHTS.is_file() and BUNDLED_WEIGHTS.stat().st_size < 60e6
    model = load_checkpoint(BUNDLED_WEIGHTS)
    assert model.cfg.fpn_channels == (32, 64, 128, 160)  # the small config (docs/training.md)
    # auto ignores the bundled network until it beats SGBM on real data.
    assert resolve_method("auto", None) == "sgbm"
    assert resolve_method("auto", "w.pt") == "temporalstereo"
    code = main(["run", "synthetic", "--depth", "temporalstereo", "--frames", "2",
                 "--out", str(tmp_path / "o"), "--viewer", "none"])
    assert code == 0
    manifest = json.loads((tmp_path / "o" / "run.json").read_text())
    assert manifest["depth"] == "temporalstereo"
    assert manifest["weights"] == str(BUNDLED_WEIGHTS)
    from tsmap.depth.precision import resolve_precision

    assert manifest["precision"] == resolve_precision("auto", "cpu")  # auto, resolved
    from tsmap.core.allocator import _mallopt

    # Every command sets tsmap's allocator first (core/allocator.py) where glibc takes it.
    assert manifest["allocator"] == ("tuned" if _mallopt() is not None else "system")
    code = main(["run", "synthetic", "--depth", "temporalstereo", "--frames", "2",
                 "--precision", "fp32", "--out", str(tmp_path / "o2"), "--viewer", "none"])
    assert code == 0
    assert json.loads((tmp_path / "o2" / "run.json").read_text())["precision"] == "fp32"
    assert "precision: fp32" in (tmp_path / "o2" / "config.yaml").read_text()


def test_bench_precision_flag_error(capsys):
    code, _, err = run_cli(capsys, "bench", "--precision", "fp8")
    line = one_line_error(err)
    assert code == 2 and "--precision" in line and "fp8" in line


def test_bad_config_file(capsys, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("tsdf:\n  voxel_sise: 0.2\n")
    code, _, err = run_cli(capsys, "run", "synthetic", "--config", str(cfg), "--out",
                           str(tmp_path / "o"))
    assert code == 2 and "tsdf.voxel_sise" in one_line_error(err)
    cfg.write_text("tsdf: [unclosed\n")
    code, _, err = run_cli(capsys, "run", "synthetic", "--config", str(cfg), "--out",
                           str(tmp_path / "o"))
    assert code == 2 and "c.yaml" in one_line_error(err)


def test_resume_of_a_folder_that_is_not_a_run(capsys, tmp_path):
    code, _, err = run_cli(capsys, "run", "--resume", str(tmp_path))
    assert code == 2 and "not a tsmap run" in one_line_error(err)


def test_eval_of_a_folder_that_is_not_a_run(capsys, tmp_path):
    code, _, err = run_cli(capsys, "eval", str(tmp_path))
    assert code == 2 and str(tmp_path) in one_line_error(err)


def test_synth_bad_size(capsys, tmp_path):
    code, _, err = run_cli(capsys, "synth", str(tmp_path / "s"), "--size", "big")
    assert code == 2 and "--size" in one_line_error(err)


def test_debug_shows_traceback(tmp_path):
    res = subprocess.run([sys.executable, "-m", "tsmap.app.cli", "info",
                          str(tmp_path / "nope"), "--debug"], capture_output=True, text=True)
    assert res.returncode != 0 and "Traceback" in res.stderr
    assert Path(__file__).exists()


def test_config_numbers_in_exponent_form(capfd, tmp_path):
    from tsmap.app.config import DepthConfig, from_dict

    # PyYAML hands 6e-4 over as a string (YAML 1.1 wants 6.0e-4); it is a number all the same.
    cfg = from_dict(DepthConfig, {"adapt": {"lr": "6e-4", "proxy": "+2E0"}}, "depth")
    assert cfg.adapt.lr == 6e-4 and cfg.adapt.proxy == 2.0
    for bad in ("6e", "e-4", "1e400", "fast"):
        with pytest.raises(ConfigError, match=r"depth\.adapt\.lr: expected a number"):
            from_dict(DepthConfig, {"adapt": {"lr": bad}}, "depth")
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("depth:\n  adapt:\n    lr: 6e-4\n")
    code = main(["run", "synthetic", "--frames", "1", "--config", str(cfg_file), "--out",
                 str(tmp_path / "o"), "--viewer", "none"])
    summary = capfd.readouterr().err  # the run summary goes to stderr
    assert code == 0
    assert "lr: 0.0006" in (tmp_path / "o" / "config.yaml").read_text()
    # One frame: no trajectory to score, and the summary says so instead of failing.
    assert "a path of one frame" in summary
