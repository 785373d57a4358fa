"""Synthetic worlds that come back to their start (the block drive, the handheld orbit), and
the existing scenes' frames pinned to their bytes (small images, a few seconds)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from test_synthetic import silhouettes, warp_right
from tsmap.app.datasets.synthetic import SyntheticScene, make_synthetic
from tsmap.app.datasets.synthetic.road import BlockRoad
from tsmap.app.datasets.synthetic.textures import ASPHALT, GRASS, SIDEWALK
from tsmap.core.geometry import rotation_angle

# sha256 prefixes of (left, right, disparity, pose) of frames 0 and 7, taken from the renderer
# before the block and orbit scenes were added: any change to the existing scenes fails here
PINNED = {("street", 0): "9327d606d3f36f3e", ("street", 7): "0644e8718d79e5ec",
          ("handheld", 0): "100228b1b3813aef", ("handheld", 7): "15e1c3233e2d9859"}


def frame_hash(r) -> str:
    h = hashlib.sha256()
    for a in (r.left, r.right, r.disparity, r.world_from_cam.astype(np.float64)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("scene,kw", [
    ("street", dict(frames=8, height=96, width=160, seed=3)),
    ("handheld", dict(frames=8, height=96, width=128, seed=1))])
def test_existing_scenes_render_as_before(scene, kw):
    seq = make_synthetic(scene=scene, **kw)
    assert {i: frame_hash(seq.render(i)) for i in (0, 7)} == {
        i: PINNED[(scene, i)] for i in (0, 7)}


def offset(seq, i: int, j: int = 0):
    """Pose of frame i in the camera frame of frame j: (translation m, rotation deg)."""
    P = seq.gt_poses()
    d = np.linalg.inv(P[j]) @ P[i]
    return d[:3, 3], np.degrees(rotation_angle(d[:3, :3]))


def path_length(seq) -> float:
    return float(np.linalg.norm(np.diff(seq.gt_poses()[:, :3, 3], axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def block2():
    return make_synthetic(scene="block", laps=2, height=96, width=160, seed=5)


def test_block_closes_every_lap(block2):
    one = make_synthetic(scene="block", height=96, width=160, seed=5)
    n = one._world.lap_frames
    assert len(one) == n + 1 and len(block2) == 2 * n + 1
    for seq, i in ((one, n), (block2, n), (block2, 2 * n)):
        t, deg = offset(seq, i)
        assert np.linalg.norm(t) < 0.01 and deg < 0.1, (i, t, deg)
    # in between the car is away from its start: half a lap is across the block
    assert np.linalg.norm(offset(one, n // 2)[0]) > 50.0
    # two laps drive twice the path of one, frame for frame the same
    assert path_length(block2) == pytest.approx(2 * path_length(one), rel=1e-9)
    np.testing.assert_allclose(block2.gt_poses()[:n + 1], one.gt_poses(), atol=1e-12)
    # the lap of the left camera (1.75 m outside the centre line) is the block's perimeter
    # plus a circle of that radius, 400-500 m
    lap = path_length(one)
    assert lap == pytest.approx(one._world.road.perimeter + 2 * np.pi * 1.75, rel=1e-3)
    assert 300.0 < lap < 500.0


def test_block_revisits_are_offset_not_copies(block2):
    n = block2._world.lap_frames
    other = make_synthetic(scene="block", laps=2, revisit="other_lane", height=96, width=160,
                           seed=5)
    rev = make_synthetic(scene="block", laps=2, revisit="reverse", height=96, width=160, seed=5)
    assert len(other) == 2 * n + 1
    assert len(rev) == 2 * n + 1 + rev._world.uturn_frames
    # other lane: back at the start 3.5 m to the left (camera -x), same heading
    t, deg = offset(other, n)
    np.testing.assert_allclose(t, [-3.5, 0.0, 0.0], atol=0.01)
    assert deg < 0.1
    # reverse: after the U-turn and a lap the other way, back at the start in the other
    # lane facing the other way
    t, deg = offset(rev, len(rev) - 1)
    np.testing.assert_allclose(t, [-3.5, 0.0, 0.0], atol=0.01)
    assert abs(deg - 180.0) < 0.1
    # the same lap's return differs only by the sensor noise; the other lane's does not
    a, b = block2.render(0).left.astype(np.int16), block2.render(n).left.astype(np.int16)
    c = other.render(n).left.astype(np.int16)
    assert 0 < np.abs(a - b).mean() < 3.0  # two noise draws, std 2: mean |diff| ~2.3
    assert np.abs(a - c).mean() > 3.0 * np.abs(a - b).mean()
    # every step of the drive is a car's: no jump between frames (<= 1.25 m at 10 Hz)
    for seq in (other, rev):
        steps = np.linalg.norm(np.diff(seq.gt_poses()[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 1.25 and steps.min() > 0.05


def test_block_ground_truth_is_exact(block2):
    n = block2._world.lap_frames
    frames = [0, 60, n - 3, n + 60]  # a straight, the first corner, the lap's end, lap 2
    for i in frames:
        r = block2.render(i)
        assert np.isfinite(r.disparity).all() and r.disparity.min() > 0
        fb = block2.calib.fx * block2.calib.baseline_m
        np.testing.assert_allclose(r.depth, fb / r.disparity, rtol=1e-5)
    pts = block2.visible_surface_samples(frames=frames, stride=6)
    assert len(pts) > 200
    d = block2.scene.surface_distance(pts)
    assert np.percentile(d, 99) < 2e-5 and d.max() < 1e-4  # float32 depth, micrometres
    assert np.median(block2.scene.surface_distance(pts * 1.02)) > 1e-3
    # the scene survives its serialised form (the block's road included)
    back = SyntheticScene.from_dict(block2.scene.to_dict())
    np.testing.assert_array_equal(back.surface_distance(pts[:500]),
                                  block2.scene.surface_distance(pts[:500]))
    assert back.road == block2.scene.road
    # the mesh lies on the surfaces, and its ground is coloured by the block's road: asphalt
    # under the drive (1.65 m below the camera), sidewalk and grass beside it
    V, T, C = block2.scene.mesh()
    assert T.max() < len(V) and block2.scene.surface_distance(V).max() < 1e-6
    ground = np.abs(V[:, 1] - 1.65) < 0.05
    regions = {tuple(int(v) for v in c) for c in (ASPHALT, SIDEWALK, GRASS)}
    assert regions <= {tuple(int(v) for v in c) for c in C[ground]}


def test_block_right_eye_matches_left_by_gt_disparity(block2):
    """Non-occluded pixels: |left - warp(right / gain)| is the sensor noise of two eyes
    (bound 1.5 std, as for the street in test_synthetic)."""
    s, g = block2.config.noise_std, block2.config.exposure_gain_right
    for i in (30, 60):
        r = block2.render(i)
        L = r.left.astype(np.float32)
        R = r.right.astype(np.float32) / g
        good_err = []
        for shift in (0.0, 2.0):
            wr, ok = warp_right(R, r.disparity, shift)
            good = ok & ~r.occlusion & ~silhouettes(r.disparity)
            assert good.mean() > 0.6
            good_err.append(np.abs(wr - L).mean(axis=2)[good].mean())
        assert good_err[0] < 1.5 * s, (i, good_err)
        assert good_err[1] > 2.0 * good_err[0]  # teeth: a disparity 2 px off fails


def test_block_road_lateral():
    road = BlockRoad()
    rng = np.random.default_rng(0)
    x = rng.uniform(-90, 90, 5000)
    y = rng.uniform(-75, 75, 5000)
    np.testing.assert_allclose(road.lateral_fast(x, y), road.lateral(x, y), atol=1e-4)
    for s in np.linspace(0.0, road.perimeter, 57):
        c, t, n, _ = road.frame_at(s)
        for lat in (-6.0, 1.75, 7.0):
            p = c + lat * n
            assert road.lateral(p[0], p[1]) == pytest.approx(lat, abs=1e-9)
        assert abs(np.dot(t, n)) < 1e-12


def test_orbit_comes_back():
    one = make_synthetic(scene="orbit", height=96, width=128, seed=1)
    two = make_synthetic(scene="orbit", laps=2, height=96, width=128, seed=1)
    n = one._world.lap_frames
    assert len(one) == n + 1 and len(two) == 2 * n + 1
    for seq, i in ((one, n), (two, 2 * n)):
        t, deg = offset(seq, i)
        assert np.linalg.norm(t) < 0.01 and deg < 0.1
    # a circle of 1 m radius: half way round the camera is 2 m off, facing the other way
    t, deg = offset(one, n // 2)
    assert np.hypot(t[0], t[2]) > 1.8 and deg > 150.0
    # same room as the handheld scene of that seed
    hh = make_synthetic(scene="handheld", frames=2, height=96, width=128, seed=1)
    np.testing.assert_array_equal(one.scene.statics.center, hh.scene.statics.center)
    pts = one.visible_surface_samples(frames=[0, n // 3], stride=6)
    d = one.scene.surface_distance(pts)
    assert np.percentile(d, 99) < 2e-5 and d.max() < 1e-4  # float32 depth, micrometres


def test_synth_command_writes_a_loop_and_refuses_frames(tmp_path):
    from tsmap.app.synth import synth_command
    from tsmap.core import ConfigError

    drive = synth_command(out=tmp_path / "orbit", frames=None, scene="orbit", size="96x128",
                          seed=0)
    assert len(list((drive / "image_02" / "data").glob("*.png"))) == 121  # 120 a circle + 1
    poses = np.loadtxt(drive / "gt" / "poses_kitti.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(poses[-1], poses[0], atol=1e-6)
    with pytest.raises(ConfigError, match="--frames 5: the block scene's length is set by"):
        synth_command(out=tmp_path / "b", frames=5, scene="block", size=None, seed=0)
    with pytest.raises(ConfigError, match="--laps/--revisit: only the block and orbit"):
        synth_command(out=tmp_path / "s", frames=None, scene="street", size=None, seed=0,
                      laps=2)
