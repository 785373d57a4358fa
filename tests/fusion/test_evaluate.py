"""Map accuracy metrics on constructed cases with known answers."""

from __future__ import annotations

import json

import numpy as np
from tsmap.fusion import cloud_to_reference, map_accuracy


def _plane_grid(step: float, half: float, z: float = 0.0) -> np.ndarray:
    g = np.arange(-half, half + 1e-9, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def _plane_mesh(step: float, half: float, z: float):
    g = np.arange(-half, half + 1e-9, step)
    n = len(g)
    x, y = np.meshgrid(g, g)
    V = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    return V, F


def test_map_accuracy_of_an_offset_plane():
    # The true surface is z = 0; the "map" is the same plane lifted by 0.03 m over half the
    # sampled area, so: accuracy 0.03 everywhere, completeness 1/2 of the samples (x > 0 are
    # farther than 2 voxels from the map: the map covers x in [-1, 0]).
    Vall, F = _plane_mesh(0.05, 1.0, 0.03)
    keep = Vall[:, 0] <= 1e-9
    remap = -np.ones(len(Vall), int)
    remap[keep] = np.arange(keep.sum())
    V = Vall[keep]
    F = remap[F]
    F = F[(F >= 0).all(axis=1)]
    samples = _plane_grid(0.1, 1.0)
    samples = samples[np.abs(samples[:, 0]) > 0.25]  # away from the map's edge
    r = map_accuracy(V, lambda p: np.abs(p[:, 2]), samples, voxel_size=0.1)
    assert abs(r["accuracy_mean_m"] - 0.03) < 1e-9 and abs(r["accuracy_p90_m"] - 0.03) < 1e-9
    assert abs(r["accuracy_mean_vox"] - 0.3) < 1e-6
    assert r["accuracy_within_2vox"] == 1.0
    left = np.mean(samples[:, 0] < 0)
    assert abs(r["completeness"] - left) < 1e-9
    assert r["completeness_method"] == "nearest_vertex"
    rt = map_accuracy(V, lambda p: np.abs(p[:, 2]), samples, voxel_size=0.1, mesh_triangles=F)
    assert rt["completeness_method"] == "point_to_triangle"
    assert abs(rt["completeness"] - left) < 1e-9
    # Point-to-triangle is exact: covered samples are 0.03 m from the lifted plane, while
    # the nearest vertex is farther for samples between vertices.
    covered = samples[samples[:, 0] < 0]
    on = map_accuracy(V, lambda p: np.abs(p[:, 2]), covered, 0.1, mesh_triangles=F)
    assert abs(on["completeness_dist_p90_m"] - 0.03) < 1e-5
    nv = map_accuracy(V, lambda p: np.abs(p[:, 2]), covered + [0.025, 0.025, 0], 0.1)
    assert nv["completeness_dist_median_m"] > 0.04
    json.dumps(r)
    json.dumps(rt)


def test_map_accuracy_outliers_and_empty():
    V = np.array([[0, 0, 0.0], [0, 0, 0.5]])
    r = map_accuracy(V, lambda p: np.abs(p[:, 2]), np.array([[0, 0, 0.0]]), voxel_size=0.1)
    assert r["accuracy_within_2vox"] == 0.5 and abs(r["accuracy_mean_m"] - 0.25) < 1e-12
    e = map_accuracy(np.zeros((0, 3)), lambda p: np.abs(p[:, 2]), np.ones((4, 3)), 0.1)
    assert e["completeness"] == 0.0 and e["accuracy_mean_m"] is None
    json.dumps(e)


def test_cloud_to_reference_shifted_copy():
    ref = _plane_grid(0.1, 2.0)
    pts = ref + [0.0, 0.0, 0.05]
    r = cloud_to_reference(pts, ref, threshold_m=0.1)
    assert abs(r["accuracy_mean_m"] - 0.05) < 1e-9 and abs(r["completeness_mean_m"] - 0.05) < 1e-9
    assert r["precision"] == 1.0 and r["recall"] == 1.0 and r["fscore"] == 1.0
    # Half the reference missing from the map: recall 1/2, precision unchanged.
    half = pts[pts[:, 0] < -1e-9]
    r2 = cloud_to_reference(half, ref, threshold_m=0.1)
    assert r2["precision"] == 1.0
    assert abs(r2["recall"] - np.mean(ref[:, 0] < 0.1 - 1e-9)) < 0.03
    # A far outlier is counted unless cropped by max_distance_m.
    out = np.vstack([pts, [[0, 0, 10.0]]])
    assert cloud_to_reference(out, ref, 0.1)["precision"] < 1.0
    assert cloud_to_reference(out, ref, 0.1, max_distance_m=1.0)["precision"] == 1.0
    json.dumps(r2)
