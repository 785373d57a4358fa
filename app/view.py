"""``tsmap view RUN_DIR``: a saved run's recording in the web viewer (served on localhost)
or the desktop viewer."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

from tsmap.core import OutputError, ViewerError

from .runfolder import MANIFEST, is_run_dir

RECORDING = "recording.rrd"


def find_recording(run_dir: Path) -> Path:
    """The .rrd of the run folder ``run_dir``; OutputError (one line, exit 2) when it is not
    a run folder or holds no recording."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise OutputError(f"{run_dir}: no such run folder")
    if not is_run_dir(run_dir):
        raise OutputError(f"{run_dir}: not a tsmap run folder (no {MANIFEST})")
    path = run_dir / RECORDING
    if not path.is_file():
        raise OutputError(f"{run_dir}: the run has no recording ({RECORDING}); record one "
                          "with `tsmap run ... --viewer save`")
    return path


def serve(run_dir: Path, web_port: int, grpc_port: int, say, seconds: float = math.inf) -> None:
    """Serve the run's recording with the web viewer until Ctrl-C (or ``seconds``);
    ``say(url)`` is told the address to open once it is up."""
    from tsmap.viewers.serve import serve_recording, wait_for_interrupt

    rec, url = serve_recording(find_recording(run_dir), grpc_port=grpc_port,
                               web_port=web_port)
    try:
        say(url)
        wait_for_interrupt(seconds)
    finally:
        rec.disconnect()


def spawn(run_dir: Path) -> subprocess.Popen:
    """Open the run's recording in the desktop viewer (its own process, left running)."""
    from tsmap.viewers.network import find_viewer_executable

    path = find_recording(run_dir)
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ViewerError("cannot open the Rerun desktop viewer: no display "
                          "(DISPLAY/WAYLAND_DISPLAY unset); use `tsmap view --serve`")
    exe = find_viewer_executable()
    if exe is None:
        raise ViewerError("cannot open the Rerun desktop viewer: no `rerun` executable on PATH "
                          "(it comes with rerun-sdk)")
    return subprocess.Popen([exe, str(path)], stdin=subprocess.DEVNULL,
                            start_new_session=True)
