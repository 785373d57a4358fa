"""Moving past disparity maps into the current camera: reprojection and softmax splatting.

TemporalStereo reuses the previous frame's disparity (and past costs) by back-projecting it,
moving the points by ``cur_from_prev`` and projecting them into the current camera, which
gives a flow field and a new disparity per source pixel; the new values are then forward
warped along that flow with softmax splatting (Niklaus & Liu, CVPR 2020) so that nearer
points win where several land on one pixel.

The released weights learned to read what the released code computes, so this follows it
operation for operation (bench/official_parity.py: its ``update_map`` is reproduced to the
bit):

* intrinsics at a lower resolution: rows 0 and 1 of K divided by the downscale factor
  (cx / 8, not the pixel-centre (cx + 0.5) / 8 - 0.5);
* every pixel is a source, negative disparities included: depth = b fx / (d + 1e-5), pixel'
  = s_xy / (s_z + 1e-7), moved disparity = b fx / (s_z + 1e-5) with s = K T (X, 1);
* splatting: each source adds value * e^m * w and e^m * w to the 4 pixels around its landing
  point that lie inside the image (w bilinear, from the floor corner); out = sum(v e^m w) /
  (sum(e^m w) + 1e-22), holes 0; no stabilising shift, the metric being clamped to +-50.

Shapes: maps B x C x H x W (px of that resolution), poses B x 4 x 4 ``cur_from_prev``,
intrinsics B x 3 x 3 or B x 4 x 4 at the same resolution, baselines B (metres); unbatched
4x4 / 3x3 / scalar inputs broadcast. Plain PyTorch (``index_add_``), CPU and CUDA alike,
float32 with autocast disabled (float64 when the maps are float64), differentiable in the
values, the flow and the metric.
"""

from __future__ import annotations

import torch
from torch import Tensor

METRIC_CLAMP = 50.0
"""Softmax splatting metric bound (the released code clamps disparity - mean to +-50)."""
DISPARITY_EPS = 1e-5
"""Added to disparity and depth before every disparity <-> depth division (released)."""
PROJECTION_EPS = 1e-7
"""Added to the projected depth before the perspective division (released)."""
SPLAT_EPS = 1e-22
"""Added to the splatted weight sum before normalising (released)."""


def _compute_dtype(t: Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def _batched(x: Tensor | float, batch: int, shape: tuple[int, ...], dtype, device) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if t.dim() == len(shape):
        t = t.unsqueeze(0)
    return t.reshape(-1, *shape).expand(batch, *shape)


def _homogeneous(K: Tensor, batch: int, dtype, device) -> Tensor:
    K = torch.as_tensor(K, device=device).to(dtype)
    n = K.shape[-1]
    Kb = K.reshape(-1, n, n).expand(batch, n, n)
    if n == 4:
        return Kb
    out = torch.eye(4, dtype=dtype, device=device).repeat(batch, 1, 1)
    out[:, :3, :3] = Kb
    return out


def downscale_intrinsics(K: Tensor, factor_x: float, factor_y: float) -> Tensor:
    """B x 4 x 4 intrinsics of an image downscaled by (factor_x, factor_y), the released way.

    Rows 0 and 1 of the homogeneous K are divided by the factors: cx' = cx / f. K is
    3 x 3 or 4 x 4, batched or not; float64 stays float64, anything else becomes float32.
    """
    K = torch.as_tensor(K)
    dtype = _compute_dtype(K)
    Kh = _homogeneous(K, K.reshape(-1, K.shape[-2], K.shape[-1]).shape[0], dtype, K.device)
    return torch.cat([Kh[:, 0:1] / factor_x, Kh[:, 1:2] / factor_y, Kh[:, 2:]], dim=1)


def reproject_disparity(disparity: Tensor, cur_from_prev: Tensor, K: Tensor,
                        baseline: Tensor | float) -> tuple[Tensor, Tensor]:
    """Where stacked disparity maps of the previous camera land in the current one.

    ``disparity`` B x C x H x W: C maps, each reprojected on its own depth. Returns
    ``(flow B x 2 x H x W, new_disparity B x C x H x W)``: the flow (target minus source
    pixel, u then v) of the first map only, and every map's disparity seen from the current
    camera. With the released epsilons (module docstring): defined for every value, negative
    ones included; a point that ends behind the camera gets a negative disparity.
    """
    with torch.autocast(device_type=disparity.device.type, enabled=False):
        dtype = _compute_dtype(disparity)
        d = disparity.to(dtype)
        B, C, H, W = d.shape
        dev = d.device
        K4 = _homogeneous(K, B, dtype, dev)
        T = _batched(cur_from_prev, B, (4, 4), dtype, dev)
        b = torch.as_tensor(baseline, dtype=dtype, device=dev).reshape(-1, 1, 1, 1)
        bf = b * K4[:, 0, 0].reshape(B, 1, 1, 1)
        depth = bf / (d + DISPARITY_EPS)
        v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=dev),
                              torch.arange(W, dtype=dtype, device=dev), indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, H * W)
        pts = torch.matmul(torch.inverse(K4)[:, :3, :3], pix.repeat(B, 1, C))
        pts = pts * depth.reshape(B, 1, C * H * W)
        pts = torch.cat([pts, torch.ones_like(pts[:, :1])], dim=1)
        s = torch.matmul(torch.matmul(K4, T)[:, :3, :], pts)
        first = s[:, :, :H * W]
        flow = first[:, :2] / (first[:, 2:3] + PROJECTION_EPS) - pix[:, :2]
        new_d = bf / (s[:, 2].reshape(B, C, H, W) + DISPARITY_EPS)
        return flow.reshape(B, 2, H, W), new_d


def splat(values: Tensor, flow: Tensor) -> Tensor:
    """Summation splatting of B x C x H x W ``values`` along ``flow`` (B x 2 x H x W).

    Each source adds value * w to the 4 pixels around (u, v) + flow that lie inside the
    image, w the bilinear weights from the floor corner ((x0 + 1 - x)(y0 + 1 - y), ...).
    Sources whose landing point is not finite add nothing.
    """
    with torch.autocast(device_type=values.device.type, enabled=False):
        dtype = _compute_dtype(values)
        vals = values.to(dtype)
        fl = flow.to(dtype)
        B, C, H, W = vals.shape
        dev = vals.device
        n = B * H * W
        v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=dev),
                              torch.arange(W, dtype=dtype, device=dev), indexing="ij")
        x = u + fl[:, 0]
        y = v + fl[:, 1]
        ok = torch.isfinite(x) & torch.isfinite(y)
        # Beyond [-2, size + 1] no corner is inside; the clamp keeps the integer cast defined.
        x = torch.where(ok, x, torch.full_like(x, -2.0)).clamp(-2.0, W + 1.0)
        y = torch.where(ok, y, torch.full_like(y, -2.0)).clamp(-2.0, H + 1.0)
        x0 = torch.floor(x).detach()
        y0 = torch.floor(y).detach()
        x1 = x0 + 1
        y1 = y0 + 1
        xi = x0.long()
        yi = y0.long()
        base = (torch.arange(B, device=dev) * (H * W)).reshape(B, 1, 1)
        src = vals.permute(0, 2, 3, 1).reshape(n, C)
        out = torch.zeros((n, C), dtype=dtype, device=dev)
        for dx, dy, wgt in ((0, 0, (x1 - x) * (y1 - y)), (1, 0, (x - x0) * (y1 - y)),
                            (0, 1, (x1 - x) * (y - y0)), (1, 1, (x - x0) * (y - y0))):
            cx, cy = xi + dx, yi + dy
            inside = (ok & (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)).reshape(n)
            idx = (base + cy * W + cx).reshape(n)[inside]
            out.index_add_(0, idx, src[inside] * wgt.reshape(n, 1)[inside])
        return out.reshape(B, H, W, C).permute(0, 3, 1, 2).contiguous()


def softmax_splat(values: Tensor, flow: Tensor, metric: Tensor) -> Tensor:
    """Softmax splatting: sum(v e^m w) / (sum(e^m w) + 1e-22) per target, 0 where nothing
    lands. ``metric`` B x 1 x H x W, larger wins; keep it within +-50 (:func:`splat_metric`)
    so that e^m stays finite in float32."""
    with torch.autocast(device_type=values.device.type, enabled=False):
        dtype = _compute_dtype(values)
        e = metric.to(dtype).exp()
        out = splat(torch.cat([values.to(dtype) * e, e], dim=1), flow)
        return out[:, :-1] / (out[:, -1:] + SPLAT_EPS)


def splat_metric(disparity: Tensor) -> Tensor:
    """The splat metric of B x 1 x H x W ``disparity``: minus its mean over every pixel of the
    image, clamped to +-50 (larger disparity = nearer = wins)."""
    B = disparity.shape[0]
    mean = disparity.reshape(B, -1).mean(dim=1).reshape(B, 1, 1, 1)
    return (disparity - mean).clamp(-METRIC_CLAMP, METRIC_CLAMP)


def warp_maps(disparity: Tensor, cur_from_prev: Tensor, K: Tensor, baseline: Tensor | float,
              extra: Tensor | None = None) -> Tensor:
    """Stacked maps of the previous camera in the current view, along one flow.

    ``disparity`` B x C x H x W: the first map gives the flow and the splat metric
    (:func:`splat_metric`); every map is reprojected on its own depth; ``extra`` (B x E x H
    x W, e.g. costs) is carried unchanged. All are softmax splatted along that flow (the
    released code moves its local map and past costs this way). Returns B x (C + E) x H x W.
    """
    flow, new_d = reproject_disparity(disparity, cur_from_prev, K, baseline)
    metric = splat_metric(disparity[:, :1].to(new_d.dtype))
    vals = new_d if extra is None else torch.cat([new_d, extra.to(new_d.dtype)], dim=1)
    return softmax_splat(vals, flow, metric)


def warp_disparity(disparity: Tensor, cur_from_prev: Tensor, K: Tensor,
                   baseline: Tensor | float,
                   extra: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """A B x 1 x H x W disparity (and optional ``extra``, carried along the same flow with
    the same weights) in the current view. Returns ``(disparity, extra or None)``."""
    out = warp_maps(disparity, cur_from_prev, K, baseline, extra)
    return out[:, :1], (None if extra is None else out[:, 1:])
