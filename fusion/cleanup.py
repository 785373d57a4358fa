"""Map clean-up at export: small floating pieces of surface are dropped.

Stereo depth leaves small islands of surface in mid-air (a mismatch seen in a frame or two,
a speckle at a depth edge). They are the map's connected components of few triangles; the
cloud's points are the same zero crossings of the TSDF, so a cloud point is kept when it
lies on a kept component (within half a voxel of one of its vertices).

A map too long to hold is labelled piece by piece (PieceComponents): a rolled-out piece's
triangles reach back only to the vertices its seam welded, so the vertices any later piece
can still name are a window of the most recent numbers, and only that window is held.
"""

from __future__ import annotations

import numpy as np
from tsmap.core.geometry import voxel_keys

from .types import Mesh, PointCloud

__all__ = ["PieceComponents", "on_kept_voxels", "remove_floaters", "small_components"]


def small_components(triangles: np.ndarray, n_vertices: int,
                     min_triangles: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(triangle keep mask, vertex keep mask, components removed) for a mesh whose connected
    pieces (triangles sharing a vertex) of fewer than ``min_triangles`` triangles go.

    Only the triangle indices are needed, so a streamed map is cleaned without holding its
    vertices in memory.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    tris = np.asarray(triangles).reshape(-1, 3)
    keep_vert = np.zeros(int(n_vertices), bool)
    if len(tris) == 0:
        return np.zeros(0, bool), keep_vert, 0
    rows = np.concatenate([tris[:, 0], tris[:, 1]])
    cols = np.concatenate([tris[:, 1], tris[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)),
                       shape=(int(n_vertices), int(n_vertices)))
    _, labels = connected_components(graph, directed=False)
    tri_label = labels[tris[:, 0]]
    counts = np.bincount(tri_label)
    keep_tri = counts[tri_label] >= min_triangles
    keep_vert[tris[keep_tri].reshape(-1)] = True
    removed = int(np.count_nonzero((counts > 0) & (counts < min_triangles)))
    return keep_tri, keep_vert, removed


def remove_floaters(mesh: Mesh, cloud: PointCloud | None, min_triangles: int,
                    voxel_size: float) -> tuple[Mesh, PointCloud | None, dict]:
    """(mesh, cloud, stats) without the mesh components of fewer than ``min_triangles``
    triangles and the cloud points outside the voxels of the kept vertices."""
    stats = {"min_component_triangles": int(min_triangles), "components_removed": 0,
             "triangles_removed": 0, "points_removed": 0}
    if min_triangles <= 1 or mesh.num_triangles == 0:
        return mesh, cloud, stats
    keep_tri, keep_vert, removed = small_components(mesh.triangles, mesh.num_vertices,
                                                    min_triangles)
    stats["components_removed"] = removed
    stats["triangles_removed"] = int(np.count_nonzero(~keep_tri))
    new_id = np.cumsum(keep_vert) - 1
    kept = mesh.with_vertices(keep_vert, new_id[mesh.triangles[keep_tri]].astype(np.int32))
    if cloud is None or len(cloud) == 0:
        return kept, cloud, stats
    on = on_kept_voxels(cloud.points, np.unique(voxel_keys(kept.vertices, voxel_size)),
                        voxel_size)
    stats["points_removed"] = int(np.count_nonzero(~on))
    return kept, cloud.select(on), stats


def on_kept_voxels(points: np.ndarray, kept_keys: np.ndarray, voxel_size: float) -> np.ndarray:
    """Mask of ``points`` lying in a voxel that holds a kept mesh vertex (``kept_keys``:
    sorted voxel_keys). The cloud's points are the mesh's zero crossings; the few that are
    on no triangle (a crossing between two lone voxels) lie away from the surface."""
    if len(kept_keys) == 0 or len(points) == 0:
        return np.zeros(len(points), bool)
    k = voxel_keys(points, voxel_size)
    i = np.minimum(np.searchsorted(kept_keys, k), len(kept_keys) - 1)
    return kept_keys[i] == k


class PieceComponents:
    """Connected components (triangles sharing a vertex) of a mesh that arrives in pieces,
    holding one window of vertices at a time.

    Piece ``j`` adds ``n_vertices[j]`` vertices numbered on from the pieces before it, and
    triangles of global vertex numbers no smaller than ``low[j]``; ``low`` (one per piece,
    non-decreasing) is the smallest number that piece or any later one uses. Vertices below
    it can take no further triangle, so they leave the window. Each piece's triangles get a
    label (add()); a label stays valid when its component later merges with another, and
    resolve() gives every label its whole component's triangle count. Beyond the window only
    two integers per label are held (labels: the components each piece touched).
    """

    def __init__(self, low: np.ndarray):
        self.low = np.asarray(low, np.int64)
        self._piece = 0
        self._base = 0
        self._window = np.zeros(0, np.int64)
        """The current root label of each vertex from _base on (-1: on no triangle yet)."""
        self._parent = np.zeros(1024, np.int64)
        self._count = np.zeros(1024, np.int64)
        self._labels = 0
        self.widest = 0
        """The most vertices the window has held."""

    def _grow(self, n: int) -> None:
        if self._labels + n > len(self._parent):
            size = max(2 * len(self._parent), self._labels + n)
            self._parent = np.resize(self._parent, size)
            self._count = np.resize(self._count, size)

    def add(self, triangles: np.ndarray, n_vertices: int) -> np.ndarray:
        """The label of each triangle of the next piece (Mx3 global vertex numbers)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        end = self._base + len(self._window) + int(n_vertices)
        base = min(int(self.low[self._piece]), end)
        self._piece += 1
        self._window = np.concatenate([self._window, np.full(int(n_vertices), -1, np.int64)])
        self._window = self._window[base - self._base:]
        self._base = base
        self.widest = max(self.widest, len(self._window))
        tris = np.asarray(triangles, np.int64).reshape(-1, 3) - base
        if not len(tris):
            return np.zeros(0, np.int64)
        if tris.min() < 0 or tris.max() >= len(self._window):
            raise ValueError("a piece's triangles name vertices outside its window")
        w = len(self._window)
        labelled = np.flatnonzero(self._window >= 0)
        roots, which = np.unique(self._window[labelled], return_inverse=True)
        # One node per window vertex and one per component met before: a vertex joins its
        # old component's node, a triangle its three vertices.
        rows = np.concatenate([tris[:, 0], tris[:, 1], labelled])
        cols = np.concatenate([tris[:, 1], tris[:, 2], w + which.reshape(-1)])
        n = w + len(roots)
        graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
        _, comp = connected_components(graph, directed=False)
        tri_comp = comp[tris[:, 0]]
        touched, tri_comp = np.unique(tri_comp, return_inverse=True)
        tri_comp = tri_comp.reshape(-1)
        label_of = np.full(int(comp.max()) + 1, -1, np.int64)
        label_of[touched] = self._labels + np.arange(len(touched))
        counts = np.bincount(tri_comp, minlength=len(touched)).astype(np.int64)
        root_label = label_of[comp[w:]]
        met = root_label >= 0  # every old component here has a triangle of this piece
        np.add.at(counts, root_label[met] - self._labels, self._count[roots[met]])
        self._grow(len(touched))
        new = slice(self._labels, self._labels + len(touched))
        self._parent[new] = np.arange(new.start, new.stop)
        self._count[new] = counts
        self._parent[roots[met]] = root_label[met]
        self._labels += len(touched)
        vert_label = label_of[comp[:w]]
        self._window = np.where(vert_label >= 0, vert_label, self._window)
        return self._labels - len(touched) + tri_comp

    def resolve(self, min_triangles: int) -> tuple[np.ndarray, int]:
        """(whether each label's component has at least ``min_triangles`` triangles, the
        number of components with fewer)."""
        parent = self._parent[:self._labels].copy()
        # A merged label points at a later one: jump until every label names its root.
        while True:
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
        size = self._count[:self._labels][parent]
        is_root = parent == np.arange(self._labels)
        removed = int(np.count_nonzero(is_root & (size < min_triangles)))
        return size >= min_triangles, removed
