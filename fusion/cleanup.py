"""Map clean-up at export: small floating pieces of surface are dropped.

Stereo depth leaves small islands of surface in mid-air (a mismatch seen in a frame or two,
a speckle at a depth edge). They are the map's connected components of few triangles; the
cloud's points are the same zero crossings of the TSDF, so a cloud point is kept when it
lies on a kept component (within half a voxel of one of its vertices).
"""

from __future__ import annotations

import numpy as np
from tsmap.core.geometry import voxel_keys

from .types import Mesh, PointCloud

__all__ = ["remove_floaters", "small_components", "on_kept_voxels"]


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
