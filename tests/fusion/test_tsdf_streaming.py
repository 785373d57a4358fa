"""Rolling TSDF with the rolled-out surface streamed to part files: bounded memory, and the
exported map is the map a TSDF that never dropped a block would give (corridor world)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fusion_testlib import canonical_triangles, checker_color, corridor_world
from tsmap.core.geometry import make_pose
from tsmap.fusion import TsdfConfig, TsdfMap, export, rolling
from tsmap.fusion.cleanup import remove_floaters
from tsmap.fusion.export import read_ply, write_ply
from tsmap.fusion.types import concat_clouds, concat_meshes

CFG = dict(voxel_size=0.2, depth_max=8.0, initial_block_count=64)
POSES = [make_pose(None, [0.0, 0.0, 1.0 * i]) for i in range(60)]


def _points(cloud) -> np.ndarray:
    return np.unique(np.round(cloud.points.astype(np.float64), 5), axis=0)


def _fuse(tsdf: TsdfMap, calib, poses, world, peak: list | None = None) -> TsdfMap:
    for T in poses:
        d = world.depth(calib, T)
        tsdf.integrate(d, checker_color(d), calib, T)
        if peak is not None:
            peak.append((tsdf.num_blocks, tsdf._surface._bytes))  # pending, not the preview
    return tsdf


@pytest.fixture(scope="module")
def full_map(small_calib_module):
    return _fuse(TsdfMap(TsdfConfig(**CFG)), small_calib_module, POSES, corridor_world())


@pytest.fixture(scope="module")
def small_calib_module():
    from tsmap.core import StereoCalib

    return StereoCalib(fx=180.0, fy=180.0, cx=79.5, cy=47.5, baseline_m=0.54, width=160,
                       height=96)


def test_derived_radius_is_the_farthest_fused_voxel(small_calib_module):
    c = small_calib_module
    tsdf = TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG))
    world = corridor_world()
    _fuse(tsdf, c, POSES[:1], world)
    corner = math.hypot(80.0 / 180.0, 48.0 / 180.0)  # outer edge of the corner pixel
    expected = 8.0 * math.sqrt(1 + corner ** 2) + 6 * 0.2 + 0.5 * math.sqrt(3) * 1.6 + 0.2
    assert tsdf.rolling_radius_m == pytest.approx(expected)


def test_streamed_map_equals_the_full_map_in_bounded_memory(tmp_path, monkeypatch,
                                                           small_calib_module, full_map):
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    peak: list = []
    parts = tmp_path / "map_parts"
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG), parts_dir=parts),
                   small_calib_module, POSES, corridor_world(), peak)
    blocks = np.array([p[0] for p in peak])
    # The grid holds only the blocks within the radius: flat once the drive is under way.
    assert blocks[-20:].max() < 0.5 * full_map.num_blocks
    assert blocks[-20:].max() <= blocks[20:40].max() * 1.05
    # The rolled-out surface went to disk, several parts; memory holds at most one part.
    assert rolled._surface.parts >= 3
    assert len(list(parts.glob("part_*.npz"))) == rolled._surface.parts
    assert max(p[1] for p in peak) < 2 * (64 << 10)
    # Nothing lost, nothing doubled, seams welded: the full map, triangle for triangle.
    c_full, c_roll = full_map.extract_point_cloud(), rolled.extract_point_cloud()
    assert len(c_roll) == len(c_full)
    np.testing.assert_array_equal(_points(c_roll), _points(c_full))
    m_full, m_roll = full_map.extract_mesh(), rolled.extract_mesh()
    assert m_roll.num_vertices == m_full.num_vertices
    assert m_roll.num_triangles == m_full.num_triangles
    np.testing.assert_allclose(canonical_triangles(m_roll), canonical_triangles(m_full), atol=1e-5)
    # The streaming export writes the same map.
    sizes = rolled.write_map(tmp_path / "cloud.ply", tmp_path / "mesh.ply")
    assert (sizes["cloud_points"], sizes["mesh_vertices"], sizes["mesh_triangles"]) == (
        len(c_full), m_full.num_vertices, m_full.num_triangles)
    c_file, m_file = read_ply(tmp_path / "cloud.ply"), read_ply(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(_points(c_file), _points(c_full))
    np.testing.assert_allclose(canonical_triangles(m_file), canonical_triangles(m_full), atol=1e-5)



class _SpeckledCorridor:
    """The corridor with, every 7th frame, a few 3x3 patches at half their true depth: the
    small floating pieces of surface a stereo mismatch leaves."""

    def __init__(self):
        self.world = corridor_world()
        self.calls = 0

    def depth(self, calib, T):
        d = self.world.depth(calib, T).copy()
        if self.calls % 7 == 3:
            for v, u in ((20, 30), (60, 120), (30, 100)):
                d[v:v + 3, u:u + 3] *= 0.5
        self.calls += 1
        return d


def test_streamed_clean_up_drops_what_the_map_in_memory_drops(tmp_path, monkeypatch,
                                                               small_calib_module):
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    full = _fuse(TsdfMap(TsdfConfig(**CFG)), small_calib_module, POSES, _SpeckledCorridor())
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG),
                           parts_dir=tmp_path / "map_parts"),
                   small_calib_module, POSES, _SpeckledCorridor())
    assert rolled._surface.parts >= 3
    mesh, cloud, expected = remove_floaters(full.extract_mesh(), full.extract_point_cloud(),
                                            50, CFG["voxel_size"])
    stats = rolled.write_map(tmp_path / "cloud.ply", tmp_path / "mesh.ply", 50)
    assert stats["components_removed"] == expected["components_removed"] > 0
    assert stats["triangles_removed"] == expected["triangles_removed"] > 0
    assert stats["points_removed"] == expected["points_removed"] > 0
    c_file, m_file = read_ply(tmp_path / "cloud.ply"), read_ply(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(_points(c_file), _points(cloud))
    np.testing.assert_allclose(canonical_triangles(m_file), canonical_triangles(mesh), atol=1e-5)

@pytest.mark.parametrize("keys_per_bucket", [1 << 21, 200])
def test_streamed_export_writes_the_files_of_the_map_in_memory(tmp_path, monkeypatch,
                                                                small_calib_module,
                                                                keys_per_bucket):
    """The export, holding a window of the map at a time, writes byte for byte the files of
    the whole map in memory (remove_floaters, then write_ply), also with the kept voxels in
    several buckets."""
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    monkeypatch.setattr(export, "_KEYS_PER_BUCKET", keys_per_bucket)
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG),
                           parts_dir=tmp_path / "map_parts"),
                   small_calib_module, POSES, _SpeckledCorridor())
    assert rolled._surface.parts >= 3
    # The grid's own extraction numbers its vertices in a thread-dependent order: both
    # exports take the same extraction.
    pieces = rolled._surface.with_live(rolled._live_mesh(), rolled._live_cloud())
    whole = concat_meshes([m for m in pieces.meshes(True) if m.num_vertices])
    mesh, cloud, expected = remove_floaters(whole, concat_clouds(list(pieces.clouds())), 50,
                                            CFG["voxel_size"])
    write_ply(tmp_path / "mesh_memory.ply", mesh)
    write_ply(tmp_path / "cloud_memory.ply", cloud)
    stats = export.write_map_ply(pieces, tmp_path / "cloud.ply", tmp_path / "mesh.ply",
                                 CFG["voxel_size"], 50)
    assert stats["components_removed"] == expected["components_removed"] > 0
    assert stats["points_removed"] == expected["points_removed"] > 0
    assert (tmp_path / "mesh.ply").read_bytes() == (tmp_path / "mesh_memory.ply").read_bytes()
    assert (tmp_path / "cloud.ply").read_bytes() == (tmp_path / "cloud_memory.ply").read_bytes()
    assert not list(tmp_path.glob(".export-*"))  # the bookkeeping files are gone


def test_a_radius_inside_the_view_splits_the_map(small_calib_module, full_map):
    """The check above can fail: a radius below the reach drops blocks still being fused."""
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=6.0, **CFG)), small_calib_module,
                   POSES, corridor_world())
    assert len(rolled.extract_point_cloud()) != len(full_map.extract_point_cloud())


def test_streamed_map_resumes_from_its_checkpoint(tmp_path, monkeypatch, small_calib_module,
                                                  full_map):
    """A crash after a checkpoint leaves parts the checkpoint does not know: the map loaded
    from the checkpoint ignores and replaces them, and ends as the uninterrupted map."""
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    world, c = corridor_world(), small_calib_module
    run = tmp_path / "run"
    first = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG), parts_dir=run / "map_parts"),
                  c, POSES[:30], world)
    first.save(run / "tsdf.npz")
    saved_parts = first._surface.parts
    _fuse(first, c, POSES[30:50], world)  # the frames the crash loses
    assert first._surface.parts > saved_parts
    resumed = _fuse(TsdfMap.load(run / "tsdf.npz"), c, POSES[30:], world)
    assert resumed.parts_dir == run / "map_parts"
    assert resumed.rolling_radius_m == pytest.approx(first.rolling_radius_m)
    np.testing.assert_array_equal(_points(resumed.extract_point_cloud()),
                                  _points(full_map.extract_point_cloud()))
    m = resumed.extract_mesh()
    assert m.num_vertices == full_map.extract_mesh().num_vertices
    np.testing.assert_allclose(canonical_triangles(m),
                               canonical_triangles(full_map.extract_mesh()), atol=1e-5)
    assert len(list((run / "map_parts").glob("part_*.npz"))) == resumed._surface.parts


def test_in_memory_rolling_map_survives_save_and_load(tmp_path, small_calib_module, full_map):
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG)), small_calib_module,
                   POSES, corridor_world())
    assert rolled.parts_dir is None and rolled._surface.n_points > 0
    rolled.save(tmp_path / "tsdf.npz")
    again = TsdfMap.load(tmp_path / "tsdf.npz")
    np.testing.assert_array_equal(_points(again.extract_point_cloud()),
                                  _points(full_map.extract_point_cloud()))
    assert again.extract_mesh().num_vertices == full_map.extract_mesh().num_vertices


def test_preview_thins_the_whole_route_within_its_budget(tmp_path, monkeypatch,
                                                         small_calib_module, full_map):
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    monkeypatch.setattr(rolling, "_PREVIEW_POINTS", 3000)
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG), parts_dir=tmp_path / "p"),
                   small_calib_module, POSES, corridor_world())
    full = _points(full_map.extract_point_cloud())
    live = len(rolled._live_cloud())
    preview = rolled.extract_preview_cloud()
    rolled_out = rolled._surface.n_points
    assert rolled_out > 4 * 3000
    assert len(preview) - live <= 3000  # the budget holds however long the route
    assert len(preview) - live > 3000 // 2  # and is used (stride doubles, at most halves it)
    # Every preview point is a map point, and the thinned part spans the route from its start.
    pts = _points(preview)
    assert len(np.setdiff1d(pts.view("f8,f8,f8"), full.view("f8,f8,f8"))) == 0
    assert preview.points[:, 2].min() < full[:, 2].min() + 1.0
    # After a load the preview is rebuilt from the parts: the same points.
    rolled.save(tmp_path / "tsdf.npz")
    again = TsdfMap.load(tmp_path / "tsdf.npz")
    np.testing.assert_array_equal(_points(again.extract_preview_cloud()), pts)


def test_a_format_1_map_loads_with_its_rolled_out_pieces_welded(tmp_path, small_calib_module):
    """Format 1 kept the rolled-out mesh unwelded (every piece its own vertices) and no seam
    table: it loads as the same map, its rolled-out surface welded once."""
    rolled = _fuse(TsdfMap(TsdfConfig(rolling_radius_m=0.0, **CFG)), small_calib_module,
                   POSES[:40], corridor_world())
    rolled.save(tmp_path / "tsdf.npz")
    with np.load(tmp_path / "tsdf.npz") as z:
        data = {k: z[k] for k in z.files}
    tris = data["kept_triangles"]
    assert len(tris) > 1000
    v1 = {k: v for k, v in data.items()
          if k != "format_version" and not k.startswith(("seam_", "surface_"))}
    for name in ("kept_vertices", "kept_vertex_colors", "kept_vertex_normals"):
        v1[name] = data[name][tris].reshape(-1, 3)
    v1["kept_triangles"] = np.arange(tris.size).reshape(-1, 3)
    np.savez(tmp_path / "v1.npz", **v1)
    old = TsdfMap.load(tmp_path / "v1.npz")
    for count in ("n_points", "n_vertices", "n_triangles"):
        assert getattr(old._surface, count) == getattr(rolled._surface, count)
    np.testing.assert_array_equal(_points(old.extract_point_cloud()),
                                  _points(rolled.extract_point_cloud()))
    np.testing.assert_array_equal(canonical_triangles(old.extract_mesh()),
                                  canonical_triangles(rolled.extract_mesh()))
