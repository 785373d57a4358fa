"""TsdfMap against analytic plane worlds: geometry, persistence, growth, rolling, weighting."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fusion_testlib import PlaneWorld, checker_color, corridor_world, orbit_poses
from tsmap.core import ConfigError, FrameError, StereoCalib
from tsmap.core.geometry import make_pose
from tsmap.fusion import TsdfConfig, TsdfMap


def _integrate(tsdf: TsdfMap, world: PlaneWorld, calib, poses, **kw):
    for T in poses:
        d = world.depth(calib, T)
        tsdf.integrate(d, checker_color(d), calib, T, **kw)
    return tsdf


def _grid_state(tsdf: TsdfMap) -> dict:
    """Block coordinate -> (tsdf, weight, colour) arrays, independent of buffer order."""
    keys, buf = tsdf._grid.keys()
    vals = {a: tsdf._grid.values(a, buf) for a in ("tsdf", "weight", "color")}
    order = np.lexsort(keys.T)
    return {"keys": keys[order], **{a: v[order] for a, v in vals.items()}}


def test_plane_mesh_lies_on_the_planes(small_calib, wall_world):
    tsdf = _integrate(TsdfMap(TsdfConfig(voxel_size=0.1)), wall_world, small_calib,
                      orbit_poses(6))
    mesh = tsdf.extract_mesh()
    assert mesh.num_triangles > 1000
    err = wall_world.distance(mesh.vertices) / 0.1  # in voxels
    # Marching cubes on an exact projective TSDF: sub-voxel everywhere, tiny on average.
    assert err.mean() < 0.1
    assert err.max() < 0.5
    cloud = tsdf.extract_point_cloud()
    assert len(cloud) > 1000
    assert (wall_world.distance(cloud.points) / 0.1).mean() < 0.1
    # Normals are unit vectors, perpendicular to the wall on the wall.
    on_wall = np.abs(cloud.points[:, 2] - 6.03) < 0.02
    n = cloud.normals[on_wall]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-3)
    assert np.median(np.abs(n[:, 2])) > 0.99
    assert mesh.colors.dtype == np.uint8 and mesh.triangles.dtype == np.int32
    # Red channel of the input is constant 200: the fused colour keeps it.
    assert np.abs(mesh.colors[:, 0].astype(int) - 200).max() <= 1


def test_custom_integrator_matches_open3d(small_calib, wall_world):
    """The numpy integrator with unit weights reproduces Open3D's built-in one."""
    poses = orbit_poses(4)
    ref = _integrate(TsdfMap(TsdfConfig()), wall_world, small_calib, poses)
    ones = np.ones((small_calib.height, small_calib.width), np.float32)
    mine = _integrate(TsdfMap(TsdfConfig()), wall_world, small_calib, poses, weight=ones)
    a, b = _grid_state(ref), _grid_state(mine)
    assert np.array_equal(a["keys"], b["keys"])
    assert np.array_equal(a["weight"], b["weight"])
    assert np.abs(a["tsdf"] - b["tsdf"]).max() < 1e-5
    seen = a["weight"][..., 0] > 0
    assert np.abs(a["color"][seen] - b["color"][seen]).max() < 1e-3


def test_per_pixel_weight_zero_skips_pixels(small_calib, wall_world):
    T = make_pose()
    d = wall_world.depth(small_calib, T)
    w = np.ones_like(d)
    w[:, : small_calib.width // 2] = 0  # left half ignored
    tsdf = TsdfMap(TsdfConfig())
    tsdf.integrate(d, checker_color(d), small_calib, T, weight=w)
    pts = tsdf.extract_point_cloud().points
    assert len(pts) > 100
    # Left-half pixels see x < 0 (up to a block of allocation slack, which stays unobserved).
    assert pts[:, 0].min() > -0.2


def _canonical_triangles(mesh) -> np.ndarray:
    """Triangles as rows of their 9 vertex coordinates (+ colours), rotated so the smallest
    vertex comes first (orientation kept), sorted: comparable across vertex orders."""
    tv = mesh.vertices[mesh.triangles]  # M x 3 x 3
    key = np.lexsort(tv.transpose(2, 0, 1)[::-1].reshape(3, -1)).reshape(-1)
    rank = np.empty_like(key)
    rank[key] = np.arange(key.size)
    first = rank.reshape(-1, 3).argmin(axis=1)
    roll = (np.arange(3)[None, :] + first[:, None]) % 3
    tri = np.take_along_axis(mesh.triangles, roll, axis=1)
    rows = np.concatenate([mesh.vertices[tri].reshape(-1, 9),
                           mesh.colors[tri].reshape(-1, 9).astype(np.float32)], axis=1)
    return rows[np.lexsort(rows.T[::-1])]


def test_save_load_roundtrip_and_resume(tmp_path, small_calib, wall_world):
    poses = orbit_poses(6)
    cfg = TsdfConfig(voxel_size=0.1, initial_block_count=64)
    full = _integrate(TsdfMap(cfg), wall_world, small_calib, poses)
    half = _integrate(TsdfMap(TsdfConfig(**vars(cfg))), wall_world, small_calib, poses[:3])
    path = tmp_path / "run" / "tsdf.npz"
    half.save(path)
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    loaded = TsdfMap.load(path)
    assert loaded.config == half.config
    assert loaded.num_blocks == half.num_blocks and loaded.num_integrated == 3
    m0, m1 = half.extract_mesh(), loaded.extract_mesh()
    assert m0.num_triangles > 0
    # Same triangles (extraction order follows the hash map's buffer order, which may differ).
    assert np.array_equal(_canonical_triangles(m0), _canonical_triangles(m1))
    c0, c1 = half.extract_point_cloud(), loaded.extract_point_cloud()
    o0, o1 = np.lexsort(c0.points.T), np.lexsort(c1.points.T)
    assert np.array_equal(c0.points[o0], c1.points[o1])
    assert np.array_equal(c0.colors[o0], c1.colors[o1])
    # Resuming from the file gives the same map as never stopping.
    _integrate(loaded, wall_world, small_calib, poses[3:])
    a, b = _grid_state(full), _grid_state(loaded)
    assert np.array_equal(a["keys"], b["keys"])
    assert np.array_equal(a["tsdf"], b["tsdf"]) and np.array_equal(a["weight"], b["weight"])


def test_load_rejects_foreign_files(tmp_path):
    from tsmap.core import TsmapError

    bad = tmp_path / "tsdf.npz"
    np.savez(bad, something=np.zeros(3))
    with pytest.raises(TsmapError, match="tsdf.npz"):
        TsdfMap.load(bad)
    with pytest.raises(TsmapError, match="no such"):
        TsdfMap.load(tmp_path / "missing.npz")


def test_blocks_grow_beyond_initial_count(small_calib):
    world = corridor_world()
    poses = [make_pose(None, [0, 0, 0.8 * i]) for i in range(25)]
    cfg = dict(voxel_size=0.2, depth_max=8.0)
    small = _integrate(TsdfMap(TsdfConfig(initial_block_count=4, **cfg)), world, small_calib,
                       poses)
    big = _integrate(TsdfMap(TsdfConfig(initial_block_count=20000, **cfg)), world, small_calib,
                     poses)
    assert small.num_blocks > 50 * 4
    assert small.num_blocks == big.num_blocks
    a, b = _grid_state(small), _grid_state(big)
    assert np.array_equal(a["keys"], b["keys"]) and np.array_equal(a["tsdf"], b["tsdf"])
    assert small.memory_bytes < big.memory_bytes


def test_rolling_mode_bounds_blocks_and_keeps_the_early_map(tmp_path, small_calib):
    world = corridor_world()
    poses = [make_pose(None, [0, 0, 1.0 * i]) for i in range(60)]
    cfg = dict(voxel_size=0.2, depth_max=8.0, initial_block_count=64)
    full = TsdfMap(TsdfConfig(**cfg))
    rolling = TsdfMap(TsdfConfig(rolling_radius_m=12.0, **cfg))
    peak_full = peak_rolling = 0
    for T in poses:
        d = world.depth(small_calib, T)
        c = checker_color(d)
        full.integrate(d, c, small_calib, T)
        rolling.integrate(d, c, small_calib, T)
        peak_full = max(peak_full, full.num_blocks)
        peak_rolling = max(peak_rolling, rolling.num_blocks)
    # Bounded: the live grid only holds the blocks within the radius (~a fixed count).
    assert peak_rolling < 0.4 * peak_full
    assert rolling.num_blocks < peak_rolling * 1.01 + 1
    c_full, c_roll = full.extract_point_cloud(), rolling.extract_point_cloud()
    early = c_roll.points[:, 2] < 15.0
    assert early.sum() > 500  # the region rolled out long ago is still in the cloud
    assert world.distance(c_roll.points).max() < 0.5 * 0.2
    # Nothing lost, nothing doubled: the rolled map is the full map.
    assert len(c_roll) == len(c_full)
    key = np.round(c_full.points, 4)
    assert np.array_equal(np.unique(key, axis=0), np.unique(np.round(c_roll.points, 4), axis=0))
    m_full, m_roll = full.extract_mesh(), rolling.extract_mesh()
    assert m_roll.num_triangles == m_full.num_triangles
    assert m_roll.num_vertices == m_full.num_vertices  # seams welded
    # Rolled-out pieces survive save/load.
    rolling.save(tmp_path / "tsdf.npz")
    again = TsdfMap.load(tmp_path / "tsdf.npz")
    assert len(again.extract_point_cloud()) == len(c_roll)
    assert again.extract_mesh().num_triangles == m_roll.num_triangles


def _voxel_positions(state: dict, voxel_size: float, r: int = 8) -> np.ndarray:
    """World positions (K, r, r, r, 3) of the voxels of a _grid_state (index [b, z, y, x])."""
    zz, yy, xx = np.meshgrid(np.arange(r), np.arange(r), np.arange(r), indexing="ij")
    local = np.stack([xx, yy, zz], -1)
    return (state["keys"][:, None, None, None, :] * r + local[None]) * voxel_size


def test_stereo_weighting_reduces_error_on_noisy_depth():
    """A wall approached from 20 m to 3 m with 0.5 px disparity noise.

    Far observations are ~40x noisier in depth than near ones (sigma_z ~ z^2); weighting by
    1/sigma_z^2 lets the near ones dominate the running average. For a wall perpendicular to
    the optical axis the projective TSDF is known exactly (clip((20.03 - z)/trunc, -1, 1))
    for every camera, so the fused values can be scored directly: with stereo weighting
    they are closer to the truth than with uniform weights (fixed seed, same noisy depths).
    """
    calib = StereoCalib(fx=400.0, fy=400.0, cx=79.5, cy=47.5, baseline_m=0.54, width=160,
                        height=96)
    wall = 20.03
    world = PlaneWorld([((0, 0, -1), -wall)])
    rng = np.random.default_rng(0)
    frames = []
    for i in range(18):
        T = make_pose(None, [0.05 * np.sin(i), 0.0, 1.0 * i])
        d = world.depth(calib, T)
        disp = calib.fx_baseline / d + rng.normal(0.0, 0.5, d.shape)
        noisy = np.where(disp > 0.5, calib.fx_baseline / np.maximum(disp, 1e-3), 0.0)
        frames.append((T, noisy.astype(np.float32)))
    rms = {}
    for mode in ("uniform", "stereo"):
        cfg = TsdfConfig(voxel_size=0.1, weighting=mode)
        tsdf = TsdfMap(cfg)
        for T, d in frames:
            tsdf.integrate(d, checker_color(d), calib, T)
        st = _grid_state(tsdf)
        P = _voxel_positions(st, 0.1)
        trunc = cfg.trunc_voxels * cfg.voxel_size
        # Inside the band, on the part of the wall that the nearest camera sees too.
        sel = ((np.abs(wall - P[..., 2]) < 0.5 * trunc) & (np.abs(P[..., 0]) < 0.5)
               & (np.abs(P[..., 1]) < 0.4) & (st["weight"][..., 0] > 0))
        truth = np.clip((wall - P[..., 2]) / trunc, -1.0, 1.0)
        rms[mode] = float(np.sqrt(np.mean((st["tsdf"][..., 0][sel] - truth[sel]) ** 2)))
        assert sel.sum() > 300
    assert rms["stereo"] < 0.5 * rms["uniform"], rms


def test_stereo_weights_follow_depth_squared(small_calib):
    tsdf = TsdfMap(TsdfConfig(weighting="stereo", stereo_weight_min=1e-6))
    z = np.array([[1.0, 5.0, 10.0, 20.0]], np.float32)
    calib = StereoCalib(small_calib.fx, small_calib.fy, 1.5, 0.0, small_calib.baseline_m, 4, 1)
    w = tsdf._observation_weight(z, calib)[0]
    sigma = z[0] ** 2 * 0.5 / calib.fx_baseline
    expect = np.clip((0.05 / sigma) ** 2, 1e-6, 1.0)
    assert np.allclose(w, expect, rtol=1e-5)
    assert w[0] == 1.0 and w[3] < w[2] < w[1]


def test_integrate_rejects_bad_inputs(small_calib):
    tsdf = TsdfMap(TsdfConfig())
    d = np.full((small_calib.height, small_calib.width), 5.0, np.float32)
    c = np.zeros(d.shape + (3,), np.uint8)
    with pytest.raises(FrameError, match="depth of shape"):
        tsdf.integrate(d[:-1], c, small_calib, np.eye(4))
    with pytest.raises(FrameError, match="colour"):
        tsdf.integrate(d, c[:, :-1], small_calib, np.eye(4))
    with pytest.raises(FrameError, match="world_from_cam"):
        tsdf.integrate(d, c, small_calib, np.full((4, 4), np.nan))
    # Depth outside [depth_min, depth_max] and non-finite depth are ignored, not fused.
    junk = np.where(np.arange(d.size).reshape(d.shape) % 2, np.inf, 0.1).astype(np.float32)
    tsdf.integrate(junk, c, small_calib, np.eye(4))
    assert tsdf.num_blocks == 0 and tsdf.num_integrated == 1
    assert len(tsdf.extract_point_cloud()) == 0 and tsdf.extract_mesh().num_triangles == 0


@pytest.mark.parametrize("field,value", [("voxel_size", 0.0), ("weighting", "median"),
                                          ("device", "tpu"), ("block_resolution", 7),
                                          ("rolling_radius_m", -1.0), ("depth_max", 0.1)])
def test_config_validation_names_the_field(field, value):
    """Made or replaced, a config rejects the value naming its own field alone (the loader
    prefixes the section)."""
    with pytest.raises(ConfigError, match=f"^{field}=") as made:
        TsdfConfig(**{field: value})
    assert made.value.key == field
    with pytest.raises(ConfigError, match=f"^{field}="):
        dataclasses.replace(TsdfConfig(), **{field: value})


def test_cuda_without_a_cuda_device_names_the_field():
    import open3d as o3d

    if o3d.core.cuda.is_available():
        pytest.skip("this Open3D build sees a CUDA device")
    with pytest.raises(ConfigError, match="^device='cuda'"):
        TsdfMap(TsdfConfig(device="cuda"))
    assert TsdfMap(TsdfConfig(device="auto")).device == "CPU:0"


def test_import_is_light():
    import subprocess
    import sys

    code = ("import sys, tsmap.fusion, tsmap.fusion.tsdf, tsmap.fusion.export, "
            "tsmap.fusion.render, tsmap.fusion.evaluate; print('open3d' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_device_generic_update_matches_numpy_update(small_calib, wall_world):
    """The tensor-indexing update (the one CUDA grids use) equals the numpy-view one."""
    poses = orbit_poses(3)
    a = TsdfMap(TsdfConfig(weighting="stereo"))
    b = TsdfMap(TsdfConfig(weighting="stereo"))
    b._tensor_update = True
    _integrate(a, wall_world, small_calib, poses)
    _integrate(b, wall_world, small_calib, poses)
    sa, sb = _grid_state(a), _grid_state(b)
    assert np.array_equal(sa["keys"], sb["keys"])
    for f in ("tsdf", "weight", "color"):
        assert np.allclose(sa[f], sb[f], atol=1e-5), f
    assert sa["weight"].max() > 0
