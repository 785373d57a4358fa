"""The synthetic world against its own analytic ground truth (small images, a few seconds)."""

from __future__ import annotations

import dataclasses
import typing

import numpy as np
import pytest
from tsmap.app.datasets.base import StereoSequence
from tsmap.app.datasets.synthetic import (
    SCENES,
    WORLDS,
    Road,
    Scene,
    SyntheticConfig,
    default_calib,
    make_synthetic,
)
from tsmap.core import ConfigError
from tsmap.core.geometry import backproject, relative_pose, rotation_angle

H, W = 128, 384


@pytest.fixture(scope="module")
def street():
    return make_synthetic(scene="street", frames=12, height=H, width=W, seed=3)


@pytest.fixture(scope="module")
def handheld():
    return make_synthetic(scene="handheld", frames=40, height=120, width=160, seed=1)


def warp_right(right: np.ndarray, disparity: np.ndarray, shift: float = 0.0):
    """Right image sampled at (u - d - shift, v), bilinear; and where that lies inside."""
    h, w = disparity.shape
    u = np.arange(w)[None, :] - disparity - shift
    i0 = np.floor(u).astype(np.int64)
    f = (u - i0)[..., None]
    ok = (i0 >= 0) & (i0 < w - 1)
    i0 = np.clip(i0, 0, w - 2)
    rows = np.arange(h)[:, None]
    return right[rows, i0] * (1 - f) + right[rows, i0 + 1] * f, ok


def silhouettes(disparity: np.ndarray) -> np.ndarray:
    """Pixels next to a horizontal disparity jump (> 0.25 px between neighbours), where one
    ray-cast sample per pixel makes the image step and no resampling can match it."""
    jump = np.zeros(disparity.shape, bool)
    j = np.abs(np.diff(disparity, axis=1)) > 0.25
    jump[:, 1:] |= j
    jump[:, :-1] |= j
    out = jump.copy()
    out[:, 1:] |= jump[:, :-1]
    out[:, :-1] |= jump[:, 1:]
    return out


def test_protocol_and_sizes(street):
    assert isinstance(street, StereoSequence)
    f = street[0]
    assert f.left.shape == (H, W, 3) and f.left.dtype == np.uint8
    assert f.right.shape == (H, W, 3) and f.right.dtype == np.uint8
    assert f.gt_disparity.dtype == np.float32 and f.gt_disparity.shape == (H, W)
    assert f.gt_occlusion.dtype == bool and f.gt_dynamic.dtype == bool
    assert (street.calib.width, street.calib.height) == (W, H)
    # intrinsics scaled from KITTI so the field of view is kept
    assert street.calib.fx == pytest.approx(721.5377 * W / 1242)
    assert street.calib.fy == pytest.approx(721.5377 * H / 375)
    assert np.isclose(np.arctan(street.calib.cx / street.calib.fx),
                      np.arctan((609.5593 + 0.5) / 721.5377), atol=2e-3)
    info = street.info()
    assert info.format == "synthetic" and info.frames == 12 and info.gt_poses
    assert np.allclose(street.timestamps(), np.arange(12) / 10.0)
    full = make_synthetic(frames=2)
    assert (full.calib.width, full.calib.height, full.calib.fx) == (1242, 375, 721.5377)


@pytest.mark.parametrize("bad", [dict(height=50), dict(width=0), dict(width=95.5),
                                 dict(width="wide"), dict(height=float("nan")),
                                 dict(scene="moon"), dict(frames=0), dict(frames=None),
                                 dict(fps=-1.0), dict(fps="fast"), dict(noise_std=-1.0),
                                 dict(exposure_gain_right=0.0), dict(threads=0)])
def test_invalid_config_names_the_value(bad):
    with pytest.raises(ConfigError) as e:
        make_synthetic(SyntheticConfig(**{"frames": 2, **bad}))
    key, value = next(iter(bad.items()))
    assert key in str(e.value) and str(value) in str(e.value)


def test_config_checks_itself_where_it_is_made():
    """Validation runs on construction and on dataclasses.replace, naming the field only (the
    caller says where the config sits)."""
    with pytest.raises(ConfigError, match=r"^frames=0: expected an integer >= 1"):
        SyntheticConfig(frames=0)
    with pytest.raises(ConfigError, match=r"^scene='moon': expected one of street, handheld"):
        dataclasses.replace(SyntheticConfig(), scene="moon")
    assert not hasattr(SyntheticConfig, "validate")


def test_every_scene_name_has_a_world():
    assert set(WORLDS) == set(SCENES) == set(typing.get_args(Scene))
    for scene in SCENES:
        assert default_calib(scene) == WORLDS[scene].calib
    with pytest.raises(ConfigError, match="scene='moon'"):
        default_calib("moon")


def test_unknown_override():
    with pytest.raises(ConfigError, match="colour"):
        make_synthetic(colour=1)


def test_depth_disparity_consistent_and_dense(street, handheld):
    for seq in (street, handheld):
        r = seq.render(5)
        assert np.all(np.isfinite(r.disparity)) and r.disparity.min() > 0
        fb = seq.calib.fx * seq.calib.baseline_m
        np.testing.assert_allclose(r.depth, fb / r.disparity, rtol=1e-5)
        np.testing.assert_array_equal(seq[5].gt_disparity, r.disparity)
    # the street backdrop is far: the smallest disparity is that of ~250 m or more
    d = street.render(0).disparity
    assert d.min() < street.calib.fx * 0.54 / 200.0


def test_warping_right_by_gt_disparity_reproduces_left(street, handheld):
    """Non-occluded pixels: |left - warp(right / gain)| is the sensor noise of two eyes.

    With noise std s in each eye and right gain g (divided out), the per-channel difference
    has std s*sqrt(1 + 1/g^2) (~2.8 for s = 2, quantisation included), mean abs ~0.8 of that
    = 2.24. Bilinear resampling of the band-limited textures adds well under one level, so
    the bound is 1.5 s = 3.0. Silhouette pixels (a hard one-sample step) are excluded, and so
    is the image border the warp cannot reach.
    """
    for seq in (street, handheld):
        s = seq.config.noise_std
        g = seq.config.exposure_gain_right
        for i in (2, 9):
            r = seq.render(i)
            L = r.left.astype(np.float32)
            R = r.right.astype(np.float32) / g
            wr, ok = warp_right(R, r.disparity)
            err = np.abs(wr - L).mean(axis=2)
            good = ok & ~r.occlusion & ~silhouettes(r.disparity)
            assert good.mean() > 0.6
            e_good = err[good].mean()
            assert e_good < 1.5 * s, (seq.config.scene, i, e_good)
            # teeth: a disparity 2 px off fails clearly
            w2, ok2 = warp_right(R, r.disparity, shift=2.0)
            e_wrong = np.abs(w2 - L).mean(axis=2)[good & ok2].mean()
            assert e_wrong > 2.0 * e_good, (e_wrong, e_good)
            # and so do the occluded pixels: they show something else in the right image
            occ = ok & r.occlusion
            if occ.sum() > 50:
                assert err[occ].mean() > 3.0 * e_good


def test_noise_free_warp_is_tight(street):
    seq = make_synthetic(scene="street", frames=3, height=H, width=W, seed=3, noise_std=0.0,
                         exposure_gain_right=1.0)
    r = seq.render(1)
    wr, ok = warp_right(r.right.astype(np.float32), r.disparity)
    good = ok & ~r.occlusion & ~silhouettes(r.disparity)
    assert np.abs(wr - r.left.astype(np.float32)).mean(axis=2)[good].mean() < 1.5


def test_exposure_gain(street):
    seq = make_synthetic(scene="street", frames=2, height=H, width=W, seed=3, noise_std=0.0,
                         exposure_gain_right=1.2)
    r = seq.render(0)
    wr, ok = warp_right(r.right.astype(np.float32), r.disparity)
    good = ok & ~r.occlusion & ~silhouettes(r.disparity) & (r.left.max(axis=2) < 180)
    ratio = wr[good].sum() / r.left.astype(np.float32)[good].sum()
    assert ratio == pytest.approx(1.2, abs=0.02)


def test_deterministic_per_seed():
    a = make_synthetic(scene="street", frames=4, height=96, width=160, seed=7)
    b = make_synthetic(scene="street", frames=4, height=96, width=160, seed=7, threads=1)
    c = make_synthetic(scene="street", frames=4, height=96, width=160, seed=8)
    fa, fb, fc = a[3], b[3], c[3]
    assert fa.left.tobytes() == fb.left.tobytes() and fa.right.tobytes() == fb.right.tobytes()
    assert fa.gt_disparity.tobytes() == fb.gt_disparity.tobytes()
    np.testing.assert_array_equal(a.gt_poses(), b.gt_poses())
    assert np.abs(fa.left.astype(int) - fc.left.astype(int)).mean() > 5
    assert not np.allclose(a.gt_poses(), c.gt_poses())
    # noise differs between frames and eyes (seeded per frame and eye)
    n0 = a.render(1).left.astype(int) - make_synthetic(
        scene="street", frames=4, height=96, width=160, seed=7, noise_std=0.0).render(1).left
    assert 1.5 < n0.std() < 2.5


def test_street_poses(street):
    P = street.gt_poses()
    assert P.shape == (12, 4, 4)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-12)
    steps = [relative_pose(P[i], P[i + 1]) for i in range(11)]
    # forward (camera +z) at 8-12 m/s, 10 Hz; little sideways/vertical motion or rotation
    fwd = np.array([s[2, 3] for s in steps])
    assert np.all((fwd > 0.75) & (fwd < 1.25))
    assert max(abs(s[0, 3]) for s in steps) < 0.1 and max(abs(s[1, 3]) for s in steps) < 0.05
    assert max(rotation_angle(s) for s in steps) < np.radians(3)
    for T in P:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    # the camera stays 1.65 m above the ground: in frame 0, y (down) of every pose is ~0
    assert np.abs(P[:, 1, 3]).max() < 0.3


def test_handheld_rotates_about_all_axes(handheld):
    P = handheld.gt_poses()
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-12)
    from tsmap.core.geometry import axis_angle_from_rotation

    aa = np.array([axis_angle_from_rotation(T[:3, :3]) for T in P])
    assert np.all(np.ptp(aa, axis=0) > np.radians(5))  # rotation about x, y and z
    assert np.all(np.ptp(P[:, :3, 3], axis=0) > 0.1)  # translation along x, y and z
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.1  # smooth hand-held motion at 10 Hz
    assert (handheld.calib.width, handheld.calib.height) == (160, 120)


def test_surface_distance_zero_on_visible_surface(street, handheld):
    for seq in (street, handheld):
        pts = seq.visible_surface_samples(frames=[0, 6], stride=6)
        assert len(pts) > 200
        d = seq.scene.surface_distance(pts)
        assert np.percentile(d, 99) < 2e-5 and d.max() < 1e-4  # float32 depth, micrometres
        # moving away from the surface along the view ray is measured
        assert np.median(seq.scene.surface_distance(pts * 1.02)) > 1e-3


def test_surface_distance_above_ground(street):
    # frame-0 camera frame: y down, ground 1.65 m below the camera; nothing stands in the
    # middle of the ego lane a few metres ahead at these heights
    P = street.gt_poses()
    ahead = P[3][:3, 3]
    pts = np.array([[ahead[0], 1.65 - h, ahead[2]] for h in (0.1, 0.3, 0.5)])
    d = street.scene.surface_distance(pts)
    np.testing.assert_allclose(d, [0.1, 0.3, 0.5], atol=0.02)


def test_visible_samples_are_static_and_in_range(street):
    pts = street.visible_surface_samples(frames=[4], stride=4, max_depth=20.0)
    cam = np.linalg.inv(street.gt_poses()[4])
    local = pts @ cam[:3, :3].T + cam[:3, 3]
    assert local[:, 2].max() <= 20.0 + 1e-6 and local[:, 2].min() > 0
    r = street.render(4)
    _, mask = backproject(r.depth, street.calib.K, valid=~r.dynamic, max_depth=20.0, stride=4)
    assert mask.sum() == len(pts)


def test_dynamic_objects_move_independently(street):
    masks = [street.render(i).dynamic for i in range(0, 12, 3)]
    assert all(m.sum() > 50 for m in masks)
    # a static pixel re-projected with the gt motion lands on the same depth; dynamic ones
    # do not (they moved between the frames)
    a, b = 3, 6
    ra, rb = street.render(a), street.render(b)
    K = street.calib.K
    pts, mask = backproject(ra.depth, K)
    T = relative_pose(street.gt_poses()[b], street.gt_poses()[a])  # b_from_a
    q = pts @ T[:3, :3].T + T[:3, 3]
    u = np.round(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(int)
    inside = (q[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    zb = np.full(len(q), np.nan)
    zb[inside] = rb.depth[v[inside], u[inside]]
    rel = np.abs(zb - q[:, 2]) / q[:, 2]
    dyn = ra.dynamic[mask]
    static_ok = np.nanmedian(rel[~dyn & inside & (q[:, 2] < 30)])
    dyn_err = np.nanmedian(rel[dyn & inside])
    assert static_ok < 0.01
    assert dyn_err > 0.05


def test_occlusion_at_boundaries_not_on_open_ground(street, handheld):
    r = street.render(2)
    occ = r.occlusion
    assert 0.005 < occ.mean() < 0.3
    # left image border: those pixels leave the right image (d > u)
    u = np.arange(W)[None, :]
    np.testing.assert_array_equal(occ[u < r.disparity - 1], True)
    # an occluded pixel x has an occluder to its right: some x + k whose disparity exceeds
    # its own by about k or more (the nearer surface covers x's point in the right image)
    d = r.disparity
    vs, us = np.nonzero(occ & (u > d + 1))
    assert len(vs) > 20
    covered = np.zeros(len(vs), bool)
    for k in range(1, int(np.ceil(d.max())) + 2):
        xk = np.minimum(us + k, W - 1)
        covered |= d[vs, xk] - d[vs, us] >= k - 1.5
    assert covered.mean() > 0.97
    # and the converse: where such an occluder exists by a clear margin, the mask is set
    vs2, us2 = np.nonzero(~occ & (u > d + 1))
    clear = np.zeros(len(vs2), bool)
    for k in range(1, int(np.ceil(d.max())) + 2):
        xk = np.minimum(us2 + k, W - 1)
        clear |= d[vs2, xk] - d[vs2, us2] >= k + 1.5
    assert clear.mean() < 0.01
    # open road right in front of the car: nothing occludes it
    assert occ[-12:, W // 2 - 20:W // 2 + 20].mean() < 0.01
    assert handheld.render(3).occlusion.any()


def test_mesh(street):
    V, T, C = street.scene.mesh()
    assert V.dtype == np.float64 and T.dtype == np.int32 and C.dtype == np.uint8
    assert V.shape[1] == 3 and T.shape[1] == 3 and C.shape == V.shape
    assert T.min() >= 0 and T.max() < len(V)
    # every vertex lies on a static surface (boxes are exact, tessellated cylinder/sphere
    # vertices lie on the true surface too)
    d = street.scene.surface_distance(V)
    assert d.max() < 1e-6
    # the ground patch covers the driven path
    P = street.gt_poses()[:, :3, 3]
    ground = V[np.abs(V[:, 1] - 1.65) < 0.05]
    assert ground[:, 2].min() < P[:, 2].min() and ground[:, 2].max() > P[:, 2].max()


def test_frame_indexing(street):
    with pytest.raises(IndexError, match="12"):
        street[12]
    with pytest.raises(TypeError):
        street[1.0]
    assert street[-1].index == 11
    f = street[4]
    f.left[:] = 0  # the caller's copy: the sequence is not affected
    assert street[4].left.any()
    frames = list(make_synthetic(scene="handheld", frames=2, height=96, width=128))
    assert [fr.index for fr in frames] == [0, 1]


def _render_in_child(q):
    seq = make_synthetic(scene="handheld", frames=2, height=96, width=128, seed=4)
    q.put(seq[1].left.tobytes())


def test_renders_in_a_forked_child_after_the_parent_rendered():
    """The right-eye worker thread is per process: a forked data-loader worker must not wait
    on the parent's thread."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("fork start method not available on this platform")
    parent = make_synthetic(scene="handheld", frames=2, height=96, width=128, seed=4)
    expected = parent[1].left.tobytes()
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_render_in_child, args=(q,))
    p.start()
    try:
        assert q.get(timeout=60) == expected
    finally:
        p.join(10)


@pytest.mark.parametrize("scene", ["street", "handheld"])
def test_frames_do_not_depend_on_sequence_length(scene):
    short = make_synthetic(scene=scene, frames=4, height=96, width=160, seed=11)
    long = make_synthetic(scene=scene, frames=40, height=96, width=160, seed=11)
    a, b = short[3], long[3]
    assert a.left.tobytes() == b.left.tobytes() and a.right.tobytes() == b.right.tobytes()
    np.testing.assert_array_equal(a.gt_disparity, b.gt_disparity)
    np.testing.assert_allclose(short.gt_poses(), long.gt_poses()[:4], atol=1e-12)


def test_every_pixel_hits_a_wall_even_for_rays_parallel_to_one():
    # This training scene's last frame has a pixel whose ray direction has an exact zero
    # component in the room's axes; it used to miss the room (NaN in the slab test).
    seq = make_synthetic(scene="handheld", frames=12, height=188, width=621, seed=899487)
    with np.errstate(invalid="raise"):
        f = seq[11]
    assert np.isfinite(f.gt_disparity).all() and (f.gt_disparity > 0).all()


def test_road_lookup_independent_of_its_range():
    """The road's lookup table answers a point the same whichever range it was built for:
    interpolated from y minus the table's start, a frame's render depended on the frames
    rendered before it (and with two threads on which eye rebuilt the table first)."""
    def road():
        return Road(amps=(15.0, 3.0), lengths=(450.0, 120.0), phases=(0.3, 1.1))

    rng = np.random.default_rng(0)
    y = rng.uniform(0.0, 60.0, 20000).astype(np.float32)
    x = rng.uniform(-10.0, 10.0, 20000).astype(np.float32)
    fresh = road().lateral_fast(x, y)
    wide = road()
    wide.lateral_fast(x[:10], np.float32([-37.3] * 10))  # a table starting 37 m further back
    assert wide.lateral_fast(x, y).tobytes() == fresh.tobytes()
    np.testing.assert_allclose(fresh, road().lateral(x, y), atol=2e-3)


def test_render_independent_of_order():
    """A frame renders to the same bytes whatever was rendered before it, with one thread
    or two (at this size frames 0 and 1 differed in a pixel after frame 39 had been)."""
    a = make_synthetic(scene="street", frames=40, height=H, width=W, seed=21, threads=1)
    b = make_synthetic(scene="street", frames=40, height=H, width=W, seed=21, threads=2)
    b.render(39)
    for i in (0, 1):
        ra, rb = a.render(i), b.render(i)
        assert ra.left.tobytes() == rb.left.tobytes() and ra.right.tobytes() == rb.right.tobytes()
