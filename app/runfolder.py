"""Run folders: creation rules, the run manifest, and ``runs/latest``.

A folder is a tsmap run when it holds ``run.json`` (the manifest). Rules: a new folder is
created; an existing tsmap run is reused only with --overwrite or --resume; an existing
folder that is not a run (someone's files) is refused unless --overwrite, and even then
only tsmap's own file names are written, nothing else in it is touched.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from tsmap.core import OutputError

from .io import write_json

MANIFEST = "run.json"
CRASH_LOG = "crash.log"
RESUME_STATE = "resume_state.npz"
RUN_FILES = (
    "config.yaml", "poses_kitti.txt", "poses_tum.txt", "cloud.ply", "mesh.ply", "tsdf.npz",
    "timings.csv", "metrics.json", "recording.rrd", "frames.csv", "report.md", CRASH_LOG,
    RESUME_STATE,
    "rectified_calib.yaml",
)


@dataclass
class RunManifest:
    """What ``run.json`` records: enough to report on and to resume a run."""

    version: str
    source: str
    status: str = "running"
    """running | partial (interrupted or failed, resumable) | complete."""
    started: str = ""
    finished: str = ""
    frames_planned: list[int] = field(default_factory=list)
    """Sequence positions the run covers, in order."""
    frames_done: int = 0
    """How many of frames_planned are fused and saved (the resume point)."""
    skipped: list[dict] = field(default_factory=list)
    """Frames that could not be read: {"index": i, "reason": "..."}."""
    note: str = ""
    depth: str = ""
    """The depth method that ran (``--depth auto`` resolved)."""
    weights: str = ""
    """The network weights file it ran with (empty for SGBM and ground truth)."""
    precision: str = ""
    """The network's precision (fp32 / bf16, ``--precision auto`` resolved; empty for SGBM
    and ground truth)."""
    allocator: str = ""
    """The process's memory allocator settings: 'tuned' (tsmap's, core/allocator.py) or
    'system' (``TSMAP_ALLOCATOR=system``, or a C library without mallopt)."""
    mapping_s: float = 0.0
    """Wall seconds of the frame loop (each frame's steps, the live map, checkpoints), summed
    over the run's resumes: with the frames done, the run's mapping rate."""

    def save(self, run_dir: Path) -> None:
        write_json(Path(run_dir) / MANIFEST, self.__dict__)

    @classmethod
    def load(cls, run_dir: Path) -> RunManifest:
        path = Path(run_dir) / MANIFEST
        if not path.is_file():
            raise OutputError(f"{run_dir}: not a tsmap run folder (no {MANIFEST})")
        try:
            data = json.loads(path.read_text())
            return cls(**data)
        except (json.JSONDecodeError, TypeError) as exc:
            raise OutputError(f"{path}: unreadable run manifest ({exc})") from None


class RunFailed(Exception):
    """A run stopped by an internal error (a bug, not bad input): what was computed is saved
    as a partial run, the traceback is in ``crash_log``, and ``--resume`` continues it.

    ``str()`` is the one line the CLI prints; the original exception is ``__cause__``.
    """

    exit_code = 1

    def __init__(self, run_dir: Path, position: int | None, frames_saved: int,
                 crash_log: Path | None, cause: BaseException, evaluating: bool = False):
        self.run_dir = Path(run_dir)
        self.position = position
        self.frames_saved = frames_saved
        self.crash_log = crash_log
        self.evaluating = evaluating
        what = f"{type(cause).__name__}: {cause}".splitlines()[0] if str(cause) else (
            type(cause).__name__)
        log = f"traceback in {crash_log}" if crash_log is not None else (
            "the traceback could not be written (rerun with --debug to see it)")
        if evaluating:
            # The map is complete and saved; only the metrics after it failed.
            super().__init__(
                f"internal error in the evaluation ({what}); the run is complete in "
                f"{self.run_dir}; {log}; retry with: tsmap eval {self.run_dir}")
            return
        where = "" if position is None else f" at frame {position}"
        super().__init__(
            f"internal error{where} ({what}); {frames_saved} frames saved, run marked partial "
            f"in {self.run_dir}; {log}; continue with: tsmap run --resume {self.run_dir}")


def is_run_dir(path: Path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def default_run_dir(root: Path = Path("runs")) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = root / stamp
    n = 1
    while path.exists():
        n += 1
        path = root / f"{stamp}-{n}"
    return path


def prepare_run_dir(out: Path | None, overwrite: bool, create: bool = True) -> Path:
    """The folder a new run writes to, after applying the rules above.

    With ``create=False`` only the rules are checked, so a run that fails to start (bad
    source, bad weights) leaves nothing behind; call again with ``create=True`` to make it.
    """
    run_dir = Path(out) if out is not None else default_run_dir()
    if run_dir.exists():
        if not run_dir.is_dir():
            raise OutputError(f"{run_dir}: exists and is not a folder")
        if any(run_dir.iterdir()) and not overwrite:
            what = "a previous tsmap run" if is_run_dir(run_dir) else "not a tsmap run"
            raise OutputError(
                f"{run_dir}: folder exists and is {what}; pass --overwrite to write into it "
                f"or choose another --out"
            )
        if create and overwrite and is_run_dir(run_dir):
            # Stale per-frame outputs of the old run would mix with the new ones.
            for sub in ("disparity",):
                d = run_dir / sub
                if d.is_dir():
                    for f in d.glob("*.png"):
                        f.unlink()
    if not create:
        return run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    if not os.access(run_dir, os.W_OK):
        raise OutputError(f"{run_dir}: folder is not writable")
    return run_dir


def update_latest_link(run_dir: Path) -> None:
    """Point ``<parent>/latest`` at ``run_dir`` when the parent is a runs/ folder we manage."""
    run_dir = Path(run_dir).resolve()
    link = run_dir.parent / "latest"
    if link.exists() and not link.is_symlink():
        return  # a real file or folder called latest belongs to the user
    tmp = run_dir.parent / ".latest.tmp"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(run_dir.name)
        os.replace(tmp, link)
    except OSError:
        pass


def now_iso() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")
