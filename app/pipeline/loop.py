"""The run loop: a new run or a resumed one, frame after frame, checkpoints, interruption,
crashes, and the files and report at the end."""

from __future__ import annotations

import dataclasses
import signal
import time
from pathlib import Path

from tsmap.core import OutputError, TsmapError
from tsmap.core.geometry import invert, relative_pose

from ..config import AppConfig, from_dict, load_yaml
from ..io import write_text
from ..runfolder import (
    CRASH_LOG,
    RunFailed,
    RunManifest,
    is_run_dir,
    now_iso,
    prepare_run_dir,
    update_latest_link,
)
from . import resume
from .depth_ahead import DepthAhead
from .outputs import restore_saved, save_progress
from .step import MappingRun, make_viewer, rss_mib
from .summary import RunSummary, final_eval, print_summary


class _Interrupt:
    """SIGINT/SIGTERM set a flag; the loop finishes the frame, saves, and stops."""

    def __init__(self):
        self.hit = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (tests calling run_mapping)
                pass
        return self

    def _handle(self, signum, frame):
        if self.hit:  # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.hit = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _heap_trimmer():
    """A call that hands the heap's free pages back to the OS (glibc malloc_trim), or None.

    glibc raises its mmap threshold to the size of each large block freed; later blocks that
    size (images, depth, scratch grids, checkpoint copies) then come from the heap, whose
    freed pages stay resident, and a long run's resident memory saw-tooths. Trimming after
    every frame keeps it at the memory in use; its cost is recorded in each frame's
    ``write`` time.
    """
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return lambda: trim(0)


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def run_mapping(cfg: AppConfig, out: Path | None = None, overwrite: bool = False) -> RunSummary:
    """Run the pipeline on ``cfg``'s source into a new run folder."""
    from tsmap import __version__

    from ..datasets.base import check_range

    console = _console()
    run_dir = prepare_run_dir(out, overwrite, create=False)
    manifest = RunManifest(version=__version__, source=cfg.source.path, started=now_iso())
    # Everything that can fail on user input happens before the folder exists.
    run = MappingRun(cfg, run_dir, manifest, console)
    positions = check_range(len(run.sequence), cfg.source.start, cfg.source.frames,
                            cfg.source.path)
    manifest.frames_planned = [int(p) for p in positions]
    prepare_run_dir(run_dir, overwrite, create=True)
    write_text(run_dir / "config.yaml", cfg.to_yaml())
    for name, text in run.sequence.run_files().items():
        write_text(run_dir / name, text)
    manifest.save(run_dir)
    if out is None:
        update_latest_link(run_dir)
    return _loop(run, start_at=0)


def resume_run(run_dir: Path, viewer: str | None = None,
               viewer_url: str | None = None) -> RunSummary:
    """Continue a partial run from its last saved state."""
    run_dir = Path(run_dir)
    if not is_run_dir(run_dir):
        raise OutputError(f"{run_dir}: not a tsmap run folder (no run.json); nothing to resume")
    manifest = RunManifest.load(run_dir)
    if manifest.status == "complete":
        raise OutputError(f"{run_dir}: run is already complete; nothing to resume")
    cfg = from_dict(AppConfig, load_yaml(run_dir / "config.yaml"))
    if viewer is not None:
        cfg.viewer.kind = viewer
    if viewer_url is not None:
        cfg.viewer.rerun = dataclasses.replace(cfg.viewer.rerun, url=viewer_url)
    console = _console()
    run = MappingRun(cfg, run_dir, manifest, console)
    done = restore_saved(run)
    manifest.status = "running"
    exact = resume.restore(run, done)
    how = ("the pose source's saved state restored" if exact else
           "the pose source re-started on the last saved frame")
    manifest.note = f"resumed at planned frame {done} ({how})"
    console.print(f"resuming {run_dir} after {done} of {len(manifest.frames_planned)} frames "
                  f"({how})")
    if done > 0 and run.records and (not exact or run.estimator.stateful):
        _warm_up(run, done, exact)
    return _loop(run, start_at=done)


def _warm_up(run: MappingRun, done: int, exact: bool) -> None:
    """Warm the network (and a pose source without saved state) on the last saved frame;
    a re-started source's output is mapped onto the saved pose so the trajectory continues
    seamlessly. A restored source returns its saved pose for that frame."""
    last = run.records[-1]
    if not exact and last.disparity_offset_px and run.cfg.depth.disparity_offset_px is None:
        # A re-started source (KISS-ICP, VO) would start from the configured offset.
        run.pose.continue_with_offset(last.disparity_offset_px)
    if run.adapter is not None:
        run.adapter.paused = True  # that frame was adapted on already
    warm = run.step(run.manifest.frames_planned[done - 1], fuse_allowed=False)
    if run.adapter is not None:
        run.adapter.paused = False
    if not exact:
        if warm is not None:
            run.world_from_source = last.world_from_cam @ invert(warm.world_from_cam)
        run.prev_world_from_cam = last.world_from_cam
        planned = run.manifest.frames_planned
        before = run.records[-2] if len(run.records) >= 2 else None
        if (before is not None and done >= 2 and last.position == planned[done - 1]
                and before.position == planned[done - 2]):
            # The step between the last two planned frames (none skipped): relative, so the
            # same in the run's world and in the re-started source's.
            run.pose.continue_with_motion(relative_pose(last.world_from_cam,
                                                        before.world_from_cam))


def _write_crash_log(run: MappingRun, error: BaseException, position: int | None,
                     also: BaseException | None) -> Path | None:
    """The traceback (and what the run was doing) in <run>/crash.log; None if unwritable."""
    import platform
    import sys
    import traceback

    from tsmap import __version__

    lines = [f"tsmap {__version__} internal error, {now_iso()}",
             f"command: {' '.join(sys.argv)}",
             f"python {platform.python_version()} on {platform.platform()}",
             f"run folder: {run.run_dir}",
             f"frame (sequence position): {position if position is not None else 'none'}",
             f"frames saved: {run.manifest.frames_done} of {len(run.manifest.frames_planned)}",
             "", *traceback.format_exception(error)]
    if also is not None and also is not error:
        lines += ["", "saving the partial run failed as well:",
                  *traceback.format_exception(also)]
    path = run.run_dir / CRASH_LOG
    try:
        write_text(path, "\n".join(line.rstrip("\n") for line in lines) + "\n")
    except (TsmapError, OSError):
        return None
    return path


def _progress(console):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn("[bold]mapping"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[fps]:.2f} fr/s"), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    return Progress(*columns, console=console, transient=False)


def _add_ms(rec, stage: str, since: float) -> None:
    """Book the time since ``since`` to ``rec``'s ``stage`` and total."""
    extra = (time.perf_counter() - since) * 1e3
    rec.timings_ms[stage] += extra
    rec.timings_ms["total"] += extra


def _frames(run: MappingRun, start_at: int, interrupt, bar, task, t_start: float) -> str:
    """Process the planned frames from ``start_at``; 'complete' or 'interrupted'."""
    cfg = run.cfg
    planned = run.manifest.frames_planned
    # The network reaches the same peak at every frame, and pages handed back after each
    # frame are faulted in again by the next forward: only the classical depth's runs,
    # whose heap saw-tooths, are trimmed.
    trim = _heap_trimmer() if run.depth_method != "temporalstereo" else None
    map_every = cfg.viewer.rerun.map_every if cfg.viewer.kind != "none" else 0
    n_new = 0
    for k in range(start_at, len(planned)):
        if interrupt.hit:
            return "interrupted"
        run.position = planned[k]
        rec = run.step(planned[k], ahead=tuple(planned[k + 1:k + 1 + DepthAhead.frames_ahead]))
        if rec is not None:
            run.records.append(rec)
        n_new += 1
        if map_every and rec is not None and len(run.records) % map_every == 0:
            # The live map (the thinned route plus the grid: a cost that does not grow with
            # the route) is part of the viewer's cost of this frame.
            a = time.perf_counter()
            cloud = run.tsdf.extract_preview_cloud()
            run.viewer.log_map(cloud.points, cloud.colors, rec.index)
            _add_ms(rec, "viewer", a)
        resume.remember(run)
        if trim is not None and rec is not None:
            a = time.perf_counter()
            trim()
            _add_ms(rec, "write", a)
            rec.rss_mib = rss_mib()  # after the trim: the memory in use
        run.position = None  # the frame is complete: a later failure is not its own
        if cfg.pipeline.checkpoint_every and (k + 1) % cfg.pipeline.checkpoint_every == 0:
            save_progress(run, final=False)
            resume.write(run, complete=False)
            if run.fusion_error is not None:
                raise run.fusion_error
        bar.update(task, advance=1, fps=n_new / (time.perf_counter() - t_start))
    return "interrupted" if interrupt.hit else "complete"


def _loop(run: MappingRun, start_at: int) -> RunSummary:
    cfg, console, manifest = run.cfg, run.console, run.manifest
    planned = manifest.frames_planned
    error: BaseException | None = None
    run.viewer = make_viewer(cfg, run.run_dir, run.sequence.calib, console)
    precision = f" ({manifest.precision})" if manifest.precision else ""
    console.print(f"tsmap: {run.sequence.format} source {cfg.source.path} | "
                  f"{len(planned)} frames | pose {cfg.pose.source} | depth {run.depth_method}"
                  f"{precision} | run folder {run.run_dir}")
    t_start = time.perf_counter()
    run.position = None
    try:
        with _Interrupt() as interrupt, _progress(console) as bar:
            task = bar.add_task("map", total=len(planned), completed=start_at, fps=0.0)
            status = _frames(run, start_at, interrupt, bar, task, t_start)
    except KeyboardInterrupt:
        status = "interrupted"
    except Exception as exc:  # a crash (or a user error) mid-run still saves what was computed
        status = "failed"
        error = exc
    finally:
        run.close_workers()
        manifest.mapping_s = round(manifest.mapping_s + time.perf_counter() - t_start, 3)
    manifest.status = "complete" if status == "complete" else "partial"
    manifest.finished = now_iso()
    serve_s = _serve_after_s(run) if status == "complete" else 0.0
    files: list[str] = []
    save_error: BaseException | None = None
    try:
        files = save_progress(run, final=True)
        if run.fusion_error is not None and error is None:
            status, error = "failed", run.fusion_error
        resume.write(run, complete=status == "complete")
    except Exception as exc:
        save_error = exc
    finally:
        try:
            # A served run stays up after the summary, for a browser opened late.
            run.viewer.finish() if serve_s > 0 else run.viewer.close()
        except Exception as exc:
            save_error = save_error or exc
    if (run.run_dir / "recording.rrd").is_file():
        files.append("recording.rrd")
    if cfg.pipeline.save_disparity:
        files.append("disparity/")
    metrics = {}
    eval_error: BaseException | None = None
    if status == "complete" and save_error is None:
        try:
            metrics = final_eval(run, console)
        except Exception as exc:  # a bug in the metrics: the complete map stays complete
            eval_error = exc
    manifest.save(run.run_dir)
    if serve_s > 0 and (error is not None or save_error is not None or eval_error is not None):
        run.viewer.close()  # the run failed after all: nothing to keep serving
    if eval_error is not None:
        crash_log = _write_crash_log(run, eval_error, None, None)
        raise RunFailed(run.run_dir, None, manifest.frames_done, crash_log, eval_error,
                        evaluating=True) from eval_error
    if isinstance(error, TsmapError):
        raise error  # bad input met mid-run: one line and exit 2; the partial run is saved
    if error is None and save_error is not None:
        if isinstance(save_error, TsmapError):
            raise save_error
        error, save_error = save_error, None
    if error is not None:
        # The frame whose depth the map could not take, not the one after it.
        position = run.fusion_failed_at if error is run.fusion_error else run.position
        crash_log = _write_crash_log(run, error, position, save_error)
        raise RunFailed(run.run_dir, position, manifest.frames_done, crash_log,
                        error) from error
    summary = RunSummary(run_dir=run.run_dir, status=status, frames=len(run.records),
                         files=files, metrics=metrics)
    print_summary(run, summary, time.perf_counter() - t_start, console,
                  mapping=(manifest.mapping_s, len(planned) - start_at) if start_at == 0
                  else None)
    if serve_s > 0:
        _keep_serving(run, serve_s)
    return summary


def _serve_after_s(run: MappingRun) -> float:
    """How long the run's viewer keeps serving after the run: serve mode only."""
    if run.cfg.viewer.kind != "serve" or not run.viewer.web_url:
        return 0.0  # not serving (or fell back to save)
    from tsmap.viewers.serve import serve_after_run_s

    return serve_after_run_s(run.viewer.config)


def _keep_serving(run: MappingRun, seconds: float) -> None:
    """Serve the finished run (its folder is complete, its summary printed) for ``seconds``
    or until Ctrl-C, which ends it as a normal exit: the run was complete."""
    import math
    import sys

    from tsmap.viewers.serve import wait_for_interrupt

    until = "until Ctrl-C" if math.isinf(seconds) else f"for {seconds:g} s or until Ctrl-C"
    # One unwrapped line (the console wraps at its width), for people and scripts alike.
    print(f"tsmap: the viewer keeps serving {run.viewer.web_url} {until}", file=sys.stderr,
          flush=True)
    try:
        wait_for_interrupt(seconds)
    finally:
        run.viewer.close()
