"""``tsmap batch``: many drives at once, one Ray task per drive.

Each task runs ``tsmap run`` for its drive in a fresh child process, so a crash or an OOM kill
of one drive cannot take its worker (or any other drive) down, and the child's own Ctrl-C
handling (finish the frame, save, mark the run partial) is the batch's. The run folder of
drive ``NAME`` is ``OUT/NAME/``, exactly what ``tsmap run SOURCE --out OUT/NAME`` writes; the
child's output goes to ``OUT/logs/NAME.log``. Run again on the same OUT, a batch skips the
drives that are complete and resumes the partial ones (``tsmap run --resume``).

The overview of the whole batch is ``OUT/batch.csv`` and ``OUT/batch.md`` (rewritten, each
atomically, whenever a drive ends) and ``OUT/batch.json`` (what a later batch needs: per drive
its status, reason, wall time, attempts and the node that ran it).

Ray is imported only here, and only when a batch starts: ``tsmap run`` never imports it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tsmap.core import ConfigError, SourceError, TsmapError

__all__ = ["Drive", "collect_drives", "run_batch"]

RAY_MISSING = ("tsmap batch needs Ray, which is not installed: pip install 'tsmap[batch]' "
               "(or pip install ray)")
STATE_FILE = "batch.json"
LOG_DIR = "logs"
COLUMNS = ("drive", "status", "reason", "frames", "frames_planned", "wall_s", "fps",
           "path_m", "ate_m", "drift_pct", "cloud_points", "mesh_triangles", "lidar_f_0.2",
           "attempts", "node_ip", "node_id", "source", "run_dir")
_POLL_S = 0.5


@dataclass
class Drive:
    """One source of the batch: its run folder name and what ``tsmap run`` is given."""

    name: str
    source: str


# ------------------------------------------------------------------------------ sources


def _looks_like_drive_name(text: str) -> bool:
    from .datasets.detect import DRIVE_NAME

    return bool(DRIVE_NAME.match(text))


def _list_file_entries(path: Path) -> list[str]:
    """The sources a list file names, one a line; blank lines and ``#`` comments skipped.
    Relative paths are relative to the list file's folder."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{path}: cannot read the list of sources ({exc})") from None
    out = []
    for line in lines:
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        candidate = Path(text).expanduser()
        if not candidate.is_absolute() and (path.parent / candidate).exists():
            candidate = path.parent / candidate
        out.append(str(candidate) if candidate.exists() else text)
    if not out:
        raise SourceError(f"{path}: the list of sources is empty")
    return out


def collect_drives(items: list[str]) -> list[Drive]:
    """The drives of SOURCES: folders, drive names, 'synthetic', or list files naming them.

    Raises a TsmapError (one line, exit 2) for no sources or a source that is neither an
    existing folder, a list file, a KITTI raw drive name nor 'synthetic'. Whether a folder
    holds a readable drive is each drive's own business (a failed drive, not a failed batch).
    Names are the folders' names; a repeated name gets ``-2``, ``-3``, ... in listing order.
    """
    if not items:
        raise ConfigError("no sources given: name dataset folders, drive names or list files")
    sources: list[str] = []
    for item in items:
        path = Path(item).expanduser()
        if path.is_file():
            sources += _list_file_entries(path)
        else:
            sources.append(item)
    drives: list[Drive] = []
    used: set[str] = set()
    for text in sources:
        path = Path(text).expanduser()
        if path.is_dir():
            source, name = str(path.resolve()), path.resolve().name
        elif text == "synthetic" or _looks_like_drive_name(text):
            source, name = text, text
        elif path.is_file():
            raise SourceError(f"{path}: a list file may not name another list file")
        else:
            raise SourceError(f"{text}: no such folder, list file or KITTI raw drive name")
        unique, n = name, 1
        while unique in used:
            n += 1
            unique = f"{name}-{n}"
        used.add(unique)
        drives.append(Drive(unique, source))
    return drives


# ------------------------------------------------------------------ one drive, on a worker


def _child_preexec() -> None:
    """In the child, before exec: its own session (a terminal's Ctrl-C reaches the batch,
    which forwards it), SIGINT/SIGTERM back to their defaults (Ray blocks SIGINT in the
    processes it starts), and SIGTERM when the worker dies (the run saves and stops)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _reason(log_tail: str, returncode: int) -> str:
    """One line saying why a child ended unsuccessfully."""
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        hint = " (out of memory?)" if returncode == -signal.SIGKILL else ""
        return f"killed by {name}{hint}"
    for line in reversed(log_tail.splitlines()):
        line = line.strip()
        if line.startswith("tsmap: error: "):
            return line[len("tsmap: error: "):]
        if line.startswith("tsmap: "):
            return line[len("tsmap: "):]
    return f"tsmap run exited with code {returncode}"


def _tail(path: Path, nbytes: int = 8192) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - nbytes))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def _ply_count(path: Path, element: str) -> int | None:
    """The count of ``element`` in a PLY header (without reading the body)."""
    try:
        with open(path, "rb") as fh:
            for _ in range(64):
                line = fh.readline().decode("ascii", "replace").strip()
                if line.startswith(f"element {element} "):
                    return int(line.split()[2])
                if line == "end_header" or not line:
                    break
    except (OSError, ValueError, IndexError):
        pass
    return None


def drive_summary(run_dir: Path) -> dict:
    """What batch.csv shows of a run folder: status, frames, path, errors, map size."""
    run_dir = Path(run_dir)
    out: dict = {}
    try:
        manifest = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return out
    out["run_status"] = manifest.get("status", "")
    out["frames"] = int(manifest.get("frames_done", 0))
    out["frames_planned"] = len(manifest.get("frames_planned") or [])
    try:
        import numpy as np
        from tsmap.core.geometry import path_length

        rows = np.loadtxt(run_dir / "poses_kitti.txt", ndmin=2)
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :4] = rows.reshape(-1, 3, 4)
        out["path_m"] = path_length(poses)
    except (OSError, ValueError):
        pass
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = {}
    traj = metrics.get("trajectory") or {}
    out["ate_m"] = traj.get("ate_rmse_m")
    out["drift_pct"] = traj.get("endpoint_drift_pct")
    at = ((metrics.get("map_lidar") or {}).get("at") or {}).get("0.2") or {}
    out["lidar_f_0.2"] = at.get("fscore")
    if out["run_status"] == "complete":
        out["cloud_points"] = _ply_count(run_dir / "cloud.ply", "vertex")
        out["mesh_triangles"] = _ply_count(run_dir / "mesh.ply", "face")
    return out


def _node() -> dict:
    try:
        import ray

        ctx = ray.get_runtime_context()
        return {"node_id": ctx.get_node_id(), "node_ip": ray.util.get_node_ip_address()}
    except Exception:  # outside Ray (tests call the task body directly)
        import socket

        return {"node_id": "", "node_ip": socket.gethostname()}


def run_drive(drive: Drive, out: str, run_options: list[list[str]], resume_options: list[str],
              overwrite: bool, threads: int, stop=None) -> dict:
    """The body of a drive's Ray task: run (or resume, or skip) ``tsmap run`` for it.

    ``stop`` is the batch's stop flag (an actor handle): while the child runs it is asked
    every half second; when set, the child gets SIGINT, finishes its frame, saves and exits
    as partial. A KeyboardInterrupt in this process (ray.cancel, a Ctrl-C that reached the
    worker) does the same. Returns the drive's row (status, reason, node, wall time, ...).
    """
    out_dir = Path(out)
    run_dir = out_dir / drive.name
    result = {"drive": drive.name, "source": drive.source, "run_dir": str(run_dir), **_node()}
    manifest = run_dir / "run.json"
    status = ""
    if manifest.is_file() and not overwrite:
        try:
            status = json.loads(manifest.read_text()).get("status", "")
        except (OSError, ValueError):
            status = ""
    if status == "complete":
        return {**result, **drive_summary(run_dir), "status": "complete", "skipped": True,
                "wall_s": 0.0}
    if stop is not None and _stop_set(stop):
        return {**result, "status": "waiting", "reason": "not started (batch interrupted)",
                "wall_s": 0.0}
    cmd = [sys.executable, "-m", "tsmap.app.cli", "run"]
    if status:  # partial, or running when its process was killed: continue it
        cmd += ["--resume", str(run_dir), *resume_options]
        result["resumed"] = True
    else:
        cmd += [drive.source, "--out", str(run_dir)]
        for option in run_options:
            cmd += option
        if overwrite:
            cmd.append("--overwrite")
    env = dict(os.environ, NO_COLOR="1", COLUMNS="120")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    log_path = out_dir / LOG_DIR / f"{drive.name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_path, "ab") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} on {result['node_ip']}: "
                  f"{' '.join(cmd)}\n".encode())
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                                preexec_fn=_child_preexec)
        interrupted = False
        while True:
            try:
                if proc.poll() is not None:
                    break
                if not interrupted and stop is not None and _stop_set(stop):
                    interrupted = True
                    proc.send_signal(signal.SIGINT)
                time.sleep(_POLL_S)
            except KeyboardInterrupt:
                # First: the child finishes its frame; again: it stops at once (still saved).
                interrupted = True
                try:
                    proc.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
    wall = time.perf_counter() - t0
    rc = proc.returncode
    summary = drive_summary(run_dir)
    result.update(summary, wall_s=wall, returncode=rc)
    if rc == 0 and summary.get("run_status") == "complete":
        result.update(status="complete", reason="")
    elif rc == 130 or (interrupted and summary.get("run_status") == "partial"):
        result.update(status="partial", reason="interrupted; rerun the batch to resume it")
    else:
        result.update(status="failed", reason=_reason(_tail(log_path), rc))
    return result


def _stop_set(stop) -> bool:
    import ray

    try:
        return bool(ray.get(stop.is_set.remote(), timeout=10))
    except Exception:  # the driver (and its flag) is gone: stop as after a Ctrl-C
        return True


class _StopFlag:
    """The batch's stop flag, an actor every drive task polls."""

    def __init__(self):
        self.value = False

    def set(self) -> None:
        self.value = True

    def is_set(self) -> bool:
        return self.value


# ------------------------------------------------------------------------- the driver


def _import_ray():
    try:
        import ray
    except ImportError:
        raise TsmapError(RAY_MISSING) from None
    return ray


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def default_workers(cpus: float, gpus: float, cpus_per_run: float, gpus_per_run: float) -> int:
    """Concurrent drives that fit: CPU threads per drive times drives at most ``cpus``
    (and one share of ``gpus_per_run`` per drive where drives use GPUs)."""
    n = max(1, int(cpus // max(cpus_per_run, 1e-9)))
    if gpus_per_run > 0:
        n = min(n, max(1, int(gpus // gpus_per_run)))
    return n


def _load_state(out: Path) -> dict:
    try:
        data = json.loads((out / STATE_FILE).read_text())
        return data.get("drives", {}) if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _fmt(value, digits: int) -> str:
    if value is None or value == "":
        return ""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isnan(v):
        return ""
    return f"{v:.{digits}f}"


def _row(rec: dict) -> dict:
    wall = rec.get("wall_s") or 0.0
    frames = rec.get("frames")
    fps = (frames / wall) if frames and wall else None
    return {
        "drive": rec.get("drive", ""), "status": rec.get("status", ""),
        "reason": rec.get("reason", ""),
        "frames": "" if frames is None else frames,
        "frames_planned": rec.get("frames_planned", ""),
        "wall_s": _fmt(wall if wall else None, 1), "fps": _fmt(fps, 2),
        "path_m": _fmt(rec.get("path_m"), 2), "ate_m": _fmt(rec.get("ate_m"), 3),
        "drift_pct": _fmt(rec.get("drift_pct"), 2),
        "cloud_points": "" if rec.get("cloud_points") is None else rec["cloud_points"],
        "mesh_triangles": "" if rec.get("mesh_triangles") is None else rec["mesh_triangles"],
        "lidar_f_0.2": _fmt(rec.get("lidar_f_0.2"), 3),
        "attempts": rec.get("attempts", 0),
        "node_ip": rec.get("node_ip", ""), "node_id": rec.get("node_id", ""),
        "source": rec.get("source", ""), "run_dir": rec.get("run_dir", ""),
    }


def write_reports(out: Path, drives: list[Drive], records: dict, header: dict) -> None:
    """batch.csv, batch.md and batch.json, each written atomically."""
    from .io import write_json, write_text

    rows = [_row(records[d.name]) for d in drives]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text(out / "batch.csv", buf.getvalue())
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines = ["# tsmap batch", "",
             f"- command: `{header.get('command', '')}`",
             f"- cluster: {header.get('cluster', '')}",
             f"- workers: {header.get('workers', '')} concurrent drives, "
             f"{header.get('cpus_per_run', '')} CPU / {header.get('gpus_per_run', '')} GPU "
             "per drive",
             f"- wall time of this batch: {header.get('wall_s', 0.0):.1f} s",
             "- drives: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())), ""]
    shown = [c for c in COLUMNS if c not in ("source", "run_dir", "node_id")]
    lines.append("| " + " | ".join(shown) + " |")
    lines.append("|" + "---|" * len(shown))
    for r in rows:
        cells = [str(r[c]).replace("|", "\\|") for c in shown]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Wall time and frames/s are per drive (its `tsmap run` processes, every "
              "attempt); ATE and drift where the source has ground-truth poses; F at 0.2 m "
              "against the LiDAR where it has one. Logs: `logs/<drive>.log`.", ""]
    write_text(out / "batch.md", "\n".join(lines))
    write_json(out / STATE_FILE, {"header": header, "drives": records})


class _Progress:
    """One line of the whole batch: done, running, failed, pending, and an ETA."""

    def __init__(self, console, total: int, workers: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.total, self.workers = total, workers
        self.walls: list[float] = []
        self.bar = Progress(TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[text]}"), console=console,
                            transient=False)
        self.task = None

    def __enter__(self):
        self.bar.__enter__()
        self.task = self.bar.add_task("batch", total=self.total, text="")
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def update(self, done: int, running: int, failed: int, partial: int,
               pending: int) -> None:
        eta = ""
        if self.walls and (running or pending):
            mean = sum(self.walls) / len(self.walls)
            left = math.ceil((running + pending) / max(1, min(self.workers, running + pending)))
            eta = f", eta {left * mean:.0f} s"
        stopped = f", {partial} partial" if partial else ""
        self.bar.update(self.task, completed=done + failed + partial,
                        text=f"{done} done, {running} running, {failed} failed{stopped}, "
                             f"{pending} waiting{eta}")

    def print(self, text: str) -> None:
        self.bar.console.print(text)


def _describe(rec: dict) -> str:
    name, status = rec["drive"], rec["status"]
    where = f" on {rec.get('node_ip', '')}" if rec.get("node_ip") else ""
    if status == "complete":
        if rec.get("skipped"):
            return f"{name}: already complete, skipped"
        return (f"{name}: complete, {rec.get('frames', 0)} frames in "
                f"{rec.get('wall_s', 0.0):.1f} s{where}")
    return f"{name}: {status}{where}: {rec.get('reason', '')}"


def _merge_recordings(out: Path, drives: list[Drive], records: dict, console) -> None:
    files = [str(out / d.name / "recording.rrd") for d in drives
             if records[d.name].get("status") == "complete"
             and (out / d.name / "recording.rrd").is_file()]
    if not files:
        console.print("no drive recorded a Rerun recording (pass --viewer save): nothing to "
                      "merge")
        return
    target = out / "batch.rrd"
    res = subprocess.run([sys.executable, "-m", "rerun", "rrd", "merge", "-o", str(target),
                          *files], capture_output=True, text=True)
    if res.returncode != 0:
        console.print(f"[yellow]merging the recordings failed: "
                      f"{(res.stderr or res.stdout).strip().splitlines()[-1:]}[/yellow]")
    else:
        console.print(f"{len(files)} recordings (one recording id per drive) in {target}: "
                      f"rerun {target}")


def run_batch(drives: list[Drive], out: Path, run_options: list[list[str]],
              resume_options: list[str], *, overwrite: bool = False,
              workers: int | None = None, cpus_per_run: float = 1.0,
              gpus_per_run: float = 0.0, address: str | None = None,
              merge_recordings: bool = False, console=None, command: str = "") -> int:
    """Run every drive; returns the exit code (0 all complete, 1 some failed, 130 stopped).

    ``run_options``: the ``tsmap run`` options, each as [flag, value...]; ``resume_options``
    those a resumed drive takes (the viewer's). ``address``: a running cluster to join
    (else RAY_ADDRESS; else a local cluster is started and shut down at the end).
    """
    if console is None:
        from rich.console import Console

        console = Console(stderr=True, highlight=False)
    if cpus_per_run <= 0:
        raise ConfigError(f"--cpus-per-run {cpus_per_run} must be positive")
    if gpus_per_run < 0:
        raise ConfigError(f"--gpus-per-run {gpus_per_run} must not be negative")
    if workers is not None and workers <= 0:
        raise ConfigError(f"--workers {workers} must be a positive number of drives")
    ray = _import_ray()
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        from tsmap.core import OutputError

        raise OutputError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    previous = _load_state(out)

    address = address or os.environ.get("RAY_ADDRESS") or None
    t_start = time.perf_counter()
    if address:
        try:
            ray.init(address=address, logging_level="error", log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise TsmapError(f"--address {address}: cannot join the Ray cluster "
                             f"({str(exc).splitlines()[0] if str(exc) else exc})") from None
        resources = ray.cluster_resources()
        cluster = f"{address} ({len(ray.nodes())} nodes)"
        n = workers or default_workers(resources.get("CPU", 1.0), resources.get("GPU", 0.0),
                                       cpus_per_run, gpus_per_run)
    else:
        n = workers or default_workers(_cores(), _local_gpus(), cpus_per_run, gpus_per_run)
        # --workers is honoured even beyond the cores (the local cluster is sized for it).
        ray.init(address="local", num_cpus=max(_cores(), math.ceil(n * cpus_per_run)),
                 include_dashboard=False, logging_level="error", log_to_driver=False)
        cluster = "local (started for this batch)"
    header = {"command": command, "cluster": cluster, "workers": n,
              "cpus_per_run": cpus_per_run, "gpus_per_run": gpus_per_run, "wall_s": 0.0}
    try:
        return _drive_loop(ray, drives, out, run_options, resume_options, overwrite, n,
                           cpus_per_run, gpus_per_run, previous, header, console, t_start,
                           merge_recordings)
    finally:
        ray.shutdown()


def _local_gpus() -> int:
    try:
        import torch

        return torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:
        return 0


def _drive_loop(ray, drives, out, run_options, resume_options, overwrite, n, cpus_per_run,
                gpus_per_run, previous, header, console, t_start, merge_recordings) -> int:
    records: dict[str, dict] = {}
    queue: list[Drive] = []
    for d in drives:
        old = previous.get(d.name) or {}
        rec = {"drive": d.name, "source": d.source, "run_dir": str(out / d.name),
               "status": "waiting", "reason": "", "attempts": int(old.get("attempts", 0)),
               "wall_s": float(old.get("wall_s") or 0.0),
               "node_id": old.get("node_id", ""), "node_ip": old.get("node_ip", "")}
        summary = drive_summary(out / d.name)
        if summary.get("run_status") == "complete" and not overwrite:
            # Visible from here (a shared folder or this machine): skip without a task.
            rec.update(summary, status="complete", skipped=True)
        else:
            if overwrite:
                rec.update(wall_s=0.0, attempts=0)
            queue.append(d)
        records[d.name] = rec
    skipped = len(drives) - len(queue)

    task = ray.remote(run_drive).options(num_cpus=cpus_per_run, num_gpus=gpus_per_run,
                                         max_retries=0, retry_exceptions=False)
    stop = ray.remote(_StopFlag).options(num_cpus=0).remote() if queue else None
    threads = max(1, math.ceil(cpus_per_run))
    running: dict = {}  # ObjectRef -> Drive
    hits = {"n": 0}

    def on_sigint(signum, frame):
        hits["n"] += 1
        if hits["n"] > 1:
            raise KeyboardInterrupt

    old_handler = signal.signal(signal.SIGINT, on_sigint)
    stopping = False
    code = 0
    if skipped:
        console.print(f"{skipped} of {len(drives)} drives already complete in {out}: skipped")
    progress = _Progress(console, len(drives), n)

    def counts():
        done = sum(r["status"] == "complete" for r in records.values())
        failed = sum(r["status"] == "failed" for r in records.values())
        partial = sum(r["status"] == "partial" for r in records.values())
        return done, len(running), failed, partial, len(queue)

    def finish(d: Drive, result: dict) -> None:
        rec = records[d.name]
        wall_before = rec.get("wall_s", 0.0)
        if result.get("skipped"):
            rec.update(result)
            return
        rec.update(result)
        rec["wall_s"] = wall_before + float(result.get("wall_s") or 0.0)
        if result.get("status") != "waiting":
            rec["attempts"] = rec.get("attempts", 0) + 1
        if rec["status"] == "complete":
            progress.walls.append(float(result.get("wall_s") or 0.0))

    try:
        with progress:
            progress.update(*counts())
            while queue or running:
                if hits["n"] and not stopping:
                    stopping = True
                    progress.print("stopping: running drives finish their current frame and "
                                   "are saved as partial (Ctrl-C again to stop at once)")
                    stop.set.remote()
                while queue and len(running) < n and not stopping:
                    d = queue.pop(0)
                    ref = task.remote(d, str(out), run_options, resume_options, overwrite,
                                      threads, stop)
                    running[ref] = d
                    records[d.name]["status"] = "running"
                if stopping:
                    for d in queue:
                        records[d.name].update(status="waiting",
                                               reason="not started (batch interrupted)")
                    queue.clear()
                progress.update(*counts())
                if not running:
                    break
                ready, _ = ray.wait(list(running), num_returns=1, timeout=_POLL_S)
                for ref in ready:
                    d = running.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        result = _lost(exc, d, out)
                    finish(d, result)
                    progress.print(_describe(records[d.name]))
                    header["wall_s"] = time.perf_counter() - t_start
                    write_reports(out, drives, records, header)
                progress.update(*counts())
    except KeyboardInterrupt:
        stopping = True
        console.print("stopping at once: the running drives are cancelled")
        for ref, d in running.items():
            ray.cancel(ref, force=True)
            records[d.name].update(status="partial", reason="cancelled (second Ctrl-C)",
                                   **{k: v for k, v in drive_summary(out / d.name).items()
                                      if k in ("frames", "frames_planned")})
        running.clear()
    finally:
        signal.signal(signal.SIGINT, old_handler)
    header["wall_s"] = time.perf_counter() - t_start
    write_reports(out, drives, records, header)
    statuses = [r["status"] for r in records.values()]
    if merge_recordings:
        _merge_recordings(out, drives, records, console)
    summary = ", ".join(f"{statuses.count(s)} {s}" for s in
                        ("complete", "partial", "failed", "waiting") if statuses.count(s))
    console.print(f"tsmap batch: {summary} in {header['wall_s']:.1f} s; {out / 'batch.csv'}, "
                  f"{out / 'batch.md'}")
    if stopping:
        code = 130
        console.print(f"resume with the same command (or: tsmap batch ... --out {out})")
    elif any(s != "complete" for s in statuses):
        code = 1
    return code


def _lost(exc: Exception, d: Drive, out: Path) -> dict:
    """The row of a drive whose task itself failed: its worker died or was killed."""
    name = type(exc).__name__
    text = str(exc).strip().splitlines()
    detail = next((line.strip() for line in text if line.strip()), "")
    if name == "OutOfMemoryError":
        reason = "worker killed by Ray's memory monitor (out of memory)"
    elif name in ("WorkerCrashedError", "NodeDiedError", "ActorDiedError",
                  "ObjectLostError", "OwnerDiedError", "LocalRayletDiedError"):
        reason = f"lost worker ({name})"
    else:
        reason = f"task failed ({name}: {detail[:160]})"
    summary = drive_summary(out / d.name)
    return {**{k: v for k, v in summary.items() if k != "run_status"}, "status": "failed",
            "reason": reason, "wall_s": 0.0, "node_id": "", "node_ip": ""}
