"""Reprojection and softmax splatting (the released formulas) against analytic cases and
tsmap.core.geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tsmap.core.geometry import (
    backproject,
    make_pose,
    project,
    rotation_from_axis_angle,
    transform_points,
)
from tsmap.depth.warp import (
    downscale_intrinsics,
    reproject_disparity,
    softmax_splat,
    splat,
    splat_metric,
    warp_disparity,
    warp_maps,
)

FX, FY, CX, CY, BASE = 80.0, 78.0, 47.3, 31.6, 0.5


def _K(dtype=torch.float32) -> torch.Tensor:
    return torch.tensor([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]], dtype=dtype)


def _pose(rot=(0.0, 0.0, 0.0), trans=(0.0, 0.0, 0.0)) -> torch.Tensor:
    return torch.from_numpy(make_pose(rotation_from_axis_angle(rot), trans))


def test_identity_pose_returns_input():
    g = torch.Generator().manual_seed(0)
    d = torch.rand(2, 1, 32, 48, generator=g) * 20 + 1
    flow, new_d = reproject_disparity(d, torch.eye(4), _K(), BASE)
    assert flow.abs().max().item() < 1e-4
    # The +1e-5 in both divisions: d' = bf / (bf / (d + e) + e), within 1e-5 d^2 / bf of d.
    torch.testing.assert_close(new_d, d, atol=2e-4, rtol=0)
    # The splat of a smooth map returns it. (Not of noise: rounding leaves flows of ~1e-6 px,
    # and e^m lets a neighbour 20 px nearer win through such a sliver, as released.)
    v, u = torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")
    smooth = (5 + 0.1 * u + 0.05 * v).expand(2, 1, 32, 48)
    out, _ = warp_disparity(smooth, torch.eye(4), _K(), BASE)
    torch.testing.assert_close(out[..., 2:-2, 2:-2], smooth[..., 2:-2, 2:-2], atol=2e-4, rtol=0)


@pytest.mark.parametrize("shift_px", [3.0, 2.5])
def test_sideways_translation_moves_plane_by_disparity_times_t_over_b(shift_px):
    d0 = 8.0
    t = shift_px * BASE / d0  # camera moves +x by t, so points move -t in its frame
    H, W = 20, 40
    d = torch.full((1, 1, H, W), d0)
    T = _pose(trans=(-t, 0.0, 0.0))
    flow, new_d = reproject_disparity(d, T, _K(), BASE)
    torch.testing.assert_close(flow[:, 0], torch.full((1, H, W), -shift_px), atol=1e-4, rtol=0)
    assert flow[:, 1].abs().max().item() < 1e-5
    torch.testing.assert_close(new_d, d, atol=1e-5, rtol=0)

    out, _ = warp_disparity(d, T, _K(), BASE)
    # The scene slides left: the columns the camera newly sees on the right are holes; the
    # last source column lands at W - 1 - shift and reaches floor(W - 1 - shift + 1).
    covered = W - math.floor(shift_px)
    torch.testing.assert_close(out[..., :covered], d[..., :covered], atol=1e-4, rtol=0)
    assert (out[..., covered:] == 0).all()


def test_forward_translation_gives_analytic_disparity_and_flow():
    Z, tz = 10.0, 2.0
    H, W = 64, 96
    d0 = FX * BASE / Z
    d = torch.full((1, 1, H, W), d0, dtype=torch.float64)
    T = _pose(trans=(0.0, 0.0, -tz))  # camera moves forward by tz
    flow, new_d = reproject_disparity(d, T, _K(torch.float64), BASE)
    expected = FX * BASE / (Z - tz)
    # Exact up to the released epsilons (1e-5 px of disparity, 1e-7 m of projected depth).
    torch.testing.assert_close(new_d, torch.full_like(new_d, expected), atol=1e-4, rtol=0)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    scale = Z / (Z - tz)
    # The depth epsilon moves Z by 2.5e-5 m, the flow by up to 4e-5 px at the image corners.
    torch.testing.assert_close(flow[0, 0], (u - CX) * (scale - 1.0), atol=1e-4, rtol=0)
    torch.testing.assert_close(flow[0, 1], (v - CY) * (scale - 1.0), atol=1e-4, rtol=0)
    # The image magnifies about the principal point: the centre stays covered, value updated.
    out, _ = warp_disparity(d.float(), T, _K(), BASE)
    centre = out[0, 0, 20:44, 30:66]
    torch.testing.assert_close(centre, torch.full_like(centre, expected), atol=1e-4, rtol=0)


def _tilted_plane_depth(H, W):
    """Depth of the plane n . P = c seen by the camera (tilted in x and y)."""
    n = np.array([0.15, -0.3, 1.0])
    c = 12.0
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1)
    return c / (rays @ n)


def test_reprojection_matches_core_geometry_on_tilted_plane():
    H, W = 64, 96
    depth = _tilted_plane_depth(H, W)
    disp = FX * BASE / depth
    T = make_pose(rotation_from_axis_angle([0.02, -0.05, 0.01]), [0.3, -0.1, -0.8])
    K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])

    pts, mask = backproject(depth, K)
    assert mask.all()
    uv, z = project(transform_points(T, pts), K)
    v, u = np.nonzero(mask)
    ref_flow_u = (uv[:, 0] - u).reshape(H, W)
    ref_flow_v = (uv[:, 1] - v).reshape(H, W)
    ref_disp = (FX * BASE / z).reshape(H, W)

    d_t = torch.from_numpy(disp).float()[None, None]
    flow, new_d = reproject_disparity(d_t, torch.from_numpy(T), torch.from_numpy(K), BASE)
    np.testing.assert_allclose(flow[0, 0].numpy(), ref_flow_u, atol=2e-3)
    np.testing.assert_allclose(flow[0, 1].numpy(), ref_flow_v, atol=2e-3)
    np.testing.assert_allclose(new_d[0, 0].numpy(), ref_disp, rtol=1e-5)


def test_every_source_is_moved_and_each_map_on_its_own_depth():
    # As released: no source is dropped. A zero disparity is a point 1e-5 px away from
    # infinity; a point that ends behind the camera gets a negative disparity.
    d = torch.full((1, 1, 8, 10), 4.0)
    d[..., 3, 4] = 0.0
    T = _pose(trans=(0.0, 0.0, -11.0))  # Z = fx b / 4 = 10 m ends 1 m behind
    flow, new_d = reproject_disparity(d, T, _K(), BASE)
    assert torch.isfinite(flow).all() and torch.isfinite(new_d).all()
    assert new_d[0, 0, 0, 0].item() == pytest.approx(FX * BASE / -1.0, rel=1e-4)
    assert abs(new_d[0, 0, 3, 4].item()) < 1e-3
    # Stacked maps: the flow is the first map's; each map gets its own new disparity.
    two = torch.cat([torch.full((1, 1, 8, 10), 4.0), torch.full((1, 1, 8, 10), 8.0)], dim=1)
    T = _pose(trans=(0.0, 0.0, -2.0))
    flow2, new2 = reproject_disparity(two, T, _K(), BASE)
    flow1, new1 = reproject_disparity(two[:, :1], T, _K(), BASE)
    torch.testing.assert_close(flow2, flow1, atol=1e-5, rtol=0)
    torch.testing.assert_close(new2[:, :1], new1, atol=1e-5, rtol=0)
    assert new2[0, 1, 0, 0].item() == pytest.approx(FX * BASE / (5.0 - 2.0), rel=1e-4)


def test_splat_weights_and_bounds():
    # One source at (2.25, 1.5) + flow (1.5, 0.25) -> (3.75, 1.75): weights (x0+1-x)(y0+1-y)...
    values = torch.zeros(1, 1, 4, 5)
    values[0, 0, 1, 2] = 8.0
    flow = torch.zeros(1, 2, 4, 5)
    flow[0, 0, 1, 2], flow[0, 1, 1, 2] = 1.75, 0.75
    out = splat(values, flow)[0, 0]
    assert out[1, 3].item() == pytest.approx(8 * 0.25 * 0.25)
    assert out[1, 4].item() == pytest.approx(8 * 0.75 * 0.25)
    assert out[2, 3].item() == pytest.approx(8 * 0.25 * 0.75)
    assert out[2, 4].item() == pytest.approx(8 * 0.75 * 0.75)
    assert out.sum().item() == pytest.approx(8.0)
    # Corners outside the image are dropped, not clamped; non-finite landings add nothing.
    flow[0, 0, 1, 2] = 2.5
    assert splat(values, flow).sum().item() == pytest.approx(8 * 0.5)
    flow[0, 0, 1, 2] = float("nan")
    assert splat(values, flow).abs().sum().item() == 0.0


def test_metric_mean_over_every_pixel():
    d = torch.tensor([[[[10.0, 0.0, -2.0, 200.0]]]])
    torch.testing.assert_close(splat_metric(d), torch.tensor([[[[-42.0, -50.0, -50.0, 50.0]]]]))
    both = splat_metric(torch.cat([d, d + 1.0]))
    torch.testing.assert_close(both[1], both[0])  # per image


def test_two_sources_on_one_target_nearer_dominates():
    values = torch.tensor([[[[10.0, 0.0, 0.0, 0.0, 2.0]]]])
    flow = torch.zeros(1, 2, 1, 5)
    flow[0, 0, 0, 0] = 2.0
    flow[0, 0, 0, 4] = -2.0
    flow[0, 0, 0, 1:4] = 100.0  # the zeros land outside the image
    metric = values.clone()  # larger disparity = nearer = larger metric
    out = softmax_splat(values, flow, metric)
    e10, e2 = math.exp(10.0), math.exp(2.0)
    assert out[0, 0, 0, 2].item() == pytest.approx((10 * e10 + 2 * e2) / (e10 + e2), rel=1e-6)
    assert out[0, 0, 0, 2].item() > 9.99
    assert out[0, 0, 0, [0, 1, 3, 4]].abs().max().item() == 0.0


def test_foreground_strip_occludes_background_and_leaves_disocclusion_holes():
    H, W = 6, 64
    d = torch.full((1, 1, H, W), 4.0)
    d[..., 40:51] = 16.0
    t = 0.25 * BASE  # background moves 1 px left, foreground 4 px
    out, _ = warp_disparity(d, _pose(trans=(-t, 0.0, 0.0)), _K(), BASE)
    row = out[0, 0, 2]
    assert (row[36:47] > 15.99).all()  # foreground wins where it covers background
    assert (row[47:49] == 0).all()  # background behind the strip was never seen
    # Column 49 holds a 1e-5-weight sliver of the background landing at 50 - 1e-5 (the depth
    # epsilon): softmax normalisation gives it the background's full value.
    assert row[49].item() == pytest.approx(4.0, abs=1e-3)
    torch.testing.assert_close(row[50:63], torch.full((13,), 4.0), atol=1e-4, rtol=0)
    assert row[63] == 0
    torch.testing.assert_close(row[:35], torch.full((35,), 4.0), atol=1e-4, rtol=0)
    # Column 35 gets a sliver of the strip's edge, which e^(16 - 4) makes count: a blend.
    assert 4.0 < row[35].item() < 16.0


def test_extra_channels_follow_the_disparity():
    g = torch.Generator().manual_seed(1)
    d = torch.full((1, 1, 16, 24), 8.0)
    extra = torch.rand(1, 3, 16, 24, generator=g)
    shift = 2.0
    out_d, out_e = warp_disparity(d, _pose(trans=(-shift * BASE / 8.0, 0.0, 0.0)), _K(), BASE,
                                  extra=extra)
    assert out_e.shape == (1, 3, 16, 24)
    torch.testing.assert_close(out_e[..., :-2], extra[..., 2:], atol=1e-4, rtol=0)
    assert (out_e[..., -2:] == 0).all()


def test_gradients_flow_to_values_flow_and_metric():
    g = torch.Generator().manual_seed(2)
    values = torch.rand(1, 2, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    # Fractional flows away from integers so finite differences do not cross a cell edge.
    flow = (torch.rand(1, 2, 5, 6, generator=g, dtype=torch.float64) * 0.6 + 0.2
            + torch.randint(-1, 2, (1, 2, 5, 6), generator=g).double()).requires_grad_(True)
    metric = (torch.rand(1, 1, 5, 6, generator=g, dtype=torch.float64) * 4).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: softmax_splat(a, b, c),
                                    (values, flow, metric), eps=1e-6, atol=1e-5)
    # Entirely inside the image, so no target depends on a corner crossing the border.
    flow.data[..., :, :] = flow.data.clamp(-0.9, 0.9)

    d = (torch.rand(1, 1, 8, 10, generator=g) * 5 + 5).requires_grad_(True)
    out, _ = warp_disparity(d, _pose((0.01, 0.02, 0.0), (0.1, 0.0, -0.2)), _K(), BASE)
    out.sum().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0


def test_batch_with_different_poses_matches_single_runs():
    g = torch.Generator().manual_seed(3)
    H, W = 64, 96
    depth = torch.from_numpy(_tilted_plane_depth(H, W)).float()
    d = torch.stack([FX * BASE / depth, FX * BASE / (depth * 0.7)])[:, None]
    d = d + torch.rand(2, 1, H, W, generator=g) * 0.1
    T = torch.stack([_pose((0.0, 0.03, 0.0), (0.2, 0.0, -0.5)),
                     _pose((0.01, 0.0, -0.02), (-0.1, 0.05, -1.0))])
    K = _K().expand(2, 3, 3)
    b = torch.tensor([BASE, 0.4])
    out, _ = warp_disparity(d, T, K, b)
    assert out.shape == (2, 1, H, W)
    for i in range(2):
        single, _ = warp_disparity(d[i:i + 1], T[i:i + 1], K[i:i + 1], b[i:i + 1])
        torch.testing.assert_close(out[i:i + 1], single, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[0], out[1])
    assert (out > 0).float().mean() > 0.8


def test_half_precision_and_autocast_compute_in_float32():
    d = torch.full((1, 1, 8, 12), 60.0, dtype=torch.bfloat16)
    d[..., :, 6:] = 1.0  # metric span > 50 both ways: exp must stay finite
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, _ = warp_disparity(d, _pose(trans=(-0.01, 0.0, 0.0)), _K(), BASE)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    assert (out[..., 1:-1, 1:5] > 59).all()


def test_downscale_intrinsics_divides_rows_by_the_factor():
    K = _K(torch.float64)
    K8 = downscale_intrinsics(K, 8.0, 8.0)
    assert K8.shape == (1, 4, 4) and K8.dtype == torch.float64
    np.testing.assert_allclose(K8[0, :3, :3].numpy(), [[FX / 8, 0, CX / 8], [0, FY / 8, CY / 8],
                                                       [0, 0, 1]])
    assert K8[0, 3, 3] == 1
    assert downscale_intrinsics(_K().expand(3, 3, 3), 2.0, 4.0).dtype == torch.float32
    # A 4x4 K gives what its 3x3 block gives.
    torch.testing.assert_close(downscale_intrinsics(K8, 1.0, 1.0), K8)


def test_warp_maps_moves_all_along_the_first_maps_flow():
    # Two maps: the second one (a different disparity) follows the first one's flow and is
    # reprojected on its own depth; extra channels ride along unchanged.
    H, W = 12, 40
    d = torch.stack([torch.full((H, W), 8.0), torch.full((H, W), 2.0)])[None]
    extra = torch.rand(1, 1, H, W, generator=torch.Generator().manual_seed(5))
    shift = 2.0
    out = warp_maps(d, _pose(trans=(-shift * BASE / 8.0, 0.0, 0.0)), _K(), BASE, extra)
    assert out.shape == (1, 3, H, W)
    torch.testing.assert_close(out[:, 0, :, :-2], torch.full((1, H, W - 2), 8.0), atol=1e-3,
                               rtol=0)
    torch.testing.assert_close(out[:, 1, :, :-2], torch.full((1, H, W - 2), 2.0), atol=1e-3,
                               rtol=0)
    torch.testing.assert_close(out[:, 2, :, :-2], extra[..., 0, :, 2:], atol=1e-4, rtol=0)
    assert (out[..., -2:] == 0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(4)
    d = torch.rand(2, 1, 48, 156, generator=g) * 20 + 1
    extra = torch.rand(2, 2, 48, 156, generator=g)
    T = torch.stack([_pose((0.0, 0.02, 0.0), (0.2, 0.0, -0.5)), _pose(trans=(0.0, 0.0, -1.0))])
    cpu = warp_disparity(d, T, _K(), BASE, extra=extra)
    gpu = warp_disparity(d.cuda(), T.cuda(), _K().cuda(), BASE, extra=extra.cuda())
    for a, b in zip(cpu, gpu, strict=True):
        torch.testing.assert_close(b.cpu(), a, atol=1e-3, rtol=1e-4)
