"""Moving a past disparity map into the current camera: reprojection and softmax splatting.

TemporalStereo reuses the previous frame's disparity (and past costs) by back-projecting it,
moving the points by ``cur_from_prev`` and projecting them into the current camera, which
gives a flow field and a new disparity per source pixel; the new values are then forward
warped along that flow with softmax splatting (Niklaus & Liu, CVPR 2020) so that nearer
points win where several land on one pixel. Everything here is plain, differentiable PyTorch
(``index_add_`` / ``scatter_reduce``), so it runs on CPU and CUDA alike.

Shapes: disparities Bx1xHxW (pixels of that resolution), poses Bx4x4 ``cur_from_prev``,
intrinsics Bx3x3 at the same resolution, baselines B (metres). Unbatched 4x4 / 3x3 / scalar
inputs broadcast over the batch. The maths runs in float32 with autocast disabled (exp(50)
overflows float16), or in float64 when the disparity / values are float64.
"""

from __future__ import annotations

import torch
from torch import Tensor

METRIC_CLAMP = 50.0
"""Softmax splatting metric bound, as in the reference (prev_disp - mean clamped to +-50)."""


def _compute_dtype(t: Tensor) -> torch.dtype:
    # Poses often arrive as float64 from numpy; float32 is ample for them and fast on GPUs.
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def _batched(x: Tensor | float, batch: int, shape: tuple[int, ...], dtype, device) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if t.dim() == len(shape):
        t = t.unsqueeze(0)
    return t.reshape(-1, *shape).expand(batch, *shape)


def reproject_disparity(disparity: Tensor, cur_from_prev: Tensor, K: Tensor,
                        baseline: Tensor | float) -> tuple[Tensor, Tensor]:
    """Where each pixel of the previous disparity map lands in the current camera.

    ``disparity`` Bx1xHxW of the previous frame (px at this resolution), ``cur_from_prev``
    Bx4x4, ``K`` Bx3x3 at this resolution, ``baseline`` B (m).

    Returns ``(flow Bx2xHxW, new_disparity Bx1xHxW)``: flow is target pixel minus source
    pixel (u, v); new_disparity = fx * b / Z' of each source pixel seen from the current
    camera. Both are 0 where the source disparity <= 0 or the point ends behind the camera.

    The point is never divided by its disparity: with Z = fx b / d and p = K P' / Z,
    p = H (u, v, 1) + K t d / (fx b) where H = K R K^-1 is the homography at infinity, and
    p_z = Z' / Z, so d' = d / p_z stays finite for any d >= 0. H and K t are formed in
    float64 so the identity pose gives exactly zero flow.
    """
    with torch.autocast(device_type=disparity.device.type, enabled=False):
        dtype = _compute_dtype(disparity)
        d = disparity.to(dtype)
        B, _, H, W = d.shape
        dev = d.device
        T = _batched(cur_from_prev, B, (4, 4), torch.float64, dev)
        Kb = _batched(K, B, (3, 3), torch.float64, dev)
        b = torch.as_tensor(baseline, dtype=torch.float64, device=dev).reshape(-1).expand(B)
        fx = Kb[:, 0, 0]
        hom = (Kb @ T[:, :3, :3] @ torch.linalg.inv(Kb)).to(dtype)  # B x 3 x 3
        kt = ((Kb @ T[:, :3, 3:]) / (fx * b).reshape(B, 1, 1)).to(dtype)  # B x 3 x 1

        v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=dev),
                              torch.arange(W, dtype=dtype, device=dev), indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)], dim=0).reshape(1, 3, H * W)
        dflat = d.reshape(B, 1, H * W)
        p = hom @ pix + kt * dflat
        pz = p[:, 2:3]
        ok = (dflat > 0) & (pz > 1e-9)
        pz_safe = torch.where(ok, pz, torch.ones_like(pz))
        # Target minus source, written so that the identity cancels before the division.
        flow = (p[:, :2] - pix[:, :2] * pz) / pz_safe
        flow = torch.where(ok, flow, torch.zeros_like(flow))
        new_d = torch.where(ok, dflat / pz_safe, torch.zeros_like(pz))
        return flow.reshape(B, 2, H, W), new_d.reshape(B, 1, H, W)


def softmax_splat(values: Tensor, flow: Tensor, metric: Tensor, valid: Tensor | None = None,
                  eps: float = 1e-7) -> Tensor:
    """Forward-warp BxCxHxW ``values`` along ``flow`` (Bx2xHxW, target minus source, px).

    Softmax splatting: each source pixel is scattered bilinearly to the 4 target pixels
    around its landing point with weight exp(metric) * bilinear; the output is
    sum(w * v) / (sum(w) + eps) per target, 0 where nothing lands (holes). ``metric`` is
    Bx1xHxW (larger wins); ``valid`` (Bx1xHxW bool, optional) drops sources entirely.

    For stability the exponent is shifted per target by the largest metric landing there
    (a constant of each ratio, so the result is unchanged in exact arithmetic): no weight
    overflows and a lone far-behind contributor does not underflow to a hole. ``eps`` then
    only softens targets whose total bilinear weight is below ~eps.
    Differentiable in ``values``, ``flow`` and ``metric``.
    """
    with torch.autocast(device_type=values.device.type, enabled=False):
        dtype = _compute_dtype(values)
        vals = values.to(dtype)
        fl = flow.to(dtype)
        met = metric.to(dtype)
        B, C, H, W = vals.shape
        dev = vals.device
        n = B * H * W

        v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=dev),
                              torch.arange(W, dtype=dtype, device=dev), indexing="ij")
        x = u + fl[:, 0]
        y = v + fl[:, 1]
        src_ok = torch.isfinite(x) & torch.isfinite(y) & torch.isfinite(met[:, 0])
        if valid is not None:
            src_ok = src_ok & valid.reshape(B, H, W).to(torch.bool)
        # Park unusable sources just outside the image; clamping keeps the long cast defined.
        x = torch.where(src_ok, x, torch.full_like(x, -2.0)).clamp(-2.0, W + 1.0)
        y = torch.where(src_ok, y, torch.full_like(y, -2.0)).clamp(-2.0, H + 1.0)
        x0 = torch.floor(x)
        y0 = torch.floor(y)
        ax = x - x0
        ay = y - y0
        x0 = x0.long()
        y0 = y0.long()
        base = (torch.arange(B, device=dev) * (H * W)).reshape(B, 1, 1)

        idx_list, w_list = [], []
        for dx, dy, wb in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)),
                           (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
            xi, yi = x0 + dx, y0 + dy
            inside = src_ok & (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H) & (wb > 0)
            idx_list.append(torch.where(inside, base + yi * W + xi, torch.zeros_like(xi)))
            w_list.append(torch.where(inside, wb, torch.zeros_like(wb)))
        idx = torch.stack(idx_list).reshape(-1)  # 4 * B*H*W
        wbil = torch.stack(w_list).reshape(-1)
        inside = wbil > 0
        m = met[:, 0].reshape(1, -1).expand(4, -1).reshape(-1)

        with torch.no_grad():
            m_masked = torch.where(inside, m, torch.full_like(m, -torch.inf))
            tmax = torch.full((n,), -torch.inf, dtype=dtype, device=dev)
            tmax = tmax.scatter_reduce(0, idx, m_masked, reduce="amax", include_self=True)
            tmax = torch.where(torch.isfinite(tmax), tmax, torch.zeros_like(tmax))
            shift = tmax[idx]
        arg = torch.where(inside, m - shift, torch.zeros_like(m))
        w = wbil * torch.exp(arg)

        src_vals = vals.permute(0, 2, 3, 1).reshape(1, n, C).expand(4, n, C).reshape(-1, C)
        num = torch.zeros((n, C), dtype=dtype, device=dev).index_add(0, idx, w[:, None] *
                                                                      src_vals)
        den = torch.zeros((n,), dtype=dtype, device=dev).index_add(0, idx, w)
        out = num / (den[:, None] + eps)
        return out.reshape(B, H, W, C).permute(0, 3, 1, 2).contiguous()


def splat_metric(disparity: Tensor, valid: Tensor | None = None) -> Tensor:
    """The reference splatting metric: disparity minus its per-image mean, clamped to +-50.

    The mean is taken over ``valid`` pixels when given (holes would otherwise drag it down).
    """
    B = disparity.shape[0]
    d = disparity.reshape(B, -1)
    if valid is None:
        mean = d.mean(dim=1)
    else:
        vm = valid.reshape(B, -1).to(d.dtype)
        mean = (d * vm).sum(dim=1) / vm.sum(dim=1).clamp_min(1.0)
    return (disparity - mean.reshape(B, 1, 1, 1)).clamp(-METRIC_CLAMP, METRIC_CLAMP)


def warp_disparity(prev_disparity: Tensor, cur_from_prev: Tensor, K: Tensor,
                   baseline: Tensor | float,
                   extra: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """The previous disparity (and optional per-pixel ``extra`` BxCxHxW) in the current view.

    Reprojects ``prev_disparity`` (Bx1xHxW) with :func:`reproject_disparity`, then softmax
    splats the new disparity (and ``extra``, carried along the same flow with the same
    weights) with metric = clamp(prev_disp - mean(prev_disp), -50, 50), so nearer points win.
    Sources with disparity <= 0 or ending behind the camera contribute nothing; targets
    nothing lands on are 0. Returns ``(disparity Bx1xHxW, extra BxCxHxW or None)``.
    """
    flow, new_d = reproject_disparity(prev_disparity, cur_from_prev, K, baseline)
    src_valid = (prev_disparity > 0) & (new_d > 0)
    metric = splat_metric(prev_disparity.to(new_d.dtype), src_valid)
    vals = new_d if extra is None else torch.cat([new_d, extra.to(new_d.dtype)], dim=1)
    out = softmax_splat(vals, flow, metric, valid=src_valid)
    return out[:, :1], (None if extra is None else out[:, 1:])


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics (3x3 or Bx3x3) of the image resized by (sx, sy).

    Pixel-centre convention cx' = (cx + 0.5) * sx - 0.5, as ``tsmap.core.StereoCalib.scaled``.
    """
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def downscale_intrinsics(K: Tensor, factor_x: float, factor_y: float) -> Tensor:
    """Bx4x4 float32 intrinsics of an image downscaled ``factor`` times, the released way.

    Rows 0 and 1 of the homogeneous K are divided by the factors, so cx' = cx / f rather
    than the pixel-centre (cx + 0.5) / f - 0.5: the released weights learned with this.
    """
    K = torch.as_tensor(K)
    Kb = K.reshape(-1, K.shape[-2], K.shape[-1]).float()
    out = torch.eye(4, dtype=torch.float32, device=K.device).repeat(Kb.shape[0], 1, 1)
    out[:, :3, :3] = Kb[:, :3, :3]
    return torch.cat([out[:, 0:1] / factor_x, out[:, 1:2] / factor_y, out[:, 2:]], dim=1)


def project_depths(depth: Tensor, K: Tensor, cur_from_prev: Tensor) -> tuple[Tensor, Tensor]:
    """Move C stacked depth maps (BxCxHxW, metres, previous camera) into the current camera.

    ``K`` is Bx4x4 at this resolution, ``cur_from_prev`` Bx4x4. Returns ``(flow Bx2xHxW,
    depth Bx C x H x W)``: the flow (target minus source pixel) of the first map only, and
    every map's depth seen from the current camera. float32 with the released code's
    operations and epsilon (pixel = s_xy / (s_z + 1e-7)), so results match it to the ulp.
    """
    with torch.autocast(device_type=depth.device.type, enabled=False):
        d = depth.float()
        B, C, H, W = d.shape
        dev = d.device
        K4 = K.float().expand(B, 4, 4)
        T = cur_from_prev.float().expand(B, 4, 4)
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32, device=dev),
                              torch.arange(W, dtype=torch.float32, device=dev), indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, H * W)
        homo = pix.repeat(B, 1, C)
        pts = torch.matmul(torch.inverse(K4)[:, :3, :3], homo) * d.reshape(B, 1, C * H * W)
        pts = torch.cat([pts, torch.ones_like(pts[:, :1])], dim=1)
        s = torch.matmul(torch.matmul(K4, T)[:, :3, :], pts)
        first = s[:, :, :H * W]
        flow = first[:, :2] / (first[:, 2:3] + 1e-7) - pix[:, :2]
        return flow.reshape(B, 2, H, W), s[:, 2].reshape(B, C, H, W)


def splat_sum(values: Tensor, flow: Tensor) -> Tensor:
    """Summation splatting: every source pixel adds ``value * w`` to the (up to) 4 pixels
    around ``(u, v) + flow`` that lie inside the image, w the bilinear weights from the floor
    corner. Sources whose landing point is not finite contribute nothing. float32."""
    with torch.autocast(device_type=values.device.type, enabled=False):
        vals = values.float()
        fl = flow.float()
        B, C, H, W = vals.shape
        dev = vals.device
        n = B * H * W
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32, device=dev),
                              torch.arange(W, dtype=torch.float32, device=dev), indexing="ij")
        x = u + fl[:, 0]
        y = v + fl[:, 1]
        ok = torch.isfinite(x) & torch.isfinite(y)
        # Beyond [-2, size + 1] no corner is inside; the clamp keeps the integer cast defined.
        x = torch.where(ok, x, torch.full_like(x, -2.0)).clamp(-2.0, W + 1.0)
        y = torch.where(ok, y, torch.full_like(y, -2.0)).clamp(-2.0, H + 1.0)
        x0 = torch.floor(x)
        y0 = torch.floor(y)
        x1 = x0 + 1
        y1 = y0 + 1
        xi = x0.long()
        yi = y0.long()
        base = (torch.arange(B, device=dev) * (H * W)).reshape(B, 1, 1)
        src = vals.permute(0, 2, 3, 1).reshape(n, C)
        out = torch.zeros((n, C), dtype=torch.float32, device=dev)
        for dx, dy, wgt in ((0, 0, (x1 - x) * (y1 - y)), (1, 0, (x - x0) * (y1 - y)),
                            (0, 1, (x1 - x) * (y - y0)), (1, 1, (x - x0) * (y - y0))):
            cx, cy = xi + dx, yi + dy
            inside = (ok & (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)).reshape(n)
            idx = (base + cy * W + cx).reshape(n)[inside]
            out.index_add_(0, idx, src[inside] * wgt.reshape(n, 1)[inside])
        return out.reshape(B, H, W, C).permute(0, 3, 1, 2).contiguous()


def softmax_splat_plain(values: Tensor, flow: Tensor, metric: Tensor) -> Tensor:
    """Softmax splatting as released: sum(v e^m w) / (sum(e^m w) + 1e-22), no stabilising
    shift (the metric is clamped to +-50 by the caller), holes 0."""
    with torch.autocast(device_type=values.device.type, enabled=False):
        e = metric.float().exp()
        out = splat_sum(torch.cat([values.float() * e, e], dim=1), flow)
        return out[:, :-1] / (out[:, -1:] + 1e-22)
