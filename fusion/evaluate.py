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

import math
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from tsmap.core.geometry import pack_voxel_keys

__all__ = ["cloud_to_reference", "compare_to_reference", "lidar_region", "map_accuracy",
           "map_accuracy_streamed", "nearest_distance", "voxel_mean"]

# Completeness of a streamed map takes the visible surface a group of frames at a time,
# against the triangles near that group: a sample's nearest triangle, when within this many
# metres, is certainly among them (a drifted map lies metres off the truth); samples farther
# from all of them are measured against the whole mesh, a run of triangles at a time.
_NEAR_M = 30.0
_RUN = 1 << 20
"""Vertices, samples or distances read at a time (8-24 MiB)."""
_TRI_RUN = 1 << 18
"""Triangles read at a time (their corners in float64: 18 MiB)."""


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


class _Values:
    """Floats written to a file as they come: their count and sum, and exact order
    statistics from two passes over the file (a histogram, then the values of the bins that
    hold the ranks asked for), without holding them all."""

    _BINS = 4096

    def __init__(self, path: Path):
        self.path = path
        self._fh = open(path, "wb")  # noqa: SIM115 (closed by done())
        self.n = 0
        self.total = 0.0
        self.lo, self.hi = math.inf, -math.inf

    def add(self, values: np.ndarray) -> None:
        v = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
        if not v.size:
            return
        self._fh.write(v.tobytes())
        self.n += v.size
        self.total += float(v.sum())
        self.lo, self.hi = min(self.lo, float(v.min())), max(self.hi, float(v.max()))

    def done(self) -> None:
        self._fh.close()

    def _runs(self):
        for start in range(0, self.n, _RUN):
            yield np.fromfile(self.path, dtype=np.float64, count=_RUN, offset=8 * start)

    def _bin(self, v: np.ndarray, edges: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(edges, v, side="right") - 1, 0, self._BINS - 1)

    def ranked(self, ranks: list[int]) -> dict[int, float]:
        """The values of the given ranks (0: the smallest) among all added."""
        edges = np.linspace(self.lo, self.hi, self._BINS + 1)
        counts = np.zeros(self._BINS, np.int64)
        for v in self._runs():
            counts += np.bincount(self._bin(v, edges), minlength=self._BINS)
        before = np.concatenate([[0], np.cumsum(counts)])
        where = {r: int(np.searchsorted(before, r, side="right")) - 1 for r in ranks}
        wanted = sorted(set(where.values()))
        held: dict[int, list] = {b: [] for b in wanted}
        for v in self._runs():
            b = self._bin(v, edges)
            for w in wanted:
                held[w].append(v[b == w])
        inside = {b: np.sort(np.concatenate(held[b])) for b in wanted}
        return {r: float(inside[where[r]][r - before[where[r]]]) for r in ranks}

    def stats(self, prefix: str) -> dict:
        """_stats of the values: numpy's mean (up to the rounding of a sum in runs), median
        and 90th percentile (linear, as np.percentile)."""
        if self.n == 0:
            return _stats(np.zeros(0), prefix)
        n = self.n
        g90 = 0.9 * (n - 1)
        p90_lo = math.floor(g90)
        ranked = self.ranked(sorted({(n - 1) // 2, n // 2, p90_lo, min(p90_lo + 1, n - 1)}))
        median = (ranked[n // 2] if n % 2 else
                  float(np.mean([ranked[n // 2 - 1], ranked[n // 2]])))
        a, b, t = ranked[p90_lo], ranked[min(p90_lo + 1, n - 1)], g90 - p90_lo
        p90 = b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t  # np.percentile's lerp
        return {f"{prefix}_mean_m": self.total / n, f"{prefix}_median_m": median,
                f"{prefix}_p90_m": float(p90)}


def _transformed(points: np.ndarray, world_from_map: np.ndarray | None) -> np.ndarray:
    V = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if world_from_map is None:
        return V
    T = np.asarray(world_from_map, dtype=np.float64)
    return V @ T[:3, :3].T + T[:3, 3]


def map_accuracy_streamed(mesh, surface_distance: Callable[[np.ndarray], np.ndarray],
                          sample_groups: Iterable[np.ndarray], voxel_size: float,
                          world_from_map: np.ndarray | None = None) -> dict:
    """map_accuracy of a mesh PLY too large to hold (an export.PlyChunks), with the visible
    surface samples coming in groups (a few frames' each): the same figures, point to
    triangle, read a run of the file at a time. ``world_from_map`` places the mesh in the
    samples' and ``surface_distance``'s world. Distances wait in temporary files beside
    the PLY (on its disk: /tmp may be memory); the samples farther than _NEAR_M from the
    triangles near their group wait there too."""
    tol = 2.0 * float(voxel_size)
    with tempfile.TemporaryDirectory(prefix=".accuracy-", dir=mesh.path.parent) as tmp:
        tmp = Path(tmp)
        acc = _Values(tmp / "accuracy.f8")
        within = 0
        for _, P in mesh.vertex_chunks(_RUN):
            d = np.asarray(surface_distance(_transformed(P, world_from_map)),
                           dtype=np.float64).reshape(-1)
            acc.add(d)
            within += int(np.count_nonzero(d <= tol))
        acc.done()
        # Each run of triangles' bounds, so a group reads only the runs near it.
        runs = []
        for start in range(0, mesh.n_faces, _TRI_RUN):
            corners = _run_corners(mesh, start, world_from_map)
            runs.append((start, corners.min(axis=(0, 1)), corners.max(axis=(0, 1))))
        comp = _Values(tmp / "completeness.f8")
        far_path = tmp / "far.f8"
        near, n_samples, n_far = 0, 0, 0
        with open(far_path, "wb") as far_fh:
            for group in sample_groups:
                S = np.asarray(group, dtype=np.float64).reshape(-1, 3)
                if not len(S):
                    continue
                n_samples += len(S)
                lo, hi = S.min(axis=0) - _NEAR_M, S.max(axis=0) + _NEAR_M
                soup = _triangles_in(mesh, runs, lo, hi, world_from_map)
                d = (_triangle_distance(S, soup, np.arange(len(soup)).reshape(-1, 3))
                     if len(soup) else np.full(len(S), np.inf))
                sure = d <= _NEAR_M
                comp.add(d[sure])
                near += int(np.count_nonzero(d[sure] <= tol))
                far_fh.write(S[~sure].tobytes())
                n_far += int(np.count_nonzero(~sure))
        # The far samples against every run of triangles (the nearest of the runs' nearest).
        for start in range(0, n_far, _RUN):
            S = np.fromfile(far_path, dtype=np.float64, count=3 * _RUN,
                            offset=24 * start).reshape(-1, 3)
            best = np.full(len(S), np.inf)
            for run_start, _, _ in runs:
                soup = _run_soup(mesh, run_start, world_from_map)
                best = np.minimum(best, _triangle_distance(S, soup,
                                                           np.arange(len(soup)).reshape(-1, 3)))
            comp.add(best[np.isfinite(best)])
            near += int(np.count_nonzero(best <= tol))
        comp.done()
        out: dict = {"voxel_size_m": float(voxel_size), "num_vertices": int(mesh.n_vertices),
                     "num_samples": int(n_samples)}
        out.update(acc.stats("accuracy"))
        out["accuracy_mean_vox"] = (None if acc.n == 0 else
                                    out["accuracy_mean_m"] / float(voxel_size))
        out["accuracy_within_2vox"] = within / acc.n if acc.n else 0.0
        out["completeness_method"] = "point_to_triangle"
        out["completeness"] = near / n_samples if n_samples and mesh.n_faces else 0.0
        out.update(comp.stats("completeness_dist"))
        return out


def _run_soup(mesh, start: int, world_from_map) -> np.ndarray:
    """The triangles ``start`` to ``start + _TRI_RUN`` as a soup of corners, (3M)x3 world."""
    tris = mesh.triangles(start, _TRI_RUN)
    if not len(tris):
        return np.zeros((0, 3))
    lo = int(tris.min())
    P = mesh.points(lo, int(tris.max()) + 1 - lo)
    return _transformed(P, world_from_map)[(tris - lo).reshape(-1)]


def _run_corners(mesh, start: int, world_from_map) -> np.ndarray:
    return _run_soup(mesh, start, world_from_map).reshape(-1, 3, 3)


def _triangles_in(mesh, runs, lo: np.ndarray, hi: np.ndarray, world_from_map) -> np.ndarray:
    """The triangles whose bounds meet the box [lo, hi], as a soup of corners."""
    parts = []
    for start, run_lo, run_hi in runs:
        if np.any(run_hi < lo) or np.any(run_lo > hi):
            continue
        tri = _run_soup(mesh, start, world_from_map).reshape(-1, 3, 3)
        meet = np.all(tri.max(axis=1) >= lo, axis=1) & np.all(tri.min(axis=1) <= hi, axis=1)
        parts.append(tri[meet].reshape(-1, 3))
    return np.concatenate(parts) if parts else np.zeros((0, 3))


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


# ------------------------------------------------------------------ against a LiDAR reference


def lidar_region(points: np.ndarray, world_from_lidar: np.ndarray, world_from_cam: np.ndarray,
                 K: np.ndarray, width: int, height: int, range_m: tuple[float, float],
                 elevation_deg: tuple[float, float]) -> np.ndarray:
    """Which points the LiDAR and the left camera of one and the same frame could both see.

    A point is in the region when for some frame s it lies within ``range_m`` of scan s's
    sensor (``world_from_lidar[s]``) inside its vertical field of view ``elevation_deg``
    (sensor frame: x forward, z up), and inside the image of frame s's left camera
    (``world_from_cam[s]``, intrinsics ``K``, ``width`` x ``height``) within
    ``range_m[1]``. Sensor and camera of a frame sit a few decimetres apart, so one frame
    cannot admit what only another frame's camera or scan could see. No occlusion test.
    Returns an N bool mask.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    inside = np.zeros(len(P), bool)
    if len(P) == 0:
        return inside
    lo, hi = float(range_m[0]), float(range_m[1])
    # Elevation inside [a, b] (both within +-90 deg) <=> tan(a) h <= z <= tan(b) h, h >= 0.
    tan_lo, tan_hi = np.tan(np.radians(elevation_deg[0])), np.tan(np.radians(elevation_deg[1]))
    K = np.asarray(K, dtype=np.float64)
    near = _CellIndex(P, hi / 2.0, reach=2)
    for W_l, W_c in zip(np.asarray(world_from_lidar), np.asarray(world_from_cam), strict=True):
        idx = near.around(W_c[:3, 3])
        idx = idx[~inside[idx]]  # a point already admitted needs no second look
        if idx.size == 0:
            continue
        inv = np.linalg.inv(W_c)
        q = P[idx] @ inv[:3, :3].T + inv[:3, 3]
        z = q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * q[:, 0] / z + K[0, 2]
            v = K[1, 1] * q[:, 1] / z + K[1, 2]
        ok = ((np.einsum("ij,ij->i", q, q) <= hi * hi) & (z > 0) & (u >= -0.5)
              & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5))
        idx = idx[ok]
        inv = np.linalg.inv(W_l)
        q = P[idx] @ inv[:3, :3].T + inv[:3, 3]
        r2 = np.einsum("ij,ij->i", q, q)
        h = np.hypot(q[:, 0], q[:, 1])
        ok = ((r2 >= lo * lo) & (r2 <= hi * hi) & (q[:, 2] >= tan_lo * h)
              & (q[:, 2] <= tan_hi * h))
        inside[idx[ok]] = True
    return inside


class _CellIndex:
    """Points bucketed in cubes of side ``cell``: the points within ``reach * cell`` of a
    position are among those of the (2 reach + 1)^3 cubes around it (a superset that the
    caller filters)."""

    def __init__(self, points: np.ndarray, cell: float, reach: int = 1):
        self.cell = float(cell)
        r = np.arange(-reach, reach + 1)
        self.offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        packed = pack_voxel_keys(np.floor(points / self.cell).astype(np.int64))
        self.order = np.argsort(packed, kind="stable")
        sorted_keys = packed[self.order]
        uniq, starts = np.unique(sorted_keys, return_index=True)
        ends = np.append(starts[1:], len(sorted_keys))
        self.slices = dict(zip(uniq.tolist(), zip(starts.tolist(), ends.tolist(),
                                                  strict=True), strict=True))

    def around(self, position: np.ndarray) -> np.ndarray:
        c = np.floor(np.asarray(position, dtype=np.float64) / self.cell).astype(np.int64)
        parts = []
        for key in pack_voxel_keys(c[None] + self.offsets).tolist():
            span = self.slices.get(key)
            if span is not None:
                parts.append(self.order[span[0]:span[1]])
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def voxel_mean(points: np.ndarray, voxel: float) -> np.ndarray:
    """The mean of the points in each occupied cube of side ``voxel`` (grid at the origin)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        return P
    keys = np.floor(P / float(voxel)).astype(np.int64)
    if np.abs(keys).max() < (1 << 20):  # one int64 per cube: a 1-D unique, far faster
        _, inverse, counts = np.unique(pack_voxel_keys(keys), return_inverse=True,
                                       return_counts=True)
    else:
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, P)
    return sums / counts[:, None]


def compare_to_reference(points: np.ndarray, reference: np.ndarray,
                         tolerances_m=(0.1, 0.2, 0.5),
                         precision_reference: np.ndarray | None = None) -> dict:
    """Precision, recall and F-score of a map cloud against a reference cloud, per tolerance.

    precision: share of map points within the tolerance of a point of
    ``precision_reference`` (default: ``reference``); recall: share of ``reference`` points
    within it of a map point; F their harmonic mean. ``error`` stats are the map points'
    distances to the precision reference (the map's error), ``completeness`` stats the
    reference points' distances to the map.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    Rp = R if precision_reference is None else np.asarray(precision_reference,
                                                          dtype=np.float64).reshape(-1, 3)
    d_pr = nearest_distance(P, Rp)
    d_rp = nearest_distance(R, P)
    out: dict = {"map_points": int(len(P)), "reference_points": int(len(R)),
                 "precision_reference_points": int(len(Rp))}
    fin = d_pr[np.isfinite(d_pr)]
    out["error_median_m"] = float(np.median(fin)) if fin.size else None
    out["error_mean_m"] = float(np.mean(fin)) if fin.size else None
    out["error_p90_m"] = float(np.percentile(fin, 90)) if fin.size else None
    fin = d_rp[np.isfinite(d_rp)]
    out["completeness_median_m"] = float(np.median(fin)) if fin.size else None
    per = {}
    for tol in tolerances_m:
        p = float(np.mean(d_pr <= tol)) if d_pr.size else 0.0
        r = float(np.mean(d_rp <= tol)) if d_rp.size else 0.0
        per[f"{float(tol):g}"] = {"tolerance_m": float(tol), "precision": p, "recall": r,
                                  "fscore": 2 * p * r / (p + r) if p + r > 0 else 0.0}
    out["at"] = per
    return out
