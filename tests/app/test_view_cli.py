"""``tsmap view RUN_DIR``: bad input is one line and exit code 2, before anything is served."""

from __future__ import annotations

import json

import pytest
from tsmap.app.cli import main


def _run_folder(path, recording: bytes | None = None):
    path.mkdir()
    (path / "run.json").write_text(json.dumps({"status": "complete"}))
    if recording is not None:
        (path / "recording.rrd").write_bytes(recording)
    return path


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_missing_folder(tmp_path, capsys):
    assert main(["view", str(tmp_path / "nope")]) == 2
    assert f"{tmp_path / 'nope'}: no such run folder" in _error(capsys)


def test_not_a_run_folder(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == 2
    assert "not a tsmap run folder (no run.json)" in _error(capsys)


def test_run_without_recording_says_how_to_record_one(tmp_path, capsys):
    run = _run_folder(tmp_path / "run")
    assert main(["view", str(run)]) == 2
    err = _error(capsys)
    assert "no recording (recording.rrd)" in err and "--viewer save" in err


@pytest.mark.parametrize("content", [b"garbage\n", b"RRF2" + b"\0" * 60])
def test_unreadable_recording(tmp_path, capsys, content):
    run = _run_folder(tmp_path / "run", content)
    assert main(["view", str(run), "--web-port", "0", "--grpc-port", "0"]) == 2
    assert f"{run / 'recording.rrd'}: cannot serve the recording" in _error(capsys)


def test_spawn_without_display(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("sys.platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    run = _run_folder(tmp_path / "run", b"x")
    assert main(["view", str(run), "--spawn"]) == 2
    assert "no display" in _error(capsys)


def test_spawn_checks_the_recording_first(tmp_path, capsys):
    assert main(["view", str(_run_folder(tmp_path / "run")), "--spawn"]) == 2
    assert "no recording" in _error(capsys)


@pytest.mark.parametrize("flag", ["--web-port", "--grpc-port"])
def test_bad_port(tmp_path, capsys, flag):
    run = _run_folder(tmp_path / "run", b"x")
    assert main(["view", str(run), flag, "70000"]) == 2
    assert "70000 is not a port 0-65535" in _error(capsys)


def test_port_in_use(tmp_path, capsys):
    import socket

    run = _run_folder(tmp_path / "run", b"x")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["view", str(run), "--web-port", str(port), "--grpc-port", "0"]) == 2
    assert f"port {port} for the Rerun web viewer is already in use" in _error(capsys)
