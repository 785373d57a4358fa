"""``tsmap batch`` when things go wrong: what batch.csv says of a drive whose child was killed
by a signal, whose Ray worker was lost, or that a second Ctrl-C cancelled; and the user errors
(a cluster address that cannot be joined, list-file errors, bad options) that stop a batch
before it starts, each one line with exit code 2 and no batch folder left behind.

Most children here are a small script standing in for ``tsmap run`` (run_batch's
``run_command``), which does to itself what the case needs; one test kills a real
``tsmap run`` child.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from tsmap.app.cli import main

# Stands in for ``tsmap run``; the drive's folder name says what it does.
FAKE_RUN = textwrap.dedent('''
    import json, os, signal, sys, time
    from pathlib import Path

    args = sys.argv[1:]
    run_dir = Path(args[args.index("--out") + 1])
    case = Path(args[0]).name
    if case == "oom":
        os.kill(os.getpid(), signal.SIGKILL)  # what the kernel's OOM killer does
    elif case == "terminated":
        os.kill(os.getpid(), signal.SIGTERM)
    elif case == "lost":
        os.kill(os.getppid(), signal.SIGKILL)  # the Ray worker running this drive
        time.sleep(60)  # until the worker's death reaches this process (SIGTERM)
    elif case == "crash":
        raise RuntimeError("boom before tsmap could report it")
    elif case.startswith("stubborn"):
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a first Ctrl-C does not stop it
        run_dir.mkdir(parents=True)
        (run_dir / "pid").write_text(str(os.getpid()))
        time.sleep(120)
    else:
        run_dir.mkdir(parents=True)
        (run_dir / "run.json").write_text(json.dumps(
            {"status": "complete", "frames_done": 3, "frames_planned": [0, 1, 2]}))
''')

# A batch driver with the stand-in child: argv is OUT then the sources.
DRIVER = textwrap.dedent('''
    import sys
    from tsmap.app.batch import collect_drives, run_batch

    out, fake, *sources = sys.argv[1:]
    sys.exit(run_batch(collect_drives(sources), out, [], [], workers=2,
                       run_command=[sys.executable, fake]))
''')


def _rows(out: Path) -> dict[str, dict]:
    with open(out / "batch.csv") as fh:
        return {r["drive"]: r for r in csv.DictReader(fh)}


def _sources(root: Path, *names: str) -> list[str]:
    for name in names:
        (root / name).mkdir(parents=True)
    return [str(root / name) for name in names]


def _driver(tmp_path: Path, out: Path, sources: list[str], **kwargs) -> subprocess.Popen:
    fake = tmp_path / "fake_run.py"
    fake.write_text(FAKE_RUN)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    return subprocess.Popen([sys.executable, "-c", DRIVER, str(out), str(fake), *sources],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True, **kwargs)


def _one_line_error(capsys, code: int) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("tsmap: error: ")
    return lines[0]


def test_killed_crashed_and_lost_children_are_reported(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    names = ("oom", "terminated", "lost", "crash", "fine")
    proc = _driver(tmp_path, out, _sources(tmp_path / "src", *names))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err  # some drives failed
    rows = _rows(out)
    assert list(rows) == list(names)
    expected = {
        "oom": "killed by SIGKILL (out of memory?)",
        "terminated": "killed by SIGTERM",
        "lost": "lost worker (WorkerCrashedError)",
        "crash": "tsmap run exited with code 1: RuntimeError: boom before tsmap could "
                 "report it",
    }
    for name, reason in expected.items():
        assert (rows[name]["status"], rows[name]["reason"]) == ("failed", reason), rows[name]
        assert rows[name]["attempts"] == "1"
    assert (rows["fine"]["status"], rows["fine"]["reason"]) == ("complete", "")
    assert rows["fine"]["frames"] == "3"
    state = json.loads((out / "batch.json").read_text())["drives"]
    assert state["oom"]["returncode"] == -signal.SIGKILL
    assert "lost: failed: lost worker" in err


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie has exited; only its parent has not read its status yet.
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_second_ctrl_c_cancels_the_running_drives(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    names = ("stubborn1", "stubborn2", "stubborn3")  # two run at once, the third waits
    proc = _driver(tmp_path, out, _sources(tmp_path / "src", *names))
    pid_files = [out / n / "pid" for n in names[:2]]
    try:
        deadline = time.time() + 90
        while time.time() < deadline and not all(p.is_file() for p in pid_files):
            time.sleep(0.2)
        assert all(p.is_file() for p in pid_files), proc.stderr.read() if proc.poll() else ""
        children = [int(p.read_text()) for p in pid_files]
        proc.send_signal(signal.SIGINT)
        time.sleep(2)  # the drives are asked to stop; the children ignore it
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "stopping at once" in err
    rows = _rows(out)
    for name in names[:2]:
        assert (rows[name]["status"], rows[name]["reason"]) == \
            ("partial", "cancelled (second Ctrl-C)"), rows[name]
    assert (rows[names[2]]["status"], rows[names[2]]["reason"]) == \
        ("waiting", "not started (batch interrupted)")
    # The children die with their workers (SIGTERM), none is left behind.
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(pid) for pid in children):
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in children)


@pytest.mark.slow
def test_a_real_child_killed_by_sigkill_is_reported_and_resumed(tmp_path):
    """A real ``tsmap run`` child SIGKILLed mid-drive (as the OOM killer would): failed with
    the out-of-memory hint, and the next batch resumes it to the end."""
    pytest.importorskip("ray")
    import psutil
    from tsmap.app.synth import synth_command

    frames = 40
    synth_command(out=tmp_path / "long", frames=frames, scene="street", size="96x320", seed=31)
    out = tmp_path / "out"
    cfg = tmp_path / "ck.yaml"
    cfg.write_text("pipeline:\n  checkpoint_every: 10\n")
    args = [str(tmp_path / "long"), "--out", str(out), "--config", str(cfg), "--depth", "sgbm",
            "--pose", "vo", "--voxel", "0.2"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.Popen([sys.executable, "-m", "tsmap.app.cli", "batch", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    run_dir = out / "long"
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (run_dir / "frames.csv").is_file():
            time.sleep(0.2)
        child = next(p for p in psutil.process_iter(["cmdline"])
                     if "run" in (p.info["cmdline"] or [])
                     and str(run_dir) in (p.info["cmdline"] or []))
        child.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    row = _rows(out)["long"]
    assert (row["status"], row["reason"]) == ("failed", "killed by SIGKILL (out of memory?)")
    assert json.loads((run_dir / "run.json").read_text())["status"] == "running"

    res = subprocess.run([sys.executable, "-m", "tsmap.app.cli", "batch", *args],
                         capture_output=True, text=True, timeout=180, env=env)
    assert res.returncode == 0, res.stderr
    row = _rows(out)["long"]
    assert (row["status"], row["frames"], row["attempts"]) == ("complete", str(frames), "2")
    assert "--resume" in (out / "logs" / "long.log").read_text()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("from_env", [False, True])
def test_an_address_that_cannot_be_joined_is_one_line(capsys, monkeypatch, tmp_path,
                                                      from_env):
    ray = pytest.importorskip("ray")
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    (tmp_path / "drive").mkdir()
    args = ["batch", str(tmp_path / "drive"), "--out", str(tmp_path / "out")]
    if from_env:
        monkeypatch.setenv("RAY_ADDRESS", address)
    else:
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        args += ["--address", address]
    # Refused before Ray is asked to connect: its ray.init would retry for minutes.
    asked = []

    def init(*_, **kwargs):
        asked.append(kwargs)
        raise ConnectionError("ray.init reached")

    monkeypatch.setattr(ray, "init", init)
    line = _one_line_error(capsys, main(args))
    assert asked == []
    named = "RAY_ADDRESS" if from_env else "--address"
    assert f"{named} {address}: cannot join the Ray cluster" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("content,expected", [
    (None, "drives.txt: no such folder, list file or KITTI raw drive name"),
    ("# only a comment\n\n   \n", "drives.txt: the list of sources is empty"),
    ("drive\n\nno/such/drive  # a typo\n", "drives.txt:3: no/such/drive: no such folder"),
    ("drive\nother.txt\n", "a list file may not name another list file"),
    (b"\xff\xfe\x00drive\n", "drives.txt: cannot read the list of sources"),
])
def test_list_file_errors_are_one_line_naming_the_file(capsys, tmp_path, content, expected):
    (tmp_path / "drive").mkdir()
    (tmp_path / "other.txt").write_text("drive\n")
    listing = tmp_path / "drives.txt"
    if content is not None:
        listing.write_bytes(content if isinstance(content, bytes) else content.encode())
    line = _one_line_error(capsys, main(["batch", str(listing), "--out",
                                         str(tmp_path / "out")]))
    assert expected in line
    if "another list file" in expected:
        assert "drives.txt:2: " in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("option,expected", [
    (["--workers", "0"], "--workers 0 must be a positive number of drives"),
    (["--workers", "-3"], "--workers -3 must be a positive number of drives"),
    (["--cpus-per-run", "0"], "--cpus-per-run 0.0 must be positive"),
    (["--cpus-per-run", "-2"], "--cpus-per-run -2.0 must be positive"),
    (["--cpus-per-run", "nan"], "--cpus-per-run nan must be positive"),
    (["--gpus-per-run", "-1"], "--gpus-per-run -1.0 must not be negative"),
    (["--workers", "many"], "--workers"),
])
def test_bad_batch_options_are_one_line_exit_2(capsys, tmp_path, option, expected):
    (tmp_path / "drive").mkdir()
    line = _one_line_error(capsys, main(["batch", str(tmp_path / "drive"), "--out",
                                         str(tmp_path / "out"), *option]))
    assert expected in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("out,expected", [("afile", "exists and is not a folder"),
                                          ("afile/sub", "afile is not a folder")])
def test_an_unusable_out_folder_is_one_line(capsys, tmp_path, out, expected):
    pytest.importorskip("ray")
    (tmp_path / "drive").mkdir()
    (tmp_path / "afile").write_text("mine")
    line = _one_line_error(capsys, main(["batch", str(tmp_path / "drive"), "--out",
                                         str(tmp_path / out)]))
    assert expected in line
    assert (tmp_path / "afile").read_text() == "mine"


def test_gpus_the_local_machine_lacks_are_refused(tmp_path):
    """A local cluster without the GPUs a drive asks for would never schedule it: refused
    with one line instead of a batch that waits for ever."""
    pytest.importorskip("ray")
    (tmp_path / "drive").mkdir()
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    res = subprocess.run([sys.executable, "-m", "tsmap.app.cli", "batch",
                          str(tmp_path / "drive"), "--out", str(tmp_path / "out"),
                          "--gpus-per-run", "1000"],
                         capture_output=True, text=True, timeout=120, env=env)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert "--gpus-per-run 1000.0: this machine has" in lines[0]
    assert not (tmp_path / "out").exists()


def test_task_failures_name_their_cause(tmp_path):
    """The reasons of a task that did not return a row, from Ray's own exceptions."""
    ray = pytest.importorskip("ray")
    from tsmap.app.batch.driver import _lost
    from tsmap.app.batch.sources import Drive

    drive = Drive("d", "synthetic")
    oom = ray.exceptions.OutOfMemoryError("Task was killed due to the node running low on "
                                          "memory.\nMemory on the node ...")
    assert _lost(oom, drive, tmp_path)["reason"] == \
        "worker killed by Ray's memory monitor (out of memory)"
    died = ray.exceptions.NodeDiedError("node 1f0a gone")
    assert _lost(died, drive, tmp_path)["reason"] == "lost worker (NodeDiedError)"
    bug = ray.exceptions.RayTaskError("run_drive", "Traceback ...\nOSError: disk full",
                                      OSError(28, "No space left on device"))
    row = _lost(bug, drive, tmp_path)
    assert row["status"] == "failed"
    assert row["reason"] == "task failed (OSError: [Errno 28] No space left on device)"
