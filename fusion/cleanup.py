"""Map clean-up at export: small floating pieces of surface are dropped.

Stereo depth leaves small islands of surface in mid-air (a mismatch seen in a frame or two,
a speckle at a depth edge). They are the map's connected components of few triangles; the
cloud's points are the same zero crossings of the TSDF, so a cloud point is kept when it
lies on a kept component (within half a voxel of one of its vertices).
"""

from __future__ import annotations

import numpy as np

from .tsdf import Mesh, PointCloud

__all__ = ["remove_floaters"]


def remove_floaters(mesh: Mesh, cloud: PointCloud | None, min_triangles: int,
                    voxel_size: float) -> tuple[Mesh, PointCloud | None, dict]:
    """(mesh, cloud, stats) without the mesh components of fewer than ``min_triangles``
    triangles and the cloud points that lie on none of the kept ones."""
    stats = {"min_component_triangles": int(min_triangles), "components_removed": 0,
             "triangles_removed": 0, "points_removed": 0}
    if min_triangles <= 1 or mesh.num_triangles == 0:
        return mesh, cloud, stats
    import open3d as o3d  # heavy: only at export

    tm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices.astype(np.float64)),
                                   o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32)))
    labels, counts, _ = tm.cluster_connected_triangles()
    labels, counts = np.asarray(labels), np.asarray(counts)
    keep = counts[labels] >= min_triangles
    stats["components_removed"] = int(np.sum(counts < min_triangles))
    stats["triangles_removed"] = int(np.sum(~keep))
    tris = mesh.triangles[keep]
    used, inverse = np.unique(tris.reshape(-1), return_inverse=True)
    kept = Mesh(mesh.vertices[used], inverse.reshape(-1, 3).astype(np.int32), mesh.colors[used],
                None if mesh.normals is None else mesh.normals[used])
    if cloud is None or len(cloud) == 0:
        return kept, cloud, stats
    from scipy.spatial import cKDTree

    if kept.num_vertices == 0:
        on = np.zeros(len(cloud), bool)
    else:
        d, _ = cKDTree(kept.vertices).query(cloud.points, k=1,
                                            distance_upper_bound=0.5 * float(voxel_size))
        on = np.isfinite(d)
    stats["points_removed"] = int(np.sum(~on))
    out = PointCloud(cloud.points[on], cloud.colors[on],
                     None if cloud.normals is None else cloud.normals[on])
    return kept, out, stats
