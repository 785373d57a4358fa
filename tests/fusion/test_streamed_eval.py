"""Scoring and drawing a mesh PLY a run of the file at a time: the figures and pictures of
the mesh in memory."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.core import TsmapError
from tsmap.core.geometry import make_pose, rotation_from_axis_angle
from tsmap.fusion import Mesh, evaluate, map_accuracy, write_ply
from tsmap.fusion.evaluate import _Values, map_accuracy_streamed
from tsmap.fusion.export import PlyChunks
from tsmap.fusion.render import render_mesh, render_ply


def _wavy_mesh(n: int = 90, step: float = 0.1, seed: int = 0) -> Mesh:
    """A rippled ground sheet near y = 0 with jittered vertices."""
    rng = np.random.default_rng(seed)
    g = np.arange(n) * step
    x, z = np.meshgrid(g, g)
    y = 0.05 * np.sin(x * 3.0) * np.cos(z * 2.0) + rng.normal(0, 0.01, x.shape)
    V = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)  # the ground: y is down
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    # Each cell's two triangles together, in sheet order, as a rolled-out map's pieces come.
    F = np.stack([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)],
                 1).reshape(-1, 3)
    C = rng.integers(0, 256, (len(V), 3), dtype=np.uint8)
    return Mesh(V.astype(np.float32), F.astype(np.int32), C)


def test_streamed_accuracy_gives_the_figures_of_the_mesh_in_memory(tmp_path, monkeypatch):
    # Runs of a few hundred triangles, and a near range that leaves part of the visible
    # surface to the pass over the whole mesh.
    monkeypatch.setattr(evaluate, "_RUN", 1000)
    monkeypatch.setattr(evaluate, "_TRI_RUN", 700)
    monkeypatch.setattr(evaluate, "_NEAR_M", 1.5)
    mesh = _wavy_mesh()
    path = write_ply(tmp_path / "mesh.ply", mesh)
    T = make_pose(rotation_from_axis_angle([0.1, -0.2, 0.3]), [2.0, -1.0, 0.5])
    truth = lambda P: np.abs((P - T[:3, 3]) @ T[:3, 1])  # noqa: E731 (the plane y = 0, placed by T)
    rng = np.random.default_rng(1)
    # The visible surface: the sheet's plane over a wider area than the map, in groups.
    u = rng.uniform(-4, 13, (6000, 2))
    local = np.stack([u[:, 0], np.zeros(6000), u[:, 1]], 1)
    samples = local @ T[:3, :3].T + T[:3, 3]
    groups = np.array_split(samples[np.argsort(local[:, 0])], 7)
    got = map_accuracy_streamed(PlyChunks(path), truth, groups, 0.1, world_from_map=T)
    assert not list(tmp_path.glob(".accuracy-*"))  # the spilled distances are gone
    V = mesh.vertices.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    want = map_accuracy(V, truth, samples, 0.1, mesh_triangles=mesh.triangles)
    assert set(got) == set(want)
    d = evaluate._triangle_distance(samples, V, mesh.triangles)
    assert (d > 1.5).sum() > 500  # the pass over the whole mesh is taken
    for key, value in want.items():
        if key.startswith("completeness_dist"):
            # A sample nearest to an edge two triangles share gets either one's float32
            # distance, whichever the scene of the triangles near its group meets first.
            assert got[key] == pytest.approx(value, abs=1e-6), key
        elif key.endswith(("_mean_m", "_mean_vox")):
            assert got[key] == pytest.approx(value, rel=1e-12), key  # summed in runs
        else:
            assert got[key] == value, key


@pytest.mark.parametrize("n", [1, 2, 999, 1000, 4097])
def test_values_order_statistics_are_numpys(tmp_path, monkeypatch, n):
    monkeypatch.setattr(evaluate, "_RUN", 300)
    rng = np.random.default_rng(n)
    x = np.round(rng.gamma(1.5, 2.0, n), 2)  # ties, a long tail
    vals = _Values(tmp_path / "v.f8")
    for part in np.array_split(x, 5):
        vals.add(part)
    vals.done()
    s = vals.stats("d")
    assert s["d_median_m"] == float(np.median(x))
    assert s["d_p90_m"] == float(np.percentile(x, 90))
    assert s["d_mean_m"] == pytest.approx(float(np.mean(x)), rel=1e-12)
    ranks = [0, n // 3, n - 1]
    assert vals.ranked(ranks) == {r: float(np.sort(x)[r]) for r in ranks}


@pytest.mark.parametrize("view", ["top", "perspective"])
def test_a_mesh_drawn_in_runs_is_the_mesh_drawn_whole(tmp_path, view):
    mesh = _wavy_mesh(60)
    ply = PlyChunks(write_ply(tmp_path / "mesh.ply", mesh))
    whole = render_mesh(mesh, 320, 180, view)
    assert (whole != 245).any(axis=2).mean() > 0.2  # the sheet fills the picture
    np.testing.assert_array_equal(render_ply(ply, 320, 180, view, run=ply.n_faces), whole)
    runs = render_ply(ply, 320, 180, view, run=500)
    # Runs differ only where two fragments of a pixel are equally near (shared edges).
    assert (runs != whole).any(axis=2).mean() < 0.002


def test_ply_chunks_reads_what_write_ply_wrote_and_refuses_other_files(tmp_path):
    mesh = _wavy_mesh(20)
    ply = PlyChunks(write_ply(tmp_path / "mesh.ply", mesh))
    assert (ply.n_vertices, ply.n_faces) == (mesh.num_vertices, mesh.num_triangles)
    np.testing.assert_array_equal(ply.points(5, 50), mesh.vertices[5:55])
    np.testing.assert_array_equal(ply.triangles(100, 30), mesh.triangles[100:130])
    tris, first, rec = next(ply.triangle_chunks(40))
    np.testing.assert_array_equal(ply.colors(rec), mesh.colors[first:first + len(rec)])
    assert first == mesh.triangles[:40].min() and len(rec) == mesh.triangles[:40].max() + 1
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(TsmapError, match="ascii.ply: not a binary little-endian PLY"):
        PlyChunks(tmp_path / "ascii.ply")
    cut = tmp_path / "cut.ply"
    cut.write_bytes((tmp_path / "mesh.ply").read_bytes()[:-7])
    with pytest.raises(TsmapError, match="cut.ply: .* bytes, expected"):
        PlyChunks(cut)
