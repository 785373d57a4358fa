"""One drive on a worker: ``tsmap run`` in a child process, watched and summed up in a row.

The child runs in a session of its own, so a crash or an OOM kill of one drive cannot take
its worker (or any other drive) down, and the child's own Ctrl-C handling (finish the frame,
save, mark the run partial) is the batch's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .report import LOG_DIR, drive_summary
from .sources import Drive

POLL_S = 0.5
"""How often a running drive asks the batch's stop flag (seconds)."""


def run_command() -> list[str]:
    """``tsmap run`` as this worker starts it: its own Python, so any node runs its own
    installation."""
    return [sys.executable, "-m", "tsmap.app.cli", "run"]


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
    lines = [line.strip() for line in log_tail.splitlines() if line.strip()]
    for line in reversed(lines):
        if line.startswith("tsmap: error: "):
            return line[len("tsmap: error: "):]
        if line.startswith("tsmap: "):
            return line[len("tsmap: "):]
    if "Traceback (most recent call last):" in lines:
        # Python died before tsmap's own error handling (an import failed, say): the
        # exception's line says why.
        return f"tsmap run exited with code {returncode}: {lines[-1][:200]}"
    return f"tsmap run exited with code {returncode}"


def _tail(path: Path, nbytes: int = 8192) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - nbytes))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def _node() -> dict:
    try:
        import ray

        ctx = ray.get_runtime_context()
        return {"node_id": ctx.get_node_id(), "node_ip": ray.util.get_node_ip_address()}
    except Exception:  # outside Ray (tests call the task body directly)
        import socket

        return {"node_id": "", "node_ip": socket.gethostname()}




def run_drive(drive: Drive, out: str, run_options: list[list[str]], resume_options: list[str],
              overwrite: bool, threads: int, stop=None, command: list[str] | None = None) -> dict:
    """The body of a drive's Ray task: run (or resume, or skip) ``tsmap run`` for it.

    ``stop`` is the batch's stop flag (a StopFlag actor handle): while the child runs it is
    asked every POLL_S; when set, the child gets SIGINT, finishes its frame, saves and exits
    as partial. A KeyboardInterrupt in this process (ray.cancel, a Ctrl-C that reached the
    worker) does the same. ``command`` replaces ``tsmap run`` (default: :func:`run_command`)
    and is given the same arguments. Returns the drive's row (status, reason, node, wall
    time, ...).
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
    if stop is not None and stop_set(stop):
        return {**result, "status": "waiting", "reason": "not started (batch interrupted)",
                "wall_s": 0.0}
    cmd = list(command or run_command())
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
                if not interrupted and stop is not None and stop_set(stop):
                    interrupted = True
                    proc.send_signal(signal.SIGINT)
                time.sleep(POLL_S)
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


def stop_set(stop) -> bool:
    """Whether the batch asked its drives to stop (also when the batch itself is gone)."""
    import ray

    try:
        return bool(ray.get(stop.is_set.remote(), timeout=10))
    except Exception:  # the driver (and its flag) is gone: stop as after a Ctrl-C
        return True


class StopFlag:
    """The batch's stop flag, an actor every drive task polls."""

    def __init__(self):
        self.value = False

    def set(self) -> None:
        self.value = True

    def is_set(self) -> bool:
        return self.value
