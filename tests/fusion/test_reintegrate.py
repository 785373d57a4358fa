"""A map that keeps its frames (fusion/framestore.py) and fuses itself again at new poses:
the same map at the same poses (within the stored precision), the old map moved by a rigid
correction, a rolling streamed rebuild equal to a fresh run, atomic replacement, resume."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_testlib import (
    PlaneWorld,
    canonical_triangles,
    checker_color,
    corridor_world,
    orbit_poses,
)
from scipy.spatial import cKDTree
from tsmap.core import FrameError, TsmapError
from tsmap.core.geometry import make_pose, rotation_from_axis_angle
from tsmap.fusion import TsdfConfig, TsdfMap, framestore, rolling

ROLL_CFG = dict(voxel_size=0.2, depth_max=8.0, initial_block_count=64, rolling_radius_m=0.0)
ROLL_POSES = [make_pose(None, [0.0, 0.0, 1.0 * i]) for i in range(36)]


def _grid_state(tsdf: TsdfMap) -> dict:
    """Block coordinate -> (tsdf, weight, colour) arrays, independent of buffer order."""
    keys, buf = tsdf._grid.keys()
    vals = {a: tsdf._grid.values(a, buf) for a in ("tsdf", "weight", "color")}
    order = np.lexsort(keys.T)
    return {"keys": keys[order], **{a: v[order] for a, v in vals.items()}}


def _points(cloud) -> np.ndarray:
    return np.unique(np.round(cloud.points.astype(np.float64), 5), axis=0)


def _weights(calib, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.uniform(0.2, 1.0, (calib.height, calib.width)).astype(np.float32)
            for _ in range(n)]


def _on_mm(depth: np.ndarray) -> np.ndarray:
    """Depth already on the store's 1 mm grid, so that storing it loses nothing."""
    return (np.rint(depth.astype(np.float64) / 1e-3) * 1e-3).astype(np.float32)


def _fuse(tsdf: TsdfMap, calib, world, poses, weights=None, first_index: int = 0,
          depth=lambda d: d, at=None) -> TsdfMap:
    """Fuse the views from ``poses``, placed at ``at`` (default: where they were seen)."""
    keeps = tsdf.frames is not None
    for k, T in enumerate(poses):
        d = depth(world.depth(calib, T))
        tsdf.integrate(d, checker_color(d), calib, T if at is None else at[k],
                       weight=None if weights is None else weights[k],
                       frame_index=first_index + k if keeps else None)
    return tsdf


def test_a_store_never_used_leaves_the_map_as_it_is(tmp_path, small_calib, wall_world):
    poses, w = orbit_poses(5), _weights(small_calib, 5)
    ref = _fuse(TsdfMap(TsdfConfig(voxel_size=0.1)), small_calib, wall_world, poses, w)
    kept = _fuse(TsdfMap(TsdfConfig(voxel_size=0.1), frames_dir=tmp_path / "frames"),
                 small_calib, wall_world, poses, w, first_index=40)
    a, b = _grid_state(ref), _grid_state(kept)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert kept.frames.order == [40, 41, 42, 43, 44]
    files = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert files == [f"frame_{i:08d}.npz" for i in range(40, 45)]
    assert kept.frames.disk_bytes == sum(p.stat().st_size
                                         for p in (tmp_path / "frames").iterdir())
    # 160x96 frames: depth, JPEG colour and weight (raw inputs: 169 KB per frame).
    assert kept.frames.disk_bytes / len(poses) < 26_000  # measured 21,965 B; 1.2x margin


def test_the_store_refuses_a_frame_without_index_or_twice(tmp_path, small_calib, wall_world):
    tsdf = TsdfMap(TsdfConfig(voxel_size=0.1), frames_dir=tmp_path / "frames")
    T = np.eye(4)
    d = wall_world.depth(small_calib, T)
    with pytest.raises(FrameError, match="frame_index"):
        tsdf.integrate(d, checker_color(d), small_calib, T)
    tsdf.integrate(d, checker_color(d), small_calib, T, frame_index=7)
    with pytest.raises(FrameError, match="frame 7 is already"):
        tsdf.integrate(d, checker_color(d), small_calib, T, frame_index=7)
    assert tsdf.num_integrated == 1
    assert TsdfMap(TsdfConfig()).frame_poses() == {}
    with pytest.raises(TsmapError, match="keeps no frames"):
        TsdfMap(TsdfConfig()).reintegrate({})


@pytest.mark.parametrize("color", ["png", "jpeg"])
def test_rebuilding_at_the_same_poses_gives_the_same_map(tmp_path, small_calib, wall_world,
                                                          color):
    poses, w = orbit_poses(6), _weights(small_calib, 6)
    ref = _fuse(TsdfMap(TsdfConfig(voxel_size=0.1)), small_calib, wall_world, poses, w)
    kept = _fuse(TsdfMap(TsdfConfig(voxel_size=0.1), frames_dir=tmp_path / "f",
                         frames_color=color), small_calib, wall_world, poses, w)
    out = kept.reintegrate({})
    assert out["frames"] == 6 and out["moved"] == 0 and out["ms"] > 0
    assert kept.num_integrated == 6
    a, b = _grid_state(ref), _grid_state(kept)
    np.testing.assert_array_equal(a["keys"], b["keys"])
    seen = a["weight"] > 0
    np.testing.assert_array_equal(seen, b["weight"] > 0)
    # Depth in 1 mm steps: |dz| <= 0.5 mm is 8.3e-4 of the 0.6 m truncation band.
    assert np.abs(a["tsdf"] - b["tsdf"])[seen].max() < 1.5e-3  # measured 8.5e-4
    # Weights of 0.2..1 in 1/255 steps: at most 0.5/255/0.2 = 0.98 % off.
    rel = np.abs(a["weight"] - b["weight"])[seen] / a["weight"][seen]
    assert rel.max() < 0.0105  # measured 0.95 %
    dc = np.abs(a["color"] - b["color"])[np.repeat(seen, 3, -1)].max()
    # Colour (0..255): PNG keeps it, only the weights move it; JPEG q95 on this image.
    assert dc < (0.5 if color == "png" else 6.0)  # measured 0.13 and 4.0
    c_ref, c_new = ref.extract_point_cloud(), kept.extract_point_cloud()
    assert len(c_new) == len(c_ref) > 2000
    dist, _ = cKDTree(c_ref.points).query(c_new.points)
    assert dist.max() < 1e-3  # measured 0.48 mm: the depth quantum's shift


def test_rebuilding_at_corrected_poses_moves_the_map(tmp_path, small_calib, wall_world):
    poses, w = orbit_poses(6), _weights(small_calib, 6)
    kept = _fuse(TsdfMap(TsdfConfig(voxel_size=0.1), frames_dir=tmp_path / "f"),
                 small_calib, wall_world, poses, w)
    kept.reintegrate({})  # the map at the stored precision, to compare the moved one with
    before = kept.extract_point_cloud()
    # A shift by whole blocks (8 voxels each) maps the voxel grid onto itself: every frame
    # moved by it gives the old map moved by it, value for value.
    shift = make_pose(None, [0.8, -1.6, 2.4])
    out = kept.reintegrate({i: shift @ T for i, T in enumerate(poses)})
    assert out["moved"] == 6
    after = kept.extract_point_cloud()
    assert len(after) == len(before)
    np.testing.assert_allclose(_points(after), _points(before) + shift[:3, 3], atol=2e-5)
    fused = kept.frame_poses()
    assert list(fused) == list(range(6))
    np.testing.assert_array_equal(fused[3], shift @ poses[3])
    # A rotation too: the map lies on the planes moved by it, as closely as the first map
    # lay on the world's own planes.
    G = make_pose(rotation_from_axis_angle([0.0, 0.2, 0.05]), [0.3, 0.1, -0.2])
    kept.reintegrate({i: G @ T for i, T in enumerate(poses)})
    moved = PlaneWorld(list(zip((wall_world.n @ G[:3, :3].T).tolist(),
                                wall_world.c + wall_world.n @ G[:3, :3].T @ G[:3, 3],
                                strict=True)))
    err0 = wall_world.distance(before.points).mean() / 0.1  # voxels; measured 0.0153
    err1 = moved.distance(kept.extract_point_cloud().points).mean() / 0.1  # measured 0.0172
    assert err0 < 0.1
    assert err1 < 1.5 * err0  # the grid meets the rotated planes at other angles: 1.13x
    # Frames left out of ``poses`` keep the pose they have; unknown indices are ignored.
    out = kept.reintegrate({0: poses[0], 99: np.eye(4)})
    assert out["moved"] == 1
    np.testing.assert_array_equal(kept.frames.pose(0), poses[0])
    np.testing.assert_array_equal(kept.frames.pose(1), G @ poses[1])


def _drift(poses: list[np.ndarray]) -> list[np.ndarray]:
    """A correction that grows along the drive (a yaw and a sideways shift)."""
    return [make_pose(rotation_from_axis_angle([0.0, 0.004 * i, 0.0]), [0.02 * i, 0.0, 0.0])
            @ T for i, T in enumerate(poses)]


def test_a_rolling_streamed_rebuild_is_a_fresh_run_at_the_new_poses(tmp_path, monkeypatch,
                                                                     small_calib):
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    world = corridor_world()
    run = tmp_path / "run"
    tsdf = _fuse(TsdfMap(TsdfConfig(**ROLL_CFG), parts_dir=run / "map_parts",
                         frames_dir=run / "map_frames", frames_color="png"),
                 small_calib, world, ROLL_POSES, depth=_on_mm)
    assert tsdf._surface.parts >= 2
    new = _drift(ROLL_POSES)
    tsdf.reintegrate(dict(enumerate(new)))
    fresh = _fuse(TsdfMap(TsdfConfig(**ROLL_CFG), parts_dir=tmp_path / "fresh"),
                  small_calib, world, ROLL_POSES, depth=_on_mm, at=new)
    # Streamed as the first pass was: the same grid, parts and pending piece.
    assert tsdf.num_blocks == fresh.num_blocks
    assert tsdf._surface.parts == fresh._surface.parts >= 2
    assert tsdf._surface._bytes == fresh._surface._bytes
    np.testing.assert_array_equal(_points(tsdf.extract_point_cloud()),
                                  _points(fresh.extract_point_cloud()))
    m, mf = tsdf.extract_mesh(), fresh.extract_mesh()
    assert m.num_vertices == mf.num_vertices and m.num_triangles == mf.num_triangles
    np.testing.assert_allclose(canonical_triangles(m), canonical_triangles(mf), atol=1e-5)
    np.testing.assert_array_equal(m.colors[np.lexsort(m.vertices.T)],
                                  mf.colors[np.lexsort(mf.vertices.T)])
    # The rebuilt parts live in a new folder; the old one, named by no tsdf.npz, is gone.
    assert tsdf.parts_dir == run / "map_parts.r1"
    assert not (run / "map_parts").exists()
    # A checkpoint names the new folder; a second correction writes the next one, and its
    # save retires the folder the first checkpoint named.
    tsdf.save(run / "tsdf.npz")
    tsdf.reintegrate(dict(enumerate(ROLL_POSES)))
    assert tsdf.parts_dir == run / "map_parts.r2" and (run / "map_parts.r1").is_dir()
    tsdf.save(run / "tsdf.npz")
    assert sorted(p.name for p in run.iterdir()) == ["map_frames", "map_parts.r2", "tsdf.npz"]
    loaded = TsdfMap.load(run / "tsdf.npz")
    assert loaded.parts_dir == run / "map_parts.r2"
    np.testing.assert_array_equal(_points(loaded.extract_point_cloud()),
                                  _points(tsdf.extract_point_cloud()))


def test_a_failed_rebuild_leaves_the_old_map(tmp_path, monkeypatch, small_calib):
    monkeypatch.setattr(rolling, "_PART_BYTES", 64 << 10)
    world = corridor_world()
    run = tmp_path / "run"
    tsdf = _fuse(TsdfMap(TsdfConfig(**ROLL_CFG), parts_dir=run / "map_parts",
                         frames_dir=run / "map_frames"), small_calib, world, ROLL_POSES)
    tsdf.save(run / "tsdf.npz")
    before_cloud = _points(tsdf.extract_point_cloud())
    before_mesh = canonical_triangles(tsdf.extract_mesh())
    before_files = {p.name: p.read_bytes() for p in (run / "map_parts").iterdir()}
    read = framestore.FrameStore.read
    calls = []

    def failing_read(self, index):
        calls.append(index)
        if len(calls) == 30:  # far enough for the rebuild to have written parts
            assert any((run / "map_parts.r1").glob("part_*.npz"))
            raise OSError("disk gone")
        return read(self, index)

    monkeypatch.setattr(framestore.FrameStore, "read", failing_read)
    with pytest.raises(OSError, match="disk gone"):
        tsdf.reintegrate(dict(enumerate(_drift(ROLL_POSES))))
    assert not (run / "map_parts.r1").exists()
    assert tsdf.parts_dir == run / "map_parts"
    np.testing.assert_array_equal(_points(tsdf.extract_point_cloud()), before_cloud)
    np.testing.assert_allclose(canonical_triangles(tsdf.extract_mesh()), before_mesh, atol=0)
    assert {p.name: p.read_bytes() for p in (run / "map_parts").iterdir()} == before_files
    np.testing.assert_array_equal(tsdf.frames.pose(20), ROLL_POSES[20])
    # A crash mid-rebuild leaves a half-written folder beside the checkpoint's: the map
    # loads from its own folder, and its next save clears the leftover away.
    (run / "map_parts.r4").mkdir()
    (run / "map_parts.r4" / "part_000000.npz").write_bytes(b"half")
    loaded = TsdfMap.load(run / "tsdf.npz")
    assert loaded.parts_dir == run / "map_parts"
    np.testing.assert_array_equal(_points(loaded.extract_point_cloud()), before_cloud)
    loaded.save(run / "tsdf.npz")
    assert not (run / "map_parts.r4").exists()


def test_a_resumed_map_drops_the_frames_after_its_checkpoint(tmp_path, small_calib):
    world = corridor_world()
    poses = ROLL_POSES[:14]
    cfg = TsdfConfig(voxel_size=0.2, depth_max=8.0)
    whole = _fuse(TsdfMap(cfg, frames_dir=tmp_path / "whole"), small_calib, world, poses)
    run = tmp_path / "run"
    first = _fuse(TsdfMap(cfg, frames_dir=run / "map_frames"), small_calib, world, poses[:8])
    first.save(run / "tsdf.npz")
    _fuse(first, small_calib, world, poses[8:12], first_index=8)  # lost in the crash
    assert len(list((run / "map_frames").iterdir())) == 12
    resumed = TsdfMap.load(run / "tsdf.npz")
    assert resumed.frames.order == list(range(8))
    assert resumed.frames.disk_bytes == sum((run / "map_frames" / f"frame_{i:08d}.npz")
                                            .stat().st_size for i in range(8))
    # The run fuses the lost frames again; their old files go before the first is written.
    d = world.depth(small_calib, poses[8])
    resumed.integrate(d, checker_color(d), small_calib, poses[8], frame_index=8)
    assert sorted(p.name for p in (run / "map_frames").iterdir()) == [
        f"frame_{i:08d}.npz" for i in range(9)]
    _fuse(resumed, small_calib, world, poses[9:], first_index=9)
    new = dict(enumerate(_drift(poses)))
    resumed.reintegrate(new)
    whole.reintegrate(new)
    a, b = _grid_state(whole), _grid_state(resumed)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # A checkpoint of a map without a store, loaded with one, cannot be rebuilt whole.
    plain = _fuse(TsdfMap(cfg), small_calib, world, poses[:3])
    plain.save(tmp_path / "plain.npz")
    late = TsdfMap.load(tmp_path / "plain.npz", frames_dir=tmp_path / "late")
    with pytest.raises(TsmapError, match="holds 0 of the map's 3 frames"):
        late.reintegrate({})
