"""PLY/PCD files written by us and read back by Open3D (an independent reader)."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.core import OutputError
from tsmap.fusion import Mesh, PointCloud, read_ply, write_pcd, write_ply


def _cloud(n: int = 500, normals: bool = True) -> PointCloud:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True) if normals else None
    return PointCloud(pts, cols, nrm)


def _mesh() -> Mesh:
    # A unit cube: 8 vertices, 12 triangles.
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    c = (v * 255).astype(np.uint8)
    return Mesh(v, f, c, v - 0.5)


@pytest.mark.parametrize("normals", [True, False])
def test_ply_cloud_roundtrip_through_open3d(tmp_path, normals):
    import open3d as o3d

    cloud = _cloud(normals=normals)
    path = write_ply(tmp_path / "cloud.ply", cloud)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    pcd = o3d.io.read_point_cloud(str(path))
    assert len(pcd.points) == len(cloud)
    assert np.allclose(np.asarray(pcd.points), cloud.points, atol=1e-6)
    got = np.rint(np.asarray(pcd.colors) * 255).astype(np.uint8)
    assert np.array_equal(got, cloud.colors)
    assert pcd.has_normals() == normals
    if normals:
        assert np.allclose(np.asarray(pcd.normals), cloud.normals, atol=1e-6)
    back = read_ply(path)
    assert isinstance(back, PointCloud) and np.array_equal(back.colors, cloud.colors)
    assert not list(tmp_path.glob("*.tmp"))


def test_ply_mesh_roundtrip_through_open3d(tmp_path):
    import open3d as o3d

    mesh = _mesh()
    path = write_ply(tmp_path / "mesh.ply", mesh)
    m = o3d.io.read_triangle_mesh(str(path))
    assert len(m.vertices) == 8 and len(m.triangles) == 12
    assert np.array_equal(np.asarray(m.triangles), mesh.triangles)
    assert np.array_equal(np.rint(np.asarray(m.vertex_colors) * 255).astype(np.uint8),
                          mesh.colors)
    m.compute_triangle_normals()
    assert m.is_watertight()
    assert abs(m.get_volume() - 1.0) < 1e-6
    back = read_ply(path)
    assert isinstance(back, Mesh) and np.array_equal(back.triangles, mesh.triangles)


def test_pcd_through_open3d(tmp_path):
    import open3d as o3d

    cloud = _cloud()
    path = write_pcd(tmp_path / "cloud.pcd", cloud)
    pcd = o3d.io.read_point_cloud(str(path))
    assert len(pcd.points) == len(cloud)
    assert np.allclose(np.asarray(pcd.points), cloud.points, atol=1e-6)
    got = np.rint(np.asarray(pcd.colors) * 255).astype(np.uint8)
    assert np.array_equal(got, cloud.colors)
    assert np.allclose(np.asarray(pcd.normals), cloud.normals, atol=1e-6)


def test_write_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "out" / "cloud.ply"
    write_ply(path, _cloud(10))
    first = path.read_bytes()
    write_ply(path, _cloud(20))
    assert path.read_bytes() != first
    assert [p.name for p in path.parent.iterdir()] == ["cloud.ply"]


def test_export_errors_name_the_problem(tmp_path):
    bad = PointCloud(np.zeros((5, 3), np.float32), np.zeros((4, 3), np.uint8))
    with pytest.raises(OutputError, match="colours"):
        write_ply(tmp_path / "x.ply", bad)
    m = _mesh()
    m.triangles = m.triangles + 10
    with pytest.raises(OutputError, match="triangle indices"):
        write_ply(tmp_path / "m.ply", m)
    with pytest.raises(OutputError, match="PCD"):
        write_pcd(tmp_path / "m.pcd", _mesh())


def test_empty_cloud_and_mesh(tmp_path):
    empty = PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    assert len(read_ply(write_ply(tmp_path / "e.ply", empty))) == 0
    em = Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
              np.zeros((0, 3), np.uint8))
    assert write_ply(tmp_path / "em.ply", em).is_file()
