import numpy as np
import pytest
from tsmap.core import StereoCalib
from tsmap.core import geometry as g

KITTI = StereoCalib(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline_m=0.5327,
                    width=1242, height=375)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return g.make_pose(g.rotation_from_axis_angle(rng.normal(size=3)), rng.normal(size=3) * 5)


def test_disparity_depth_analytic():
    # disparity 2 px, fx 1, baseline 1 -> depth 0.5 m
    d = np.array([[2.0, 4.0, 0.0]], dtype=np.float32)
    z = g.disparity_to_depth(d, fx=1.0, baseline_m=1.0)
    np.testing.assert_allclose(z, [[0.5, 0.25, 0.0]])
    np.testing.assert_allclose(g.depth_to_disparity(z, 1.0, 1.0), [[2.0, 4.0, 0.0]])


def test_disparity_depth_round_trip_kitti():
    rng = np.random.default_rng(0)
    d = rng.uniform(1, 190, size=(50, 60)).astype(np.float32)
    z = g.disparity_to_depth(d, KITTI.fx, KITTI.baseline_m)
    np.testing.assert_allclose(z, KITTI.fx_baseline / d, rtol=1e-6)
    np.testing.assert_allclose(g.depth_to_disparity(z, KITTI.fx, KITTI.baseline_m), d, rtol=1e-5)


def test_disparity_offset_shifts_valid_pixels_and_drops_what_turns_non_positive():
    from tsmap.core.types import DepthFrame

    disp = np.array([[10.0, 0.3, 0.0, 40.0]], np.float32)
    valid = np.array([[True, True, False, True]])
    depth = DepthFrame(disparity=disp, depth_m=g.disparity_to_depth(disp, 100.0, 0.5),
                       valid=valid, confidence=np.full((1, 4), 0.8, np.float32))
    assert g.with_disparity_offset(depth, 0.0, 100.0, 0.5) is depth
    out = g.with_disparity_offset(depth, -0.5, 100.0, 0.5)
    # 10 -> 9.5 px (50 / 9.5 m); 0.3 -> -0.2 px is dropped; the invalid pixel stays invalid.
    np.testing.assert_array_equal(out.valid, [[True, False, False, True]])
    np.testing.assert_allclose(out.disparity, [[9.5, 0.0, 0.0, 39.5]])
    np.testing.assert_allclose(out.depth_m, [[50 / 9.5, 0.0, 0.0, 50 / 39.5]], rtol=1e-6)
    np.testing.assert_allclose(out.confidence, [[0.8, 0.0, 0.0, 0.8]])
    assert out.disparity_offset_px == -0.5
    # Offsets accumulate in the record; the input is left as it was.
    assert g.with_disparity_offset(out, 0.25, 100.0, 0.5).disparity_offset_px == -0.25
    assert depth.disparity[0, 0] == 10.0 and depth.disparity_offset_px == 0.0


def test_invert_compose_relative():
    rng = np.random.default_rng(1)
    a, b = random_pose(rng), random_pose(rng)
    np.testing.assert_allclose(g.invert(a) @ a, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.compose(a, b), a @ b)
    np.testing.assert_allclose(g.compose(a, g.relative_pose(a, b)), b, atol=1e-12)
    batch = np.stack([a, b])
    np.testing.assert_allclose(g.invert(batch)[1], g.invert(b))


def test_rotation_angle_and_translation_norm():
    R = g.rotation_from_axis_angle([0, 0, np.deg2rad(30)])
    assert g.rotation_angle(R) == pytest.approx(np.deg2rad(30))
    assert g.translation_norm(g.make_pose(R, [3, 4, 0])) == pytest.approx(5.0)
    # Rz(30 deg) maps x to (cos 30, sin 30)
    np.testing.assert_allclose(R @ [1, 0, 0], [np.cos(np.pi / 6), np.sin(np.pi / 6), 0],
                               atol=1e-12)


@pytest.mark.parametrize("angle", [1e-8, 0.3, 2.0, np.pi - 1e-8])
def test_axis_angle_round_trip(angle):
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = g.rotation_from_axis_angle(axis * angle)
    np.testing.assert_allclose(g.rotation_from_axis_angle(g.axis_angle_from_rotation(R)), R,
                               atol=1e-6)


def test_quaternion_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        R = g.rotation_from_axis_angle(rng.normal(size=3))
        q = g.quaternion_from_rotation(R)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(g.rotation_from_quaternion(q), R, atol=1e-10)
    # 90 degrees about z: q = (0, 0, sin 45, cos 45)
    Rz = g.rotation_from_axis_angle([0, 0, np.pi / 2])
    np.testing.assert_allclose(g.quaternion_from_rotation(Rz),
                               [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_orthonormalize_and_path_length():
    R = g.rotation_from_axis_angle([0.1, 0.2, 0.3])
    noisy = R + 1e-4
    Rn = g.orthonormalize(noisy)
    np.testing.assert_allclose(Rn @ Rn.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rn) == pytest.approx(1.0)
    poses = np.stack([g.make_pose(translation=[0, 0, z]) for z in (0.0, 1.0, 3.0)])
    assert g.path_length(poses) == pytest.approx(3.0)


def test_backproject_then_project_returns_pixel_grid():
    h, w = 30, 40
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 50.0, size=(h, w))
    calib = KITTI.resized(w, h)
    pts, mask = g.backproject(depth, calib.K)
    assert mask.all() and pts.shape == (h * w, 3)
    uv, z = g.project(pts, calib.K)
    u, v = g.pixel_grid(h, w)
    np.testing.assert_allclose(uv[:, 0], u.ravel(), atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], v.ravel(), atol=1e-9)
    np.testing.assert_allclose(z, depth.ravel())


def test_backproject_masks_range_valid_and_stride():
    depth = np.array([[0.0, 1.0, 2.0], [np.inf, 50.0, 3.0]])
    valid = np.array([[True, True, False], [True, True, True]])
    pts, mask = g.backproject(depth, np.eye(3), valid=valid, max_depth=10.0)
    assert mask.tolist() == [[False, True, False], [False, False, True]]
    assert len(pts) == 2
    _, mask2 = g.backproject(np.ones((4, 4)), np.eye(3), stride=2)
    assert mask2.sum() == 4 and mask2[0, 0] and mask2[2, 2] and not mask2[1, 1]


def test_transform_points_matches_matrix():
    rng = np.random.default_rng(4)
    T = random_pose(rng)
    P = rng.normal(size=(10, 3))
    homog = (T @ np.c_[P, np.ones(10)].T).T[:, :3]
    np.testing.assert_allclose(g.transform_points(T, P), homog)


def test_scaled_calib_keeps_rays():
    # A pixel centre and its scaled counterpart see the same ray.
    c = KITTI
    s = c.scaled(0.5, 0.5)
    assert (s.width, s.height) == (621, 188)
    u, v = 100.0, 50.0
    u2, v2 = (u + 0.5) * 0.5 - 0.5, (v + 0.5) * 0.5 - 0.5
    ray = [(u - c.cx) / c.fx, (v - c.cy) / c.fy]
    ray2 = [(u2 - s.cx) / s.fx, (v2 - s.cy) / s.fy]
    np.testing.assert_allclose(ray, ray2, atol=1e-12)
    r = c.resized(1248, 384)
    assert (r.width, r.height) == (1248, 384)
    assert r.fx == pytest.approx(c.fx * 1248 / 1242)


def test_scaling_image_scales_disparity_consistently():
    # A point's disparity measured in the resized image equals the resized disparity map.
    c = KITTI
    z = 12.0
    d_full = c.fx * c.baseline_m / z
    s = c.resized(621, 188)
    d_small = s.fx * s.baseline_m / z
    disp = np.full((c.height, c.width), d_full, dtype=np.float32)
    resized = g.resize_disparity(disp, s.width, s.height)
    assert resized.shape == (188, 621)
    np.testing.assert_allclose(resized, d_small, rtol=1e-6)
    assert g.disparity_to_depth(resized, s.fx, s.baseline_m)[0, 0] == pytest.approx(z, rel=1e-5)


def test_cropped_calib_shifts_principal_point():
    c = KITTI.cropped(10, 20, 640, 320)
    assert (c.cx, c.cy) == pytest.approx((KITTI.cx - 10, KITTI.cy - 20))
    assert (c.width, c.height) == (640, 320) and c.fx == KITTI.fx
    # the same 3D point projects to the same pixel minus the crop offset
    P = np.array([[1.0, 0.5, 10.0]])
    uv_full, _ = g.project(P, KITTI.K)
    uv_crop, _ = g.project(P, c.K)
    np.testing.assert_allclose(uv_full - uv_crop, [[10.0, 20.0]])
