"""``tsmap batch``: one Ray task per drive; a broken drive is reported and the others finish,
a rerun skips complete drives and resumes partial ones (the poses of a clean run), Ray stays
optional, and a two-node local cluster runs the drives on both nodes."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from tsmap.app.cli import main
from tsmap.app.synth import synth_command

SIZE = "96x320"
FRAMES = 8
RUN_FLAGS = ["--depth", "sgbm", "--pose", "vo", "--voxel", "0.2"]


def _batch(*args: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tsmap.app.cli", "batch", *args],
                          capture_output=True, text=True, timeout=timeout, **kwargs)


def _rows(out: Path) -> dict[str, dict]:
    with open(out / "batch.csv") as fh:
        return {r["drive"]: r for r in csv.DictReader(fh)}


def _drive(root: Path, name: str, frames: int, seed: int) -> Path:
    synth_command(out=root / name, frames=frames, scene="street", size=SIZE, seed=seed)
    return root / name


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> dict[str, Path]:
    """Four tiny synthetic drives and a fifth whose calibration file is missing."""
    root = tmp_path_factory.mktemp("drives")
    found = {f"street{i}": _drive(root, f"street{i}", FRAMES, seed=i) for i in range(4)}
    broken = _drive(root, "broken", FRAMES, seed=9)
    next(broken.glob("*/calib_cam_to_cam.txt")).unlink()
    found["broken"] = broken
    return found


@pytest.fixture(scope="module")
def first_batch(drives, tmp_path_factory):
    pytest.importorskip("ray")
    out = tmp_path_factory.mktemp("batch") / "out"
    listing = out.parent / "drives.txt"
    # Two of the drives through a list file (relative to it), the rest as arguments.
    listing.write_text(f"# a list file\n{os.path.relpath(drives['street2'], out.parent)}\n"
                       f"{drives['street3']}\n\n")
    t0 = time.perf_counter()
    res = _batch(str(drives["street0"]), str(drives["street1"]), str(listing),
                 str(drives["broken"]), "--out", str(out), "--workers", "2", *RUN_FLAGS)
    return out, res, time.perf_counter() - t0


def test_broken_drive_is_reported_and_the_others_complete(first_batch, drives):
    out, res, _ = first_batch
    assert res.returncode == 1, res.stderr  # one drive failed
    rows = _rows(out)
    assert list(rows) == ["street0", "street1", "street2", "street3", "broken"]
    bad = rows["broken"]
    assert bad["status"] == "failed"
    assert "calib_cam_to_cam.txt" in bad["reason"] and "\n" not in bad["reason"]
    assert not (out / "broken" / "run.json").exists()
    for name in ("street0", "street1", "street2", "street3"):
        r = rows[name]
        assert r["status"] == "complete" and r["reason"] == ""
        assert int(r["frames"]) == FRAMES and int(r["frames_planned"]) == FRAMES
        assert float(r["wall_s"]) > 0 and float(r["fps"]) > 0
        assert float(r["path_m"]) > 1.0
        assert r["ate_m"] != "" and r["drift_pct"] != ""  # synthetic drives have ground truth
        # Loop closure's count, from the drive's metrics (a straight street: none).
        loops = json.loads((out / name / "metrics.json").read_text())["loop"]
        assert r["loops"] == str(loops["loops_accepted"]) == "0"
        assert r["lidar_f_0.2"] == ""  # and no LiDAR
        assert int(r["cloud_points"]) > 0 and int(r["mesh_triangles"]) > 0
        assert r["node_id"] and r["node_ip"] and r["attempts"] == "1"
        manifest = json.loads((out / name / "run.json").read_text())
        assert manifest["status"] == "complete"
        assert manifest["source"] == str(drives[name].resolve())
        assert (out / name / "poses_kitti.txt").is_file() and (out / name / "mesh.ply").is_file()
        assert (out / "logs" / f"{name}.log").is_file()
    md = (out / "batch.md").read_text()
    assert "| street0 | complete |" in md and "| broken | failed |" in md
    assert "broken: failed" in res.stderr


def test_rerun_skips_complete_drives(first_batch, drives):
    out, _, _ = first_batch
    poses = {n: (out / n / "poses_kitti.txt").stat().st_mtime_ns for n in
             ("street0", "street1", "street2", "street3")}
    logs = {n: (out / "logs" / f"{n}.log").stat().st_size for n in poses}
    listing = out.parent / "drives.txt"
    res = _batch(str(drives["street0"]), str(drives["street1"]), str(listing),
                 str(drives["broken"]), "--out", str(out), "--workers", "2", *RUN_FLAGS)
    assert res.returncode == 1
    assert "4 of 5 drives already complete" in res.stderr
    rows = _rows(out)
    for name in poses:
        assert (out / name / "poses_kitti.txt").stat().st_mtime_ns == poses[name]
        assert (out / "logs" / f"{name}.log").stat().st_size == logs[name]  # no child ran
        assert rows[name]["status"] == "complete" and rows[name]["attempts"] == "1"
    assert rows["broken"]["status"] == "failed" and rows["broken"]["attempts"] == "2"


@pytest.mark.slow
def test_interrupted_batch_resumes_to_the_poses_of_a_clean_run(tmp_path):
    pytest.importorskip("ray")
    frames = 40
    srcs = [_drive(tmp_path, f"long{i}", frames, seed=20 + i) for i in range(2)]
    out = tmp_path / "out"
    cfg = tmp_path / "ck.yaml"
    cfg.write_text("pipeline:\n  checkpoint_every: 10\n")
    args = [*map(str, srcs), "--out", str(out), "--workers", "2", "--config", str(cfg),
            *RUN_FLAGS]
    proc = subprocess.Popen([sys.executable, "-m", "tsmap.app.cli", "batch", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        # Interrupt once both drives are mapping (their frames.csv appears at a checkpoint).
        deadline = time.time() + 90
        while time.time() < deadline and not all(
                (out / s.name / "frames.csv").is_file() for s in srcs):
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    rows = _rows(out)
    assert any(r["status"] == "partial" for r in rows.values()), rows
    for s in srcs:
        if rows[s.name]["status"] == "partial":
            manifest = json.loads((out / s.name / "run.json").read_text())
            assert manifest["status"] == "partial" and 0 < manifest["frames_done"] < frames
    res = _batch(*args)
    assert res.returncode == 0, res.stderr
    rows = _rows(out)
    for s in srcs:
        assert rows[s.name]["status"] == "complete"
        clean = tmp_path / f"clean_{s.name}"
        assert main(["run", str(s), "--out", str(clean), "--config", str(cfg),
                     *RUN_FLAGS]) == 0
        assert (out / s.name / "poses_kitti.txt").read_text() == \
            (clean / "poses_kitti.txt").read_text()


def test_without_ray_batch_says_how_to_get_it(monkeypatch, capsys, drives, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    code = main(["batch", str(drives["street0"]), "--out", str(tmp_path / "out")])
    _, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, err
    assert "tsmap[batch]" in lines[0] and lines[0].startswith("tsmap: error: ")


def test_tsmap_run_never_imports_ray(drives, tmp_path):
    out = tmp_path / "run"
    probe = ("import sys; from tsmap.app.cli import main; "
             f"code = main(['run', {str(drives['street0'])!r}, '--frames', '2', '--out', "
             f"{str(out)!r}, '--depth', 'sgbm']); print(code, 'ray' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         timeout=120)
    assert res.stdout.split()[-2:] == ["0", "False"], res.stderr


@pytest.mark.parametrize("args,culprit", [
    ([], "no sources"),
    (["nowhere/at/all"], "nowhere/at/all"),
])
def test_bad_batch_input_is_one_line_exit_2(capsys, tmp_path, args, culprit):
    code = main(["batch", *args, "--out", str(tmp_path / "out")])
    _, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and culprit in lines[0], err
    assert not (tmp_path / "out").exists()


def test_bad_run_option_fails_before_any_drive(capsys, drives, tmp_path):
    code = main(["batch", str(drives["street0"]), "--out", str(tmp_path / "out"),
                 "--depth", "magic"])
    _, err = capsys.readouterr()
    assert code == 2 and "--depth" in err and not (tmp_path / "out").exists()


def _ray_cli(*args: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ray.scripts.scripts", *args],
                          capture_output=True, text=True, timeout=90, env=env)


def _stop_cluster(temp_dir: str) -> None:
    """Stop the processes of this test's cluster only (never ``ray stop``, which would stop
    every Ray on the machine): those naming its temporary folder, and their children."""
    import psutil

    own = {os.getpid()}
    procs = {}
    for p in psutil.process_iter(["cmdline"]):
        if p.pid not in own and any(temp_dir in a for a in (p.info["cmdline"] or [])):
            procs[p.pid] = p
            try:
                procs.update({c.pid: c for c in p.children(recursive=True)})
            except psutil.Error:
                pass
    for p in procs.values():
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(list(procs.values()), timeout=5)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def two_node_cluster():
    """(address, environment) of a two-node cluster on this machine. Ray's token
    authentication is on by default: the cluster gets a token of its own (never the user's
    ~/.ray/auth_token, which a fresh machine does not have), the batch the same."""
    pytest.importorskip("ray")
    import secrets

    temp_dir = tempfile.mkdtemp(prefix="tsray")  # short: Ray's socket paths must fit
    token = Path(temp_dir) / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["RAY_AUTH_TOKEN_PATH"] = str(token)
    address = f"127.0.0.1:{_free_port()}"
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--temp-dir", temp_dir,
              "--disable-usage-stats"]
    try:
        head = _ray_cli("start", "--head", "--port", address.split(":")[1],
                        "--include-dashboard", "false", "--resources", '{"head_node": 1}',
                        *common, env=env)
        assert head.returncode == 0, head.stderr
        second = _ray_cli("start", "--address", address, "--resources",
                          '{"second_node": 1}', *common, env=env)
        assert second.returncode == 0, second.stderr
        yield address, env
    finally:
        _stop_cluster(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.mark.slow
def test_batch_runs_across_a_two_node_cluster(two_node_cluster, drives, tmp_path):
    address, env = two_node_cluster
    out = tmp_path / "out"
    res = _batch(*(str(drives[f"street{i}"]) for i in range(4)), "--out", str(out),
                 "--address", address, "--frames", "4", *RUN_FLAGS, env=env)
    assert res.returncode == 0, res.stderr
    rows = _rows(out)
    assert all(r["status"] == "complete" for r in rows.values())
    # One CPU per node and one per drive: two drives at once means both nodes run drives.
    nodes = {r["node_id"] for r in rows.values()}
    assert len(nodes) == 2, rows
    assert "2 nodes" in (out / "batch.md").read_text()
