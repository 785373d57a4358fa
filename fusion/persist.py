"""The map on disk: tsdf.npz, and the part files a streaming map writes its rolled-out surface to.

tsdf.npz (format 2) holds the config, the grid's blocks and attributes, the rolling radius,
the seam table, the rolled-out surface's counts and the pieces not yet in a part file, the
part folder relative to itself and, for a map that keeps its frames, the frame store's
folder (relative too), frame order and poses (framestore.py). A part file
``part_NNNNNN.npz`` holds rolled-out pieces in the same ``kept_*`` layout; tsdf.npz records
how many parts belong to its state. Format 1 (pieces kept unwelded, welded at extraction) is
read and upgraded to format 2.

Every file is written atomically (tsmap.core.io).
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import TsmapError
from tsmap.core.io import atomic_write

from .types import Mesh, PointCloud, concat_clouds, concat_meshes

FORMAT_VERSION = 2
PARTS_DIRNAME = "map_parts"
"""The folder next to tsdf.npz that a streaming map writes its rolled-out surface to."""

CLOUD_ARRAYS = ("kept_points", "kept_point_colors", "kept_point_normals")
MESH_ARRAYS = ("kept_vertices", "kept_vertex_colors", "kept_vertex_normals", "kept_triangles")


def write_npz(path, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays as an uncompressed .npz, atomically."""
    return atomic_write(Path(path), lambda fh: np.savez(fh, **arrays))


# ------------------------------------------------------------------ rolled-out pieces


def pieces_arrays(clouds: list[PointCloud], meshes: list[Mesh]) -> dict[str, np.ndarray]:
    """Cloud and mesh pieces (mesh triangles in global vertex numbers) as ``kept_*`` arrays."""
    out: dict[str, np.ndarray] = {}
    if clouds:
        c = concat_clouds(clouds)
        out.update(kept_points=c.points, kept_point_colors=c.colors)
        if c.normals is not None:
            out["kept_point_normals"] = c.normals
    if meshes:
        m = concat_meshes(meshes)
        out.update(kept_vertices=m.vertices, kept_vertex_colors=m.colors,
                   kept_triangles=m.triangles.astype(np.int64))
        if m.normals is not None:
            out["kept_vertex_normals"] = m.normals
    return out


def cloud_of(arrays: dict[str, np.ndarray]) -> PointCloud:
    """The cloud piece of ``kept_*`` arrays that hold one."""
    normals = arrays.get("kept_point_normals")
    return PointCloud(np.asarray(arrays["kept_points"], np.float32),
                      np.asarray(arrays["kept_point_colors"], np.uint8),
                      None if normals is None else np.asarray(normals, np.float32))


def mesh_of(arrays: dict[str, np.ndarray]) -> Mesh:
    """The mesh piece of ``kept_*`` arrays; without the vertex arrays (a pass that reads
    triangles only) its vertices are empty."""
    v = np.asarray(arrays.get("kept_vertices", np.zeros((0, 3), np.float32)), np.float32)
    normals = arrays.get("kept_vertex_normals")
    return Mesh(v, np.asarray(arrays.get("kept_triangles", np.zeros((0, 3), np.int64)), np.int64),
                np.asarray(arrays.get("kept_vertex_colors", np.zeros((len(v), 3), np.uint8)),
                           np.uint8),
                None if normals is None else np.asarray(normals, np.float32))


# ------------------------------------------------------------------ part files


def part_path(folder: Path, index: int) -> Path:
    return folder / f"part_{index:06d}.npz"


def remove_parts_from(folder: Path, first: int) -> None:
    """Delete the part files numbered ``first`` and up."""
    for f in folder.glob("part_*.npz"):
        stem = f.stem[len("part_"):]
        if stem.isdigit() and int(stem) >= first:
            f.unlink()


def read_part(folder: Path, index: int, names: tuple[str, ...], parts: int) -> dict:
    """The arrays ``names`` (those present) of part ``index`` of a map with ``parts`` parts."""
    path = part_path(folder, index)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in names if k in z.files}
    except (OSError, ValueError) as err:
        raise TsmapError(f"{path}: part {index} of the rolled-out map is missing or "
                         f"unreadable ({err}); the map's tsdf.npz expects {parts} parts") from err


# ------------------------------------------------------------------ tsdf.npz


@dataclass
class StoredMap:
    """The content of a tsdf.npz, in format 2's layout whatever the file's format."""

    config: dict
    """The map's TsdfConfig as a dict (as stored: fields of a newer tsmap included)."""
    keys: np.ndarray
    """Block coordinates, Kx3 int32."""
    values: dict[str, np.ndarray]
    """Each grid attribute's values of the blocks, in the order of ``keys``."""
    num_integrated: int
    rolling_radius: float | None
    parts_dir: Path | None
    """The part folder the map streams to (None: it kept its surface in memory)."""
    surface: dict[str, np.ndarray]
    """The rolled-out surface and seam arrays."""
    frames_dir: Path | None = None
    """The frame store's folder (None: the map kept no frames)."""
    frames: dict[str, np.ndarray] | None = None
    """The frame store's ``frames_*`` arrays."""


def write_map(path, config: dict, keys: np.ndarray, values: dict[str, np.ndarray],
              num_integrated: int, rolling_radius: float | None,
              surface: dict[str, np.ndarray], parts_dir: Path | None,
              frames_dir: Path | None = None,
              frames: dict[str, np.ndarray] | None = None) -> None:
    """Write a map's state as tsdf.npz (format 2), atomically; ``surface``: the rolled-out
    surface's and seam's arrays; ``frames``: the frame store's arrays, kept in
    ``frames_dir``."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(FORMAT_VERSION),
        "config_json": np.array(json.dumps(config)),
        "num_integrated": np.array(num_integrated, dtype=np.int64),
        "block_coords": keys,
        "rolling_radius": np.array(np.nan if rolling_radius is None else rolling_radius),
    }
    arrays.update({f"attr_{name}": v for name, v in values.items()})
    if parts_dir is not None:
        arrays["surface_dir"] = np.array(os.path.relpath(parts_dir, path.parent))
    arrays.update(surface)
    if frames_dir is not None:
        arrays["frames_dir"] = np.array(os.path.relpath(frames_dir, path.parent))
        arrays.update(frames or {})
    write_npz(path, arrays)


def read_map(path, attrs: tuple[str, ...]) -> StoredMap:
    """Read a tsdf.npz written by write_map (or by a format-1 tsmap) that holds the grid
    attributes ``attrs``."""
    path = Path(path)
    if not path.is_file():
        raise TsmapError(f"{path}: no such TSDF file (expected a tsdf.npz written by tsmap)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        # An empty file runs out of data (EOFError), a truncated one fails its zip index or
        # a member's inflate.
        raise TsmapError(f"{path}: not a readable .npz TSDF file ({err})") from err
    if "config_json" not in data or "block_coords" not in data:
        raise TsmapError(f"{path}: missing config_json/block_coords; expected a tsdf.npz "
                         "written by tsmap")
    version = int(data.get("format_version", 1))
    if version > FORMAT_VERSION:
        raise TsmapError(f"{path}: TSDF format {version} is newer than this tsmap reads "
                         f"({FORMAT_VERSION})")
    config = json.loads(str(data["config_json"]))
    missing = [a for a in attrs if f"attr_{a}" not in data]
    if missing:
        raise TsmapError(f"{path}: lacks attributes {missing} for weighting="
                         f"{config.get('weighting')!r}")
    radius = float(data.get("rolling_radius", np.nan))
    return StoredMap(
        config=config,
        keys=np.ascontiguousarray(data["block_coords"], dtype=np.int32).reshape(-1, 3),
        values={a: data[f"attr_{a}"] for a in attrs},
        num_integrated=int(data.get("num_integrated", 0)),
        rolling_radius=radius if math.isfinite(radius) else None,
        parts_dir=path.parent / str(data["surface_dir"]) if "surface_dir" in data else None,
        surface=data if version >= 2 else _upgrade_version1(data),
        frames_dir=path.parent / str(data["frames_dir"]) if "frames_dir" in data else None,
        frames={k: v for k, v in data.items() if k.startswith("frames_") and k != "frames_dir"},
    )


def _upgrade_version1(data: dict) -> dict:
    """Format 1 kept its rolled-out pieces unwelded (welded at extraction): weld them once,
    and count them as format 2 does (no parts, no seam)."""
    out: dict[str, np.ndarray] = {}
    n_points = n_vertices = n_triangles = 0
    if "kept_points" in data:
        out.update(kept_points=data["kept_points"].astype(np.float32),
                   kept_point_colors=data["kept_point_colors"].astype(np.uint8),
                   kept_point_normals=data["kept_point_normals"].astype(np.float32))
        n_points = len(out["kept_points"])
    if "kept_vertices" in data:
        verts = data["kept_vertices"].astype(np.float32)
        _, first, inv = np.unique(verts, axis=0, return_index=True, return_inverse=True)
        tris = inv.reshape(-1)[data["kept_triangles"].astype(np.int64)]
        out.update(kept_vertices=verts[first], kept_triangles=tris.astype(np.int64),
                   kept_vertex_colors=data["kept_vertex_colors"][first].astype(np.uint8),
                   kept_vertex_normals=data["kept_vertex_normals"][first].astype(np.float32))
        n_vertices, n_triangles = len(first), len(tris)
    out["surface_counts"] = np.array([0, n_points, n_vertices, n_triangles], np.int64)
    out["surface_normals"] = np.array([True, True])
    return out
