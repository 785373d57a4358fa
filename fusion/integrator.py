"""Projective TSDF update with per-observation weights, in numpy over a frame's voxels.

Same model as Open3D's integrator (projective sdf = depth - z along the optical axis, nearest
pixel, tsdf = min(sdf/trunc, 1), voxels with sdf < -trunc untouched), with the running
averages of tsdf and colour weighted by each observation's weight and 'weight' accumulating
it (with unit weights this is exactly Open3D's update).
"""

from __future__ import annotations

import numpy as np
from tsmap.core import StereoCalib

from .grid import BlockGrid, o3d


def integrate_weighted(grid: BlockGrid, blocks, depth: np.ndarray, color: np.ndarray,
                       calib: StereoCalib, cam_from_world: np.ndarray, weight: np.ndarray,
                       trunc_m: float, tensor_update: bool = False) -> None:
    """Fuse ``depth`` (HxW metres, 0 = none) and ``color`` (HxWx3 uint8) seen from
    ``cam_from_world`` into the ``blocks`` (an Open3D tensor of block coordinates, allocated
    here), each pixel's observation weighing ``weight`` (HxW).

    ``tensor_update``: on a CPU grid too, update through Open3D tensor indexing (the path
    CUDA grids take) instead of numpy views.
    """
    H, W = depth.shape
    r = grid.block_resolution
    r3 = r ** 3
    vs = grid.voxel_size
    buf = grid.activate(blocks)
    keys = blocks.cpu().numpy().astype(np.float64)
    # Image-plane coordinates (u z, v z, z) of every voxel as block origin + in-block
    # offset, each a small product (float32 is exact enough), laid out (block,
    # z*r*r + y*r + x) like the attribute buffers. The principal point is shifted by
    # half a pixel so that truncation gives the nearest pixel centre, as in the
    # built-in path.
    K = np.array([[calib.fx, 0.0, calib.cx + 0.5], [0.0, calib.fy, calib.cy + 0.5],
                  [0.0, 0.0, 1.0]])
    P = K @ cam_from_world[:3, :3]
    base = ((keys * (r * vs)) @ P.T + K @ cam_from_world[:3, 3]).astype(np.float32)
    zz, yy, xx = np.meshgrid(np.arange(r), np.arange(r), np.arange(r), indexing="ij")
    off = ((np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1) * vs) @ P.T).astype(np.float32)
    Z = base[:, 2:3] + off[None, :, 2]
    uz = base[:, 0:1] + off[None, :, 0]
    vz = base[:, 1:2] + off[None, :, 1]
    # Inside the image, tested before dividing: 0 <= u <= W - 1 is 0 <= u z <= (W - 1) z.
    ok = (Z > 1e-6) & (uz >= 0) & (vz >= 0) & (uz <= (W - 1) * Z) & (vz <= (H - 1) * Z)
    sel = np.flatnonzero(ok)
    z = Z.reshape(-1)[sel]
    pix = (vz.reshape(-1)[sel] / z).astype(np.int32) * np.int32(W)
    pix += (uz.reshape(-1)[sel] / z).astype(np.int32)
    d = np.take(depth.reshape(-1), pix)
    trunc = np.float32(trunc_m)
    sdf = d - z
    use = np.flatnonzero((d > 0) & (sdf >= -trunc))
    if use.size == 0:
        return
    sel, pix = sel[use], pix[use]
    obs_tsdf = np.minimum(sdf[use] * np.float32(1.0 / trunc), np.float32(1.0))
    idx = np.take(buf, sel // r3) * r3 + sel % r3
    w_obs = np.take(weight.reshape(-1), pix).astype(np.float32, copy=False)
    obs_rgb = np.take(color.reshape(-1, 3), pix, axis=0).astype(np.float32)
    if grid.on_cpu and not tensor_update:
        _update_numpy(grid, idx, obs_tsdf, w_obs, obs_rgb)
    else:
        _update_tensor(grid, idx, obs_tsdf, w_obs, obs_rgb)


# Weighted running averages, in place. The numpy version works on views of CPU buffers;
# the tensor version gathers and scatters through Open3D indexing (any device).


def _update_numpy(grid: BlockGrid, idx, obs_tsdf, w_obs, obs_rgb) -> None:
    # take/put: about twice as fast as fancy indexing on these flat buffers.
    ts = grid.flat("tsdf").numpy()[:, 0]
    wt = grid.flat("weight").numpy()[:, 0]
    cl = grid.flat("color").numpy()
    w_new = np.take(wt, idx) + w_obs
    a = w_obs / w_new
    t_old = np.take(ts, idx)
    np.put(ts, idx, t_old + (obs_tsdf - t_old) * a)
    c_old = np.take(cl, idx, axis=0)
    cl[idx] = c_old + (obs_rgb - c_old) * a[:, None]
    np.put(wt, idx, w_new)


def _update_tensor(grid: BlockGrid, idx, obs_tsdf, w_obs, obs_rgb) -> None:
    o3c = o3d().core
    dev = grid.device
    ti = o3c.Tensor(np.ascontiguousarray(idx, dtype=np.int64), device=dev)
    ts_t, wt_t, cl_t = grid.flat("tsdf"), grid.flat("weight"), grid.flat("color")
    w_new = wt_t[ti].cpu().numpy()[:, 0] + w_obs
    a = w_obs / w_new
    ts_old = ts_t[ti].cpu().numpy()[:, 0]
    cl_old = cl_t[ti].cpu().numpy()
    ts_t[ti] = o3c.Tensor(np.ascontiguousarray((ts_old + (obs_tsdf - ts_old) * a)[:, None],
                                               dtype=np.float32), device=dev)
    cl_t[ti] = o3c.Tensor(np.ascontiguousarray(cl_old + (obs_rgb - cl_old) * a[:, None],
                                               dtype=np.float32), device=dev)
    wt_t[ti] = o3c.Tensor(np.ascontiguousarray(w_new[:, None], dtype=np.float32), device=dev)
