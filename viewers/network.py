"""Where a live Rerun viewer is: local ports, gRPC URLs, the desktop viewer's executable.

Light on purpose (standard library only), for the viewer and the tests that start one.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
from pathlib import Path
from urllib.parse import urlsplit

from tsmap.core import ViewerError

from .base import DEFAULT_CONNECT_URL


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
        return True


def port_answers(host: str, port: int, timeout_s: float) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def parse_grpc_url(url: str) -> tuple[str, int]:
    """(host, port) of a rerun gRPC URL; ViewerError when it is not one."""
    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise ViewerError(
            f"viewer URL {url!r} is not a Rerun gRPC URL "
            f"(expected e.g. {DEFAULT_CONNECT_URL})"
        )
    try:
        port = parts.port
    except ValueError:
        raise ViewerError(f"viewer URL {url!r} has an invalid port") from None
    if port is None:
        port = 80 if parts.scheme == "rerun+http" else 443
    return parts.hostname, port


def find_viewer_executable() -> str | None:
    found = shutil.which("rerun")
    if found:
        return found
    # The rerun-sdk wheel installs the viewer next to the interpreter of its venv, which is
    # not on PATH when the venv is used without activating it.
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
