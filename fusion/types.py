"""The geometry the fusion room hands out: coloured point clouds and triangle meshes.

Plain numpy dataclasses, so that exporting, rendering and clean-up need neither Open3D nor
the TSDF; this module imports nothing else of tsmap.fusion.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

__all__ = ["MapPieces", "Mesh", "PointCloud", "concat_clouds", "concat_meshes", "empty_cloud",
           "empty_mesh", "to_uint8"]


@dataclass
class PointCloud:
    """A coloured point cloud."""

    points: np.ndarray  # Nx3 float32, world frame
    colors: np.ndarray  # Nx3 uint8 RGB
    normals: np.ndarray | None = None  # Nx3 float32 unit vectors

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, mask: np.ndarray) -> PointCloud:
        """The points picked by ``mask`` (boolean or indices), with their colours and normals."""
        return PointCloud(self.points[mask], self.colors[mask],
                          None if self.normals is None else self.normals[mask])


@dataclass
class Mesh:
    """A triangle mesh with per-vertex colours."""

    vertices: np.ndarray  # Nx3 float32, world frame
    triangles: np.ndarray  # Mx3 int32 vertex indices
    colors: np.ndarray  # Nx3 uint8 RGB
    normals: np.ndarray | None = None  # Nx3 float32 unit vectors

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def with_vertices(self, mask: np.ndarray, triangles: np.ndarray) -> Mesh:
        """The vertices picked by ``mask`` (with colours and normals) under new ``triangles``."""
        return Mesh(self.vertices[mask], triangles, self.colors[mask],
                    None if self.normals is None else self.normals[mask])


@dataclass
class MapPieces:
    """A map as cloud and mesh pieces in order, read one at a time, so that it can be written
    whole without being in memory at once (the route of a rolling map: its rolled-out parts,
    then the grid's)."""

    meshes: Callable[[bool], Iterable[Mesh]]
    """``meshes(vertices)``: the mesh pieces, whose triangles hold global vertex numbers (the
    pieces' vertices in order); ``vertices=False``: their triangles only (empty vertices)."""
    clouds: Callable[[], Iterable[PointCloud]]
    """``clouds()``: the cloud pieces."""
    n_vertices: int
    n_triangles: int
    n_points: int
    vertex_normals: bool
    """Every mesh piece carries vertex normals."""
    point_normals: bool
    """Every cloud piece carries normals."""


def empty_cloud() -> PointCloud:
    return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                      np.zeros((0, 3), np.float32))


def empty_mesh() -> Mesh:
    return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64),
                np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))


def _normals_of(parts) -> np.ndarray | None:
    """The parts' normals one after the other, or None when any part lacks them."""
    if all(p.normals is not None for p in parts):
        return np.concatenate([p.normals for p in parts])
    return None


def concat_clouds(parts: list[PointCloud]) -> PointCloud:
    """One cloud of the non-empty ``parts`` in order (normals only when every one has them)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return empty_cloud()
    return PointCloud(np.concatenate([p.points for p in parts]),
                      np.concatenate([p.colors for p in parts]), _normals_of(parts))


def concat_meshes(parts: list[Mesh]) -> Mesh:
    """One mesh of ``parts`` whose triangles already hold the global vertex numbers (the
    parts' vertices in order), as the rolled-out pieces of a map do."""
    return Mesh(np.concatenate([m.vertices for m in parts]),
                np.concatenate([m.triangles for m in parts]),
                np.concatenate([m.colors for m in parts]), _normals_of(parts))


def to_uint8(colors01: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] as uint8 RGB (rounded, clipped)."""
    return np.clip(np.rint(np.asarray(colors01, dtype=np.float32) * 255.0), 0, 255).astype(
        np.uint8)
