"""Serving past a run: how long serve mode stays up after a complete run, the wait for
Ctrl-C, and a saved recording served again (``tsmap view``)."""

from __future__ import annotations

import math
import sys
import time
import uuid
import warnings
from pathlib import Path
from typing import Any
from urllib.parse import quote

from tsmap.core import ViewerError

from .base import RerunConfig
from .network import free_port, port_is_free
from .rerun_viewer import APPLICATION_ID, build_blueprint

__all__ = ["serve_after_run_s", "serve_recording", "wait_for_interrupt"]


def serve_after_run_s(config: RerunConfig) -> float:
    """How long serve mode keeps serving after a complete run (``serve_after_s``; None: until
    Ctrl-C when stdin and stdout are terminals, else 0, so a script or CI never waits)."""
    if config.serve_after_s is not None:
        return float(config.serve_after_s)
    interactive = sys.stdin is not None and sys.stdin.isatty() and sys.stdout.isatty()
    return math.inf if interactive else 0.0


def wait_for_interrupt(seconds: float) -> bool:
    """Block for ``seconds`` (inf: forever) or until SIGINT/SIGTERM; True when a signal ended
    it. The handlers are its own for the wait (an inherited SIG_IGN would make Ctrl-C a
    no-op) and the previous ones come back after it."""
    import signal
    import threading

    hit = threading.Event()
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, lambda *_: hit.set())
        except ValueError:  # not the main thread: only the deadline ends the wait
            pass
    try:
        deadline = time.monotonic() + seconds
        # Short waits: a signal handler runs in the main thread between them.
        while not hit.is_set() and time.monotonic() < deadline:
            hit.wait(min(0.5, max(0.0, deadline - time.monotonic())))
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return hit.is_set()


def serve_recording(path: Path, grpc_port: int = 0, web_port: int = 0) -> tuple[Any, str]:
    """Serve the saved recording ``path`` (an .rrd) on 127.0.0.1: a gRPC server holding all
    of it and the web viewer. Returns (the recording stream, which keeps the server up until
    its disconnect(); the web viewer's address with the gRPC URL in it)."""
    import rerun as rr
    from rerun.chunk import RrdReader

    grpc_port = grpc_port or free_port()
    web_port = web_port or free_port()
    for name, port in (("gRPC", grpc_port), ("web viewer", web_port)):
        if not port_is_free(port):
            raise ViewerError(f"port {port} for the Rerun {name} is already in use")
    try:
        with warnings.catch_warnings():
            # A file without its footer (a run killed while recording) is read by a full
            # scan; its warning would say nothing the user can act on.
            warnings.simplefilter("ignore")
            reader = RrdReader(str(path))
        if not reader.recordings():
            raise ViewerError(f"{path}: the .rrd file holds no recording")
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        # The saved layout is tsmap's default blueprint, so it is sent afresh here.
        uri = rec.serve_grpc(grpc_port=grpc_port, default_blueprint=build_blueprint())
        # Memory: a 450-frame KITTI drive records to ~45 MB, far below the server's 1 GiB.
        rec.send_chunks(reader.stream())
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    except ViewerError:
        raise
    except Exception as exc:  # rerun raises plain errors on a file it cannot read
        raise ViewerError(f"{path}: cannot serve the recording: {exc}".splitlines()[0]) from exc
    return rec, f"http://127.0.0.1:{web_port}/?url={quote(uri, safe='')}"
