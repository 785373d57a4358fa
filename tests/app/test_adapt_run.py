"""``tsmap run --adapt`` end to end: the files, the metrics before/after, the adapted weights
reused with --weights, and a crashed run resumed with its adapted weights."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from tsmap.app.cli import main
from tsmap.fusion.tsdf import TsdfMap

FRAMES = 6


def _config(tmp_path: Path, extra: str = "") -> Path:
    # The network at the frames' own size (128 x 384) keeps the test quick; fp32 on every CPU
    # (auto would pick bf16 on some), so the figures it judges are the same everywhere.
    cfg = tmp_path / "adapt.yaml"
    cfg.write_text("source:\n  synthetic:\n"
                   f"    frames: {FRAMES}\n    height: 128\n    width: 384\n    seed: 5\n"
                   "depth:\n  network:\n    network_size: null\n    precision: fp32\n"
                   "  adapt:\n    every: 2\n    warmup: 2\n" + extra)
    return cfg


def _args(tmp_path: Path, out: Path, *more: str) -> list[str]:
    return ["run", "synthetic", "--config", str(_config(tmp_path)), "--pose", "gt",
            "--voxel", "0.2", "--out", str(out), *more]


@pytest.fixture(scope="module")
def adapted_run(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("adapt")
    out = tmp / "run"
    assert main(_args(tmp, out, "--adapt")) == 0
    return out


def test_adapt_run_writes_weights_state_and_before_after_metrics(adapted_run):
    out = adapted_run
    for name in ("adapted.pt", "adapt_state.pt", "adapt.json", "plot_adapt.png",
                 "disparity_metrics_before.json"):
        assert (out / name).is_file(), name
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["depth"] == "temporalstereo"  # --adapt with depth auto: the network
    m = json.loads((out / "metrics.json").read_text())["adapt"]
    assert m["frames_adapted"] == FRAMES // 2
    assert [p[0] for p in m["photometric_per_frame"]] == [0, 2, 4]
    assert m["fallbacks"] == []
    per = m["d1_missing_as_error_per_frame"]
    assert [p[0] for p in per] == list(range(FRAMES))
    # Frame 0 is answered after the warm-up only (before: no step at all): they differ.
    assert per[0][1] != per[0][2]
    before, after = m["disparity_before"]["all"], m["disparity_after"]["all"]
    assert before["n"] > 0 and after["n"] > 0
    with (out / "timings.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    adapt_ms = [float(r["adapt"]) for r in rows]
    assert all(adapt_ms[i] > 0 for i in (0, 2, 4)) and all(adapt_ms[i] == 0 for i in (1, 3, 5))
    with (out / "frames.csv").open() as fh:
        frames = list(csv.DictReader(fh))
    assert [bool(r["adapt_loss"]) for r in frames] == [True, False] * 3
    assert all(r["d1_before"] for r in frames)
    report = (out / "report.md").read_text()
    assert "## Online adaptation (--adapt)" in report and "plot_adapt.png" in report


def test_adapt_is_no_worse_than_the_weights_it_started_from(adapted_run):
    """On this held-out drive (seed 5: training draws seeds of 10,000 and above) the adapted
    network's depth is no worse than that of the weights it started from, run beside it on
    the same frames: where the right view sees the pixel, and on the mean error overall. Not
    in occlusions, where the photometric loss has no signal and the error may grow
    (docs/experiments/online-adaptation.md has this drive's figures).
    """
    m = json.loads((adapted_run / "metrics.json").read_text())["adapt"]
    before, after = m["disparity_before"], m["disparity_after"]
    b, a = before["noc"], after["noc"]
    assert b["n_gt"] == a["n_gt"] > 0
    assert a["epe"] <= b["epe"], (b, a)
    assert a["d1_missing_as_error"] <= b["d1_missing_as_error"], (b, a)
    assert a["density"] >= b["density"], (b, a)
    assert after["all"]["epe"] <= before["all"]["epe"], (before["all"], after["all"])


def test_adapted_weights_run_with_weights(adapted_run, tmp_path):
    out = tmp_path / "again"
    assert main(_args(tmp_path, out, "--depth", "temporalstereo", "--weights",
                      str(adapted_run / "adapted.pt"), "--frames", "2")) == 0
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["weights"] == str((adapted_run / "adapted.pt").resolve())


def test_adapt_needs_the_network(tmp_path, capsys):
    code = main(_args(tmp_path, tmp_path / "x", "--adapt", "--depth", "sgbm"))
    err = capsys.readouterr().err
    assert code == 2
    assert "--adapt adapts TemporalStereo" in err and "--depth sgbm" in err
    assert not (tmp_path / "x").exists()


def test_crashed_adapting_run_resumes_with_its_adapted_weights(tmp_path, monkeypatch,
                                                                capsys, adapted_run):
    out = tmp_path / "run"
    real = TsdfMap.integrate

    def integrate(self, *args, **kwargs):
        if self.num_integrated == 3:
            raise RuntimeError("injected fusion failure")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(TsdfMap, "integrate", integrate)
    assert main(_args(tmp_path, out, "--adapt")) == 1
    monkeypatch.undo()
    capsys.readouterr()
    saved = json.loads((out / "adapt.json").read_text())
    # Frame 3 had no step (every 2): the crash kept the steps of frames 0 and 2.
    assert [r["index"] for r in saved["per_frame"]] == [0, 2]
    assert main(["run", "--resume", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())["adapt"]
    assert [p[0] for p in m["photometric_per_frame"]] == [0, 2, 4]
    whole = json.loads((adapted_run / "metrics.json").read_text())["adapt"]
    # The resumed run continued from the saved weights and optimiser: the same first steps,
    # and the last within what the rebuilt temporal state changes.
    a = np.array([p[1] for p in m["photometric_per_frame"]])
    b = np.array([p[1] for p in whole["photometric_per_frame"]])
    np.testing.assert_allclose(a[:2], b[:2], rtol=1e-4)
    assert abs(a[2] - b[2]) < 0.1 * b[2]
