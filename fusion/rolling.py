"""Rolling mode: blocks far from the camera leave the grid, their surface is kept.

A rolling map extracts the surface of the blocks it drops and keeps it, in memory or streamed
to part files, so the grid's memory stays bounded however long the drive while the exported
map still holds the whole route. Mesh vertices get global numbers as they leave; a vertex on
an edge shared with a block still in the grid is remembered in a seam table, so the pieces
that come later weld to it without the whole mesh ever being in memory.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from tsmap.core import TsmapError
from tsmap.core.geometry import pack_voxel_keys

from . import persist
from .grid import BlockGrid
from .types import MapPieces, Mesh, PointCloud, concat_clouds, empty_cloud, empty_mesh

# Rolled-out surface gathers in memory up to this many bytes before it is written as one
# part file (a few dozen frames of a street drive; fewer, larger files).
_PART_BYTES = 16 << 20
# The thinned copy of the rolled-out cloud kept for live views holds at most this many
# points (~15 MiB): every 2**k-th point of the route, k growing as the route does.
_PREVIEW_POINTS = 1_000_000
# Blocks beyond the rolling radius leave the grid in batches, once they are this fraction of
# it: extracting one frame's thin slice costs its whole neighbour ring each time, batches
# cost about what no rolling costs (docs/experiments/long-drives.md); the grid holds at most
# this fraction more.
_ROLL_BATCH_FRACTION = 0.125


def _edge_voxels(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The two voxels of the grid edge each surface point lies on (equal on a grid point)."""
    q = points.astype(np.float64) / voxel_size
    rq = np.rint(q)
    on_grid = np.abs(q - rq) < 1e-3
    lo = np.where(on_grid, rq, np.floor(q)).astype(np.int64)
    hi = np.where(on_grid, rq, np.floor(q) + 1).astype(np.int64)
    return lo, hi


def _in_sorted(values: np.ndarray, sorted_set: np.ndarray) -> np.ndarray:
    if sorted_set.size == 0:
        return np.zeros(len(values), bool)
    pos = np.clip(np.searchsorted(sorted_set, values), 0, sorted_set.size - 1)
    return sorted_set[pos] == values


class _Seam:
    """Rolled-out mesh vertices on edges with a voxel still in the grid, by exact position."""

    def __init__(self) -> None:
        self.xyz = np.zeros((0, 3), np.float32)
        self.ids = np.zeros(0, np.int64)
        self.blocks = np.zeros((0, 2), np.int64)
        """Packed keys of the blocks of each edge's two voxels."""

    @property
    def memory_bytes(self) -> int:
        return self.xyz.nbytes + self.ids.nbytes + self.blocks.nbytes

    def weld(self, verts: np.ndarray, next_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(global number of each vertex, mask of the new ones): a vertex at a seam entry's
        exact position takes its number, the others are numbered from ``next_id`` on."""
        v = np.ascontiguousarray(verts, dtype=np.float32)
        n, k = len(v), len(self.ids)
        ids = np.empty(n, np.int64)
        new = np.ones(n, bool)
        if k and n:
            # Exact float bits as one 12-byte key; seam entries first, so a group whose first
            # member has an index below k contains a seam vertex.
            both = np.concatenate([self.xyz, v]).view(np.dtype((np.void, 12))).ravel()
            _, first, inv = np.unique(both, return_index=True, return_inverse=True)
            grp = inv.reshape(-1)[k:]
            hit = first[grp] < k
            ids[hit] = self.ids[first[grp[hit]]]
            new = ~hit
        ids[new] = next_id + np.arange(int(new.sum()), dtype=np.int64)
        return ids, new

    def add(self, xyz: np.ndarray, ids: np.ndarray, block_a: np.ndarray,
            block_b: np.ndarray) -> None:
        if len(ids):
            self.xyz = np.concatenate([self.xyz, np.asarray(xyz, np.float32)])
            self.ids = np.concatenate([self.ids, ids])
            self.blocks = np.concatenate([self.blocks, np.stack([block_a, block_b], 1)])

    def retire(self, live_sorted: np.ndarray) -> None:
        """Forget the entries no later piece can meet: both edge voxels have left the grid."""
        if not len(self.ids):
            return
        keep = (_in_sorted(self.blocks[:, 0], live_sorted)
                | _in_sorted(self.blocks[:, 1], live_sorted))
        self.xyz, self.ids, self.blocks = self.xyz[keep], self.ids[keep], self.blocks[keep]

    def arrays(self) -> dict[str, np.ndarray]:
        return {"seam_xyz": self.xyz, "seam_ids": self.ids, "seam_blocks": self.blocks}

    def load_arrays(self, data: dict) -> None:
        if "seam_ids" in data:
            self.xyz = data["seam_xyz"].astype(np.float32).reshape(-1, 3)
            self.ids = data["seam_ids"].astype(np.int64)
            self.blocks = data["seam_blocks"].astype(np.int64).reshape(-1, 2)


class RolledSurface:
    """The surface rolled out of the grid, in drop order: cloud pieces, and mesh pieces whose
    vertices are the next global vertex numbers and whose triangles hold global numbers.

    Kept in memory, or, with a ``folder``, written there as part files of ~_PART_BYTES each,
    so only the current part is in memory.
    """

    def __init__(self, folder: Path | None):
        self.folder = folder
        self.parts = 0
        """Part files that belong to the map (later-numbered files are stale leftovers)."""
        self.n_points = 0
        self.n_vertices = 0
        self.n_triangles = 0
        self.point_normals = True
        self.vertex_normals = True
        self._seam = _Seam()
        self._clouds: list[PointCloud] = []
        self._meshes: list[Mesh] = []
        self._bytes = 0
        self._cleaned = False
        # Every _preview_stride-th rolled-out point, counted along the route; None after a
        # load until first asked for (then rebuilt from the parts once).
        self._preview: list[PointCloud] | None = []
        self._preview_stride = 1
        self._preview_seen = 0

    @property
    def memory_bytes(self) -> int:
        """The pending pieces, the preview and the seam table (not the part files)."""
        return (self._bytes + self._seam.memory_bytes
                + sum(c.points.nbytes + c.colors.nbytes for c in self._preview or []))

    # ---------------------------------------------------------------- rolling out

    def roll(self, grid: BlockGrid, position: np.ndarray, radius: float,
             threshold: float) -> None:
        """Drop the blocks farther than ``radius`` from ``position`` once they are a batch,
        keeping their surface (voxels of weight above ``threshold``)."""
        if grid.num_blocks == 0:
            return
        keys, buf = grid.keys()
        size = grid.block_resolution * grid.voxel_size
        centres = (keys.astype(np.float64) + 0.5) * size
        far = np.linalg.norm(centres - position, axis=1) > radius
        if far.any() and far.sum() >= _ROLL_BATCH_FRACTION * len(keys):
            self._write_out(grid, keys, buf, far, threshold)

    def _write_out(self, grid: BlockGrid, keys: np.ndarray, buf: np.ndarray, drop: np.ndarray,
                   threshold: float) -> None:
        """Extract the surface that involves the dropped blocks' voxels, keep it, and free
        those blocks.

        The extraction runs on a scratch grid of the dropped blocks plus their allocated
        neighbours, so cubes and edges straddling into a neighbour are complete; an element
        is kept when one of its voxels lies in a dropped block. Elements whose voxels are
        all in remaining blocks come out later, so nothing is lost or repeated.

        Mesh vertices get global numbers as they are kept: a vertex on an edge with a voxel
        still in the grid is remembered in the seam table, and a later piece that produces
        the same vertex (same edge, same voxel values) uses its number, which welds the
        seam without ever holding the whole mesh. Seam entries are retired once both voxels
        of their edge have left the grid.
        """
        r = grid.block_resolution
        packed = pack_voxel_keys(keys)
        drop_keys = keys[drop]
        drop_set = np.sort(packed[drop])
        offs = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"),
                        -1).reshape(-1, 3)
        around = pack_voxel_keys((drop_keys[:, None, :] + offs[None]).reshape(-1, 3))
        ring = np.isin(packed, around) & ~drop
        sel = drop | ring
        scratch = grid.copy(keys[sel], buf[sel], int(sel.sum()))

        def block_of(vox: np.ndarray) -> np.ndarray:
            return pack_voxel_keys(np.floor_divide(vox, r))

        def in_drop(vox: np.ndarray) -> np.ndarray:
            pk = block_of(vox)
            pos = np.clip(np.searchsorted(drop_set, pk), 0, drop_set.size - 1)
            return drop_set[pos] == pk

        vs = grid.voxel_size
        cloud = scratch.point_cloud(threshold)
        kept_cloud = empty_cloud()
        if len(cloud):
            lo, hi = _edge_voxels(cloud.points, vs)
            keep = in_drop(lo) | in_drop(hi)
            if keep.any():
                kept_cloud = cloud.select(keep)
        mesh = scratch.mesh(threshold)
        kept_mesh = empty_mesh()
        if mesh.num_triangles:
            cen = mesh.vertices[mesh.triangles].astype(np.float64).mean(axis=1) / vs
            v0 = np.floor(cen).astype(np.int64)
            keep = np.zeros(len(v0), bool)
            for c in np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"),
                              -1).reshape(-1, 3):
                keep |= in_drop(v0 + c)
            if keep.any():
                used, inv = np.unique(mesh.triangles[keep].reshape(-1), return_inverse=True)
                verts = mesh.vertices[used]
                ids, new = self._seam.weld(verts, self.n_vertices)
                lo, hi = _edge_voxels(verts, vs)
                seam = new & ~(in_drop(lo) & in_drop(hi))
                self._seam.add(verts[seam], ids[seam], block_of(lo[seam]), block_of(hi[seam]))
                kept_mesh = mesh.with_vertices(used[new], ids[inv.reshape(-1, 3)])
        self._add(kept_cloud, kept_mesh)
        grid.drop(drop_keys, buf[drop])
        self._seam.retire(np.sort(packed[~drop]))

    def number(self, mesh: Mesh) -> Mesh:
        """The grid's ``mesh`` with its vertices numbered after the rolled-out ones, those on
        the seam taking the rolled-out vertex's number (and dropped from the mesh's own)."""
        ids, new = self._seam.weld(mesh.vertices, self.n_vertices)
        return mesh.with_vertices(new, ids[mesh.triangles])

    def _add(self, cloud: PointCloud, mesh: Mesh) -> None:
        if len(cloud):
            self._clouds.append(cloud)
            if self._preview is not None:
                self._extend_preview(cloud)
            self.n_points += len(cloud)
            self.point_normals &= cloud.normals is not None
            self._bytes += _cloud_bytes(cloud)
        if mesh.num_vertices or mesh.num_triangles:
            self._meshes.append(mesh)
            self.n_vertices += mesh.num_vertices
            self.n_triangles += mesh.num_triangles
            self.vertex_normals &= mesh.normals is not None
            self._bytes += _mesh_bytes(mesh)
        if self.folder is not None and self._bytes >= _PART_BYTES:
            self.flush()

    # ---------------------------------------------------------------- the live preview

    def _extend_preview(self, cloud: PointCloud) -> None:
        idx = np.arange(self._preview_seen, self._preview_seen + len(cloud))
        self._preview_seen += len(cloud)
        keep = idx % self._preview_stride == 0
        self._preview.append(PointCloud(cloud.points[keep], cloud.colors[keep]))
        if sum(len(c) for c in self._preview) > _PREVIEW_POINTS:
            # Double the stride: keep the points whose route count is a multiple of it.
            stride = self._preview_stride * 2
            merged = concat_clouds(self._preview)
            counts = np.arange(len(merged)) * self._preview_stride  # one per kept count
            sel = counts % stride == 0
            self._preview = [PointCloud(merged.points[sel], merged.colors[sel])]
            self._preview_stride = stride

    def preview(self) -> PointCloud:
        """Every 2**k-th rolled-out point along the route, at most _PREVIEW_POINTS."""
        if self._preview is None:
            self._preview, self._preview_stride, self._preview_seen = [], 1, 0
            for c in self.clouds():
                self._extend_preview(c)
        return concat_clouds(self._preview)

    # ---------------------------------------------------------------- storage

    def flush(self) -> None:
        """Write the pending pieces as the next part file (streaming maps only)."""
        if self.folder is None or not (self._clouds or self._meshes):
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        if not self._cleaned:
            # Parts numbered from here on belong to an older state of this folder (a run
            # overwritten, or the part of a crash after the last save): never mix them in.
            persist.remove_parts_from(self.folder, self.parts)
            self._cleaned = True
        persist.write_npz(persist.part_path(self.folder, self.parts),
                          persist.pieces_arrays(self._clouds, self._meshes))
        self.parts += 1
        self._clouds, self._meshes, self._bytes = [], [], 0

    def _read_part(self, index: int, names: tuple[str, ...]) -> dict:
        return persist.read_part(self.folder, index, names, self.parts)

    def clouds(self):
        """Cloud pieces in order, one part file in memory at a time."""
        for i in range(self.parts):
            a = self._read_part(i, persist.CLOUD_ARRAYS)
            if "kept_points" in a:
                yield persist.cloud_of(a)
        yield from self._clouds

    def meshes(self, vertices: bool = True):
        """Mesh pieces in order (``vertices=False``: triangles only, for a faces pass)."""
        names = persist.MESH_ARRAYS if vertices else ("kept_triangles",)
        for i in range(self.parts):
            a = self._read_part(i, names)
            if a:
                yield persist.mesh_of(a)
        yield from self._meshes

    def with_live(self, mesh: Mesh, cloud: PointCloud) -> MapPieces:
        """The whole route: the rolled-out pieces, then the grid's ``mesh`` (numbered by
        number()) and ``cloud``."""
        return MapPieces(
            meshes=lambda vertices=True: itertools.chain(self.meshes(vertices), (mesh,)),
            clouds=lambda: itertools.chain(self.clouds(), (cloud,)),
            n_vertices=self.n_vertices + mesh.num_vertices,
            n_triangles=self.n_triangles + mesh.num_triangles,
            n_points=self.n_points + len(cloud),
            vertex_normals=self.vertex_normals and (not mesh.num_vertices
                                                    or mesh.normals is not None),
            point_normals=self.point_normals and (not len(cloud) or cloud.normals is not None))

    def arrays(self) -> dict[str, np.ndarray]:
        """The state tsdf.npz keeps: the seam table, counts and the pending pieces."""
        out = self._seam.arrays()
        out.update(surface_counts=np.array([self.parts, self.n_points, self.n_vertices,
                                            self.n_triangles], np.int64),
                   surface_normals=np.array([self.point_normals, self.vertex_normals]))
        out.update(persist.pieces_arrays(self._clouds, self._meshes))
        return out

    def load_arrays(self, data: dict) -> None:
        """Take the state arrays() gave (format 2 layout)."""
        self._preview = None  # rebuilt from the parts when first asked for
        if "surface_counts" in data:
            self.parts, self.n_points, self.n_vertices, self.n_triangles = (
                int(v) for v in data["surface_counts"])
            self.point_normals, self.vertex_normals = (bool(v) for v in data["surface_normals"])
        if self.parts and self.folder is None:
            raise TsmapError(f"map with {self.parts} rolled-out parts but no part folder")
        if "kept_points" in data:
            self._clouds = [persist.cloud_of(data)]
        if "kept_vertices" in data:
            self._meshes = [persist.mesh_of(data)]
        self._bytes = (sum(_cloud_bytes(c) for c in self._clouds)
                       + sum(_mesh_bytes(m) for m in self._meshes))
        self._seam.load_arrays(data)


def _cloud_bytes(cloud: PointCloud) -> int:
    """What a pending cloud piece counts toward _PART_BYTES."""
    return cloud.points.nbytes * 2 + cloud.colors.nbytes


def _mesh_bytes(mesh: Mesh) -> int:
    """What a pending mesh piece counts toward _PART_BYTES."""
    return mesh.vertices.nbytes * 2 + mesh.colors.nbytes + mesh.triangles.nbytes
