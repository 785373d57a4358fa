"""Atomic file writes, shared by every room that writes user-facing files.

A file is written under a temporary name in its own folder, flushed to disk, then renamed
over the destination, so an interrupted write leaves either the old file or the new one,
never half of one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import OutputError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    The temporary name keeps the suffix, so writers that infer the format from it
    (``np.savez``, ``cv2.imwrite``, matplotlib) still work. Failing to create it raises
    OutputError naming the destination.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix,
                                   dir=path.parent)
    except OSError as err:
        raise OutputError(f"{path}: cannot write there ({err.strerror or err})") from err
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write(path: str | os.PathLike, write: Callable, binary: bool = True) -> Path:
    """Call ``write(fileobj)`` on a temporary file, fsync it, then rename it onto ``path``."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp, open(tmp, "wb" if binary else "w") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as err:  # disk full, permissions changed mid-write, ...
        raise OutputError(f"{path}: write failed ({err.strerror or err})") from err
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` atomically."""
    return atomic_write(path, lambda fh: fh.write(text), binary=False)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))
