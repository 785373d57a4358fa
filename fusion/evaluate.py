"""Map accuracy: fused geometry against an exact surface (synthetic) or a reference cloud (LiDAR).

Definitions (all distances in metres, all results plain floats/ints for JSON):
- accuracy: distance from each map vertex to the true surface (mean, median, p90), and
  ``accuracy_within_2vox``, the share of vertices within 2 voxels of it;
- completeness: share of true visible surface samples within 2 voxels of the map. With the
  mesh triangles given the distance is point-to-triangle (Open3D RaycastingScene, exact);
  with vertices only it is the nearest-vertex distance (scipy cKDTree), which overestimates
  the true distance by at most about half the vertex spacing (< 1 voxel), so it is a slightly
  pessimistic completeness.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["cloud_to_reference", "map_accuracy", "nearest_distance"]


def _stats(d: np.ndarray, prefix: str) -> dict:
    if d.size == 0:
        return {f"{prefix}_mean_m": None, f"{prefix}_median_m": None, f"{prefix}_p90_m": None}
    return {
        f"{prefix}_mean_m": float(np.mean(d)),
        f"{prefix}_median_m": float(np.median(d)),
        f"{prefix}_p90_m": float(np.percentile(d, 90)),
    }


def nearest_distance(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest neighbour in ``points`` (inf if empty)."""
    from scipy.spatial import cKDTree

    Q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        return np.full(len(Q), np.inf)
    if len(Q) == 0:
        return np.zeros(0)
    d, _ = cKDTree(P).query(Q, k=1, workers=1)
    return d


def _triangle_distance(queries: np.ndarray, vertices: np.ndarray,
                       triangles: np.ndarray) -> np.ndarray:
    import open3d as o3d  # heavy: only for point-to-triangle distances

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    q = o3d.core.Tensor(np.ascontiguousarray(queries, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def map_accuracy(mesh_vertices: np.ndarray, surface_distance: Callable[[np.ndarray], np.ndarray],
                 visible_samples: np.ndarray, voxel_size: float,
                 mesh_triangles: np.ndarray | None = None) -> dict:
    """Accuracy and completeness of a fused mesh against an exactly known surface.

    ``surface_distance(points Nx3) -> N`` gives the exact unsigned distance to the true
    surface; ``visible_samples`` are points on the true surface that the cameras saw (the
    part of the world the map could possibly contain).
    """
    V = np.asarray(mesh_vertices, dtype=np.float64).reshape(-1, 3)
    S = np.asarray(visible_samples, dtype=np.float64).reshape(-1, 3)
    tol = 2.0 * float(voxel_size)
    out: dict = {"voxel_size_m": float(voxel_size), "num_vertices": int(len(V)),
                 "num_samples": int(len(S))}
    acc = np.asarray(surface_distance(V), dtype=np.float64).reshape(-1) if len(V) else np.zeros(0)
    out.update(_stats(acc, "accuracy"))
    out["accuracy_mean_vox"] = (None if acc.size == 0 else float(np.mean(acc) / voxel_size))
    out["accuracy_within_2vox"] = float(np.mean(acc <= tol)) if acc.size else 0.0
    if len(V) == 0 or len(S) == 0:
        comp = np.full(len(S), np.inf)
    elif mesh_triangles is not None and len(mesh_triangles):
        comp = _triangle_distance(S, V, np.asarray(mesh_triangles).reshape(-1, 3))
    else:
        comp = nearest_distance(S, V)
    out["completeness_method"] = ("point_to_triangle" if mesh_triangles is not None
                                  and len(mesh_triangles) else "nearest_vertex")
    out["completeness"] = float(np.mean(comp <= tol)) if len(S) else 0.0
    finite = comp[np.isfinite(comp)]
    out.update(_stats(finite, "completeness_dist"))
    return out


def cloud_to_reference(points: np.ndarray, reference_points: np.ndarray,
                       threshold_m: float = 0.2, max_distance_m: float | None = None) -> dict:
    """Compare a map cloud with a reference cloud (e.g. LiDAR points in the same world frame).

    accuracy: map point -> nearest reference point; completeness: reference point -> nearest
    map point; precision/recall: shares within ``threshold_m``; fscore their harmonic mean;
    chamfer: mean of the two mean distances. With ``max_distance_m`` the map points farther
    than that from every reference point are ignored for accuracy (sparse references such as
    LiDAR do not cover everything the cameras saw).
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(reference_points, dtype=np.float64).reshape(-1, 3)
    d_pr = nearest_distance(P, R)
    d_rp = nearest_distance(R, P)
    if max_distance_m is not None:
        d_pr = d_pr[d_pr <= max_distance_m]
    out: dict = {"threshold_m": float(threshold_m), "num_points": int(len(P)),
                 "num_reference": int(len(R))}
    fin_pr = d_pr[np.isfinite(d_pr)]
    fin_rp = d_rp[np.isfinite(d_rp)]
    out.update(_stats(fin_pr, "accuracy"))
    out.update(_stats(fin_rp, "completeness"))
    precision = float(np.mean(d_pr <= threshold_m)) if d_pr.size else 0.0
    recall = float(np.mean(d_rp <= threshold_m)) if d_rp.size else 0.0
    out["precision"] = precision
    out["recall"] = recall
    out["fscore"] = (2 * precision * recall / (precision + recall)
                     if precision + recall > 0 else 0.0)
    out["chamfer_m"] = (float(0.5 * (fin_pr.mean() + fin_rp.mean()))
                        if fin_pr.size and fin_rp.size else None)
    return out
