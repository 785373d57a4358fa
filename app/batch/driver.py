"""The batch's driver: joins or starts the Ray cluster, hands one task per drive to it, and
keeps batch.csv / batch.md / batch.json up to date as drives end.

Ray is imported only here, and only when a batch starts: ``tsmap run`` never imports it.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tsmap.core import ConfigError, OutputError, TsmapError

from .child import POLL_S, StopFlag, run_drive
from .report import describe, drive_summary, load_state, write_reports
from .sources import Drive

RAY_MISSING = ("tsmap batch needs Ray, which is not installed: pip install 'tsmap[batch]' "
               "(or pip install ray)")
JOIN_TIMEOUT_S = 5.0
"""How long a cluster address may take to accept a connection before the batch gives up
(Ray's own attempts take many minutes against an address where nothing listens)."""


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


def _local_gpus() -> int:
    try:
        import torch

        return torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:
        return 0


def default_workers(cpus: float, gpus: float, cpus_per_run: float, gpus_per_run: float) -> int:
    """Concurrent drives that fit: CPU threads per drive times drives at most ``cpus``
    (and one share of ``gpus_per_run`` per drive where drives use GPUs)."""
    n = max(1, int(cpus // max(cpus_per_run, 1e-9)))
    if gpus_per_run > 0:
        n = min(n, max(1, int(gpus // gpus_per_run)))
    return n


def _check_options(workers: int | None, cpus_per_run: float, gpus_per_run: float) -> None:
    if not (math.isfinite(cpus_per_run) and cpus_per_run > 0):
        raise ConfigError(f"--cpus-per-run {cpus_per_run} must be positive")
    if not (math.isfinite(gpus_per_run) and gpus_per_run >= 0):
        raise ConfigError(f"--gpus-per-run {gpus_per_run} must not be negative")
    if workers is not None and workers <= 0:
        raise ConfigError(f"--workers {workers} must be a positive number of drives")


def _check_out(out: Path) -> None:
    """An OutputError where the batch folder cannot be made; nothing is made here (that
    waits until the cluster is there)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{out}: cannot be made ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: cannot be made ({parent} is not writable)")


def _probe(address: str, named: str) -> None:
    """A TsmapError at once where nothing accepts a connection at ``address`` (host:port,
    or ray://host:port); addresses Ray resolves itself ('auto', 'local') pass."""
    import socket

    target = address.split("://", 1)[-1]
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=JOIN_TIMEOUT_S).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise TsmapError(f"{named} {address}: cannot join the Ray cluster (nothing answers "
                         f"there: {why})") from None


def _join(ray, address: str, named: str) -> None:
    _probe(address, named)
    try:
        ray.init(address=address, logging_level="error", log_to_driver=False)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise TsmapError(f"{named} {address}: cannot join the Ray cluster "
                         f"({str(exc).splitlines()[0] if str(exc) else exc})") from None


def run_batch(drives: list[Drive], out: Path, run_options: list[list[str]],
              resume_options: list[str], *, overwrite: bool = False,
              workers: int | None = None, cpus_per_run: float = 1.0,
              gpus_per_run: float = 0.0, address: str | None = None,
              merge_recordings: bool = False, console=None, command: str = "",
              run_command: list[str] | None = None) -> int:
    """Run every drive; returns the exit code (0 all complete, 1 some failed, 130 stopped).

    ``run_options``: the ``tsmap run`` options, each as [flag, value...]; ``resume_options``
    those a resumed drive takes (the viewer's). ``address``: a running cluster to join
    (else RAY_ADDRESS; else a local cluster is started and shut down at the end).
    ``command``: the batch's command line, for batch.md. ``run_command``: what each task
    runs instead of ``tsmap run`` (given the same arguments; default: the worker's own
    ``python -m tsmap.app.cli run``).

    Bad options, an address that cannot be joined and a local cluster without the GPUs
    asked for are TsmapErrors raised before the batch folder is made.
    """
    if console is None:
        from rich.console import Console

        console = Console(stderr=True, highlight=False)
    _check_options(workers, cpus_per_run, gpus_per_run)
    ray = _import_ray()
    out = Path(out).expanduser().resolve()
    _check_out(out)

    named = "--address" if address else "RAY_ADDRESS"
    address = address or os.environ.get("RAY_ADDRESS") or None
    t_start = time.perf_counter()
    if address:
        _join(ray, address, named)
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
    try:
        gpus = ray.cluster_resources().get("GPU", 0.0)
        if not address and gpus_per_run > gpus:
            # No task could ever be scheduled: the batch would wait for ever.
            raise ConfigError(f"--gpus-per-run {gpus_per_run}: this machine has "
                              f"{gpus:g} GPUs")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{out}: cannot make the batch folder ({exc.strerror})") from None
        header = {"command": command, "cluster": cluster, "workers": n,
                  "cpus_per_run": cpus_per_run, "gpus_per_run": gpus_per_run, "wall_s": 0.0}
        return _drive_loop(ray, drives, out, run_options, resume_options, overwrite, n,
                           cpus_per_run, gpus_per_run, load_state(out), header, console,
                           t_start, merge_recordings, run_command)
    finally:
        ray.shutdown()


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
        last = ((res.stderr or res.stdout).strip().splitlines() or [""])[-1]
        console.print(f"[yellow]merging the recordings failed: {last}[/yellow]")
    else:
        console.print(f"{len(files)} recordings (one recording id per drive) in {target}: "
                      f"rerun {target}")


def _drive_loop(ray, drives, out, run_options, resume_options, overwrite, n, cpus_per_run,
                gpus_per_run, previous, header, console, t_start, merge_recordings,
                run_command) -> int:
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
    stop = ray.remote(StopFlag).options(num_cpus=0).remote() if queue else None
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
                                      threads, stop, run_command)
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
                ready, _ = ray.wait(list(running), num_returns=1, timeout=POLL_S)
                for ref in ready:
                    d = running[ref]
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        result = _lost(exc, d, out)
                    finish(d, result)
                    del running[ref]
                    progress.print(describe(records[d.name]))
                    header["wall_s"] = time.perf_counter() - t_start
                    write_reports(out, drives, records, header)
                progress.update(*counts())
    except KeyboardInterrupt:
        stopping = True
        console.print("stopping at once: the running drives are cancelled")
        for ref in running:
            ray.cancel(ref, force=True)
        running.clear()
        # Every drive still marked running, also one whose result was being read when the
        # second Ctrl-C came.
        for d in drives:
            if records[d.name]["status"] == "running":
                records[d.name].update(status="partial", reason="cancelled (second Ctrl-C)",
                                       **{k: v for k, v in drive_summary(out / d.name).items()
                                          if k in ("frames", "frames_planned")})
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


_LOST = ("WorkerCrashedError", "NodeDiedError", "ActorDiedError", "ObjectLostError",
         "OwnerDiedError", "LocalRayletDiedError")
"""Ray's errors for a task whose worker, node or owner went away."""


def _lost(exc: Exception, d: Drive, out: Path) -> dict:
    """The row of a drive whose task itself failed: its worker died or was killed, or the
    task body raised (its own exception is named then)."""
    name = type(exc).__name__
    cause = getattr(exc, "cause", None)  # RayTaskError: what the task body raised
    if isinstance(cause, BaseException):
        name, text = type(cause).__name__, str(cause)
    else:
        text = str(exc)
    detail = next((line.strip() for line in text.strip().splitlines() if line.strip()), "")
    if name == "OutOfMemoryError":
        reason = "worker killed by Ray's memory monitor (out of memory)"
    elif name in _LOST:
        reason = f"lost worker ({name})"
    else:
        reason = f"task failed ({name}: {detail[:160]})"
    summary = drive_summary(out / d.name)
    return {**{k: v for k, v in summary.items() if k != "run_status"}, "status": "failed",
            "reason": reason, "wall_s": 0.0, "node_id": "", "node_ip": ""}
