"""Trajectory files: KITTI (12 numbers a line) and TUM (timestamp tx ty tz qx qy qz qw).

Both store world_from_cam of the left camera. KITTI writes the top 3x4 of each 4x4 row-major;
TUM writes the camera centre and the rotation as a unit quaternion (x, y, z, w order, qw >= 0).
Writes are atomic (a temporary file in the same folder, then ``os.replace``), so an
interrupted run leaves either the old file or the complete new one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tsmap.core.errors import TsmapError
from tsmap.core.geometry import orthonormalize, quaternion_from_rotation, rotation_from_quaternion
from tsmap.core.io import write_text

# 17 significant digits round-trip every float64 exactly.
_FMT = "%.17g"


def _as_poses(poses) -> np.ndarray:
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must be N x 4 x 4, got shape {T.shape}")
    return T


def _write_atomic(path: Path, text: str) -> None:
    write_text(path, text)


def _numeric_rows(path: Path, expected: tuple[int, ...], what: str) -> list[tuple[int, np.ndarray]]:
    """(line number, values) of every non-empty, non-comment line; malformed -> TsmapError."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise TsmapError(f"cannot read {what} trajectory {path}: {err.strerror or err}") from err
    rows = []
    for lineno, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.replace(",", " ").split()
        if len(parts) not in expected:
            raise TsmapError(
                f"{path}:{lineno}: expected {' or '.join(map(str, expected))} numbers "
                f"({what}), found {len(parts)}"
            )
        try:
            vals = np.array([float(p) for p in parts], dtype=np.float64)
        except ValueError as err:
            raise TsmapError(f"{path}:{lineno}: not a number in {what} line: {text!r}") from err
        if not np.all(np.isfinite(vals)):
            raise TsmapError(f"{path}:{lineno}: non-finite value in {what} line")
        rows.append((lineno, vals))
    return rows


def write_kitti(path, poses) -> None:
    """Write N x 4 x 4 world_from_cam poses as KITTI lines (3x4 row-major, 12 numbers)."""
    T = _as_poses(poses)
    lines = [" ".join(_FMT % v for v in P[:3, :4].reshape(-1)) for P in T]
    _write_atomic(Path(path), "".join(line + "\n" for line in lines))


def read_kitti(path) -> np.ndarray:
    """Read a KITTI pose file into N x 4 x 4 float64 (rotations as stored)."""
    rows = _numeric_rows(Path(path), (12,), "KITTI")
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (_, vals) in enumerate(rows):
        out[i, :3, :4] = vals.reshape(3, 4)
    return out


def write_tum(path, timestamps, poses) -> None:
    """Write TUM lines ``timestamp tx ty tz qx qy qz qw`` for N poses and N timestamps (s)."""
    T = _as_poses(poses)
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(ts) != len(T):
        raise ValueError(f"{len(ts)} timestamps for {len(T)} poses")
    lines = []
    for t, P in zip(ts, T, strict=True):
        q = quaternion_from_rotation(orthonormalize(P[:3, :3]))
        vals = [t, *P[:3, 3], *q]
        lines.append(" ".join(_FMT % v for v in vals))
    _write_atomic(Path(path), "".join(line + "\n" for line in lines))


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file: (timestamps N, world_from_cam N x 4 x 4)."""
    rows = _numeric_rows(Path(path), (8,), "TUM")
    ts = np.zeros(len(rows))
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (lineno, vals) in enumerate(rows):
        q = vals[4:8]
        if np.linalg.norm(q) < 1e-9:
            raise TsmapError(f"{path}:{lineno}: zero quaternion in TUM line")
        ts[i] = vals[0]
        out[i, :3, :3] = rotation_from_quaternion(q)
        out[i, :3, 3] = vals[1:4]
    return ts, out


def read_trajectory(path) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a KITTI or TUM file, told apart by the column count of its first data line.

    Returns (timestamps or None for KITTI, poses N x 4 x 4).
    """
    rows = _numeric_rows(Path(path), (8, 12), "KITTI or TUM")
    if not rows:
        raise TsmapError(f"{path}: no poses in trajectory file")
    if len(rows[0][1]) == 12:
        return None, read_kitti(path)
    return read_tum(path)
