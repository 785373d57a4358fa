"""TSDF fusion on Open3D's tensor VoxelBlockGrid: integrate depth, extract cloud and mesh, save.

Open3D is imported inside the functions that need it so that importing this module (and the
PointCloud / Mesh dataclasses that export.py and render.py use) stays cheap.

Voxel layout (Open3D's): a block with integer coordinate ``b`` holds ``r**3`` voxels; voxel
``(x, y, z)`` of it sits at world position ``(b * r + (x, y, z)) * voxel_size`` and its value
lives at ``attribute[buf, z, y, x]``. Marching cubes builds the cube spanning voxel ``v`` to
``v + 1`` from the block that owns ``v``; the rolling mode relies on that ownership rule.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from tsmap.core import ConfigError, FrameError, StereoCalib, TsmapError
from tsmap.core.geometry import invert
from tsmap.core.io import atomic_write

_WEIGHTINGS = ("uniform", "stereo")
_DEVICES = ("auto", "cpu", "cuda")
_FORMAT_VERSION = 1


@dataclass
class TsdfConfig:
    """Configuration of a TsdfMap."""

    voxel_size: float = 0.1
    """Voxel edge length in metres (0.1 suits street scenes at KITTI resolution)."""
    trunc_voxels: float = 6.0
    """Truncation distance in voxels: the signed distance is clipped at trunc_voxels*voxel_size.
    Projective distances shrink on surfaces seen at grazing angles (the road), so a narrow band
    misses the voxels just below them: 4 voxels leave holes in the road 7-15 m ahead."""
    depth_max: float = 30.0
    """Depths beyond this many metres are ignored (stereo depth error grows with depth^2)."""
    depth_min: float = 0.3
    """Depths below this many metres are ignored."""
    block_resolution: int = 8
    """Voxels per block edge (8 or 16); blocks are the unit of allocation and of rolling."""
    initial_block_count: int = 4096
    """Blocks allocated up front; the hash map grows (doubling) whenever a frame needs more."""
    device: str = "auto"
    """"auto" (CUDA:0 when Open3D sees a CUDA device, else CPU), "cpu" or "cuda"."""
    weighting: str = "stereo"
    """"stereo" (each observation weighs ~1/sigma_z^2 with sigma_z = z^2*sigma_d/(fx*b), times
    the depth's per-pixel confidence; the weighted running average and the extraction
    threshold ``stereo_min_weight`` both use it) or "uniform" (every observation weighs 1;
    Open3D's built-in integrator). Stereo weighting makes the map on real KITTI right to
    0.2 m at 82 % of its points instead of 66 % (README, "Map accuracy")."""
    sigma_disparity_px: float = 0.5
    """Disparity noise (px) assumed by the stereo weighting."""
    stereo_full_weight_sigma_voxels: float = 0.5
    """Stereo weighting: observations whose depth sigma is below this many voxels weigh 1;
    noisier ones weigh (this / sigma_z)^2."""
    stereo_weight_min: float = 1e-3
    """Stereo weighting: lower bound of an observation's weight, so far-only surfaces remain."""
    min_weight: float = 1.0
    """Uniform weighting, extraction threshold: a voxel takes part in the cloud/mesh once its
    weight (the number of observations, each scaled by the optional per-pixel weight) reaches
    this. Raise it to drop surfaces seen only once (floaters of noisy depth)."""
    stereo_min_weight: float = 0.0075
    """Stereo weighting, extraction threshold on the accumulated stereo weight (an observation
    with sigma_z under stereo_full_weight_sigma_voxels counts 1): surfaces seen only from far
    away, where stereo depth is poor, stay out of the cloud/mesh until seen often enough.
    0.0075 admits one confident look from about 20 m at KITTI's geometry."""
    min_component_triangles: int = 50
    """At export, mesh components of fewer triangles than this (and the cloud points on
    them) are dropped as floaters; 0 keeps everything."""
    rolling_radius_m: float | None = None
    """Rolling mode: after each frame, blocks farther than this from the camera are extracted
    into the kept cloud/mesh and dropped from the grid, so the grid's memory stays bounded.
    Should exceed depth_max so blocks still in view are not dropped."""

    def validate(self) -> None:
        """Raise ConfigError naming the first invalid field."""
        def bad(name: str, expected: str) -> ConfigError:
            return ConfigError(f"fusion.{name}={getattr(self, name)!r}: expected {expected}")

        if not self.voxel_size > 0:
            raise bad("voxel_size", "a positive number of metres")
        if not self.trunc_voxels >= 1:
            raise bad("trunc_voxels", "at least 1")
        if not 0 <= self.depth_min < self.depth_max:
            raise bad("depth_max", f"greater than depth_min={self.depth_min}")
        if self.block_resolution not in (4, 8, 16, 32):
            raise bad("block_resolution", "4, 8, 16 or 32")
        if self.initial_block_count < 1:
            raise bad("initial_block_count", "at least 1")
        if self.device not in _DEVICES:
            raise bad("device", "one of " + ", ".join(_DEVICES))
        if self.weighting not in _WEIGHTINGS:
            raise bad("weighting", "one of " + ", ".join(_WEIGHTINGS))
        if not self.sigma_disparity_px > 0:
            raise bad("sigma_disparity_px", "a positive number of pixels")
        if not self.stereo_full_weight_sigma_voxels > 0:
            raise bad("stereo_full_weight_sigma_voxels", "a positive number")
        if not 0 < self.stereo_weight_min <= 1:
            raise bad("stereo_weight_min", "in (0, 1]")
        if not self.min_weight >= 0:
            raise bad("min_weight", "zero or positive")
        if not self.stereo_min_weight >= 0:
            raise bad("stereo_min_weight", "zero or positive")
        if self.min_component_triangles < 0:
            raise bad("min_component_triangles", "zero or a positive number of triangles")
        if self.rolling_radius_m is not None and not self.rolling_radius_m > 0:
            raise bad("rolling_radius_m", "a positive number of metres or None")


@dataclass
class PointCloud:
    """A coloured point cloud."""

    points: np.ndarray  # Nx3 float32, world frame
    colors: np.ndarray  # Nx3 uint8 RGB
    normals: np.ndarray | None = None  # Nx3 float32 unit vectors

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class Mesh:
    """A triangle mesh with per-vertex colours."""

    vertices: np.ndarray  # Nx3 float32, world frame
    triangles: np.ndarray  # Mx3 int32 vertex indices
    colors: np.ndarray  # Nx3 uint8 RGB
    normals: np.ndarray | None = None  # Nx3 float32 unit vectors

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])


# ------------------------------------------------------------------------------ helpers


def _o3d():
    import open3d as o3d  # heavy: imported on first use only

    return o3d


def _resolve_device(name: str):
    o3d = _o3d()
    o3c = o3d.core
    if name == "cpu":
        return o3c.Device("CPU:0")
    cuda_ok = bool(o3c.cuda.is_available())
    if name == "cuda":
        if not cuda_ok:
            raise ConfigError("fusion.device='cuda': this Open3D build sees no CUDA device; "
                              "expected 'auto' or 'cpu'")
        return o3c.Device("CUDA:0")
    return o3c.Device("CUDA:0" if cuda_ok else "CPU:0")


def _pack(keys: np.ndarray) -> np.ndarray:
    """One int64 per integer 3-vector (21 bits per axis, offset), for set operations."""
    k = np.asarray(keys, dtype=np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def _to_uint8(colors01: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(colors01, dtype=np.float32) * 255.0), 0, 255).astype(
        np.uint8)


def _is_cpu(t) -> bool:
    return t.device.get_type() == t.device.DeviceType.CPU


def _get_blocks(grid, name: str, buf: np.ndarray) -> np.ndarray:
    """Copy of attribute ``name`` of the blocks at buffer indices ``buf`` (host array)."""
    t = grid.attribute(name)
    idx = np.ascontiguousarray(buf, dtype=np.int64)
    if _is_cpu(t):  # numpy fancy indexing on the shared buffer: far faster than Open3D's
        return t.numpy()[idx]
    o3c = _o3d().core
    return t[o3c.Tensor(idx, device=t.device)].cpu().numpy()


def _set_blocks(grid, name: str, buf: np.ndarray, values) -> None:
    """Write ``values`` (array or scalar) into attribute ``name`` of the blocks at ``buf``."""
    t = grid.attribute(name)
    idx = np.ascontiguousarray(buf, dtype=np.int64)
    if _is_cpu(t):
        t.numpy()[idx] = values
        return
    o3c = _o3d().core
    ti = o3c.Tensor(idx, device=t.device)
    if np.isscalar(values):
        t[ti] = float(values)
    else:
        t[ti] = o3c.Tensor(np.ascontiguousarray(values, dtype=np.float32), device=t.device)


def _atomic_write_bytes(path: Path, write) -> None:
    """Call write(fileobj) on a temp file next to path, then rename it onto path."""
    atomic_write(path, write)


# ------------------------------------------------------------------------------ the map


class TsdfMap:
    """A truncated signed distance map fused from depth images and camera poses."""

    def __init__(self, config: TsdfConfig | None = None):
        self.config = config if config is not None else TsdfConfig()
        self.config.validate()
        self._device = _resolve_device(self.config.device)
        self._attrs = ("tsdf", "weight", "color")
        # Use the device-generic voxel update on CPU too (tests exercise the CUDA code path).
        self._tensor_update = False
        self._vbg = self._new_grid(self.config.initial_block_count)
        self._num_integrated = 0
        # Rolling mode: surface pieces of the blocks dropped so far.
        self._kept_points: list[PointCloud] = []
        self._kept_meshes: list[Mesh] = []

    # ---------------------------------------------------------------- properties

    @property
    def device(self) -> str:
        """The Open3D device the grid lives on ("CPU:0" or "CUDA:0")."""
        return str(self._device)

    @property
    def num_blocks(self) -> int:
        """Voxel blocks currently allocated in the grid (not counting rolled-out ones)."""
        return int(self._vbg.hashmap().size())

    @property
    def num_integrated(self) -> int:
        """Frames integrated so far."""
        return self._num_integrated

    @property
    def memory_bytes(self) -> int:
        """Bytes held: the grid's value buffers at their current capacity plus kept pieces."""
        r3 = self.config.block_resolution ** 3
        channels = sum(3 if a == "color" else 1 for a in self._attrs)
        grid = int(self._vbg.hashmap().capacity()) * (r3 * channels * 4 + 3 * 4)
        kept = sum(p.points.nbytes + p.colors.nbytes + (p.normals.nbytes if p.normals is not None
                                                          else 0) for p in self._kept_points)
        kept += sum(m.vertices.nbytes + m.triangles.nbytes + m.colors.nbytes
                    + (m.normals.nbytes if m.normals is not None else 0)
                    for m in self._kept_meshes)
        return grid + kept

    # ---------------------------------------------------------------- grid plumbing

    def _new_grid(self, block_count: int):
        o3d = _o3d()
        o3c = o3d.core
        channels = [3 if a == "color" else 1 for a in self._attrs]
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=list(self._attrs),
            attr_dtypes=[o3c.float32] * len(self._attrs),
            attr_channels=channels,
            voxel_size=float(self.config.voxel_size),
            block_resolution=int(self.config.block_resolution),
            block_count=int(max(1, block_count)),
            device=self._device,
        )

    def _reserve(self, extra: int) -> None:
        """Grow the hash map before activating ``extra`` blocks (the CUDA backend cannot
        rehash in the middle of an insertion; on CPU this also keeps growth to doubling)."""
        hm = self._vbg.hashmap()
        need = int(hm.size()) + int(extra)
        cap = int(hm.capacity())
        if need > cap:
            hm.reserve(max(need, 2 * cap))

    def _flat(self, name: str):
        """The attribute as a flat (blocks*r^3, channels) tensor view."""
        t = self._vbg.attribute(name)
        ch = 3 if name == "color" else 1
        return t.reshape((-1, ch))

    def _keys_np(self) -> tuple[np.ndarray, np.ndarray]:
        """(block coords Kx3 int32, buffer indices K int64) of the allocated blocks."""
        hm = self._vbg.hashmap()
        buf = hm.active_buf_indices().to(self._o3c.int64).cpu().numpy().reshape(-1)
        keys = hm.key_tensor().cpu().numpy()[buf]
        return keys.astype(np.int32), buf

    @property
    def _o3c(self):
        return _o3d().core

    def _values_np(self, name: str, buf: np.ndarray) -> np.ndarray:
        """Copies of one attribute's values for the blocks at buffer indices ``buf``."""
        return _get_blocks(self._vbg, name, buf)

    # ---------------------------------------------------------------- integration

    def integrate(self, depth_m: np.ndarray, color: np.ndarray, calib: StereoCalib,
                  world_from_cam: np.ndarray, weight: np.ndarray | None = None) -> None:
        """Fuse one depth image seen from ``world_from_cam``.

        depth_m: HxW metres, 0 (or non-finite) where invalid; apply any validity mask first.
        color: HxWx3 uint8 RGB of the same size. weight: optional HxW per-pixel confidence
        (>= 0, 0 = skip) that scales the observation's weight.
        """
        o3d = _o3d()
        o3c = o3d.core
        cfg = self.config
        depth = np.asarray(depth_m)
        H, W = int(calib.height), int(calib.width)
        if depth.shape != (H, W):
            raise FrameError(f"depth of shape {depth.shape}: expected {(H, W)} to match the "
                             "calibration")
        color = np.asarray(color)
        if color.shape != (H, W, 3):
            raise FrameError(f"colour image of shape {color.shape}: expected {(H, W, 3)}")
        T = np.asarray(world_from_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise FrameError("world_from_cam: expected a finite 4x4 transform")
        depth = depth.astype(np.float32, copy=True)
        ok = np.isfinite(depth) & (depth >= cfg.depth_min) & (depth <= cfg.depth_max)
        if weight is not None:
            weight = np.asarray(weight, dtype=np.float32)
            if weight.shape != (H, W):
                raise FrameError(f"weight of shape {weight.shape}: expected {(H, W)}")
            ok &= np.isfinite(weight) & (weight > 0)
        depth[~ok] = 0.0
        # Open3D's "extrinsic" is cam_from_world; this is the one place it is formed.
        cam_from_world = invert(T)
        K = o3c.Tensor(calib.K, o3c.float64)
        E = o3c.Tensor(cam_from_world, o3c.float64)
        dimg = o3d.t.geometry.Image(o3c.Tensor(depth, device=self._device))
        self._num_integrated += 1
        if not ok.any():
            self._roll(T)
            return
        blocks = self._vbg.compute_unique_block_coordinates(
            dimg, K, E, 1.0, float(cfg.depth_max), float(cfg.trunc_voxels))
        self._reserve(int(blocks.shape[0]))
        if self.config.weighting == "uniform" and weight is None:
            # Open3D samples pixel int(u), treating pixel u as covering [u, u+1); shifting the
            # principal point by half a pixel makes that the nearest pixel centre, as in
            # core/geometry (without it the map is biased by half a pixel). Its colour lookup
            # has its own, tighter bounds and leaves black voxels along the image border, so
            # the colour image gets a one-pixel replicated margin (and intrinsics to match).
            Kd = calib.K.copy()
            Kd[:2, 2] += 0.5
            Kc = Kd.copy()
            Kc[:2, 2] += 1.0
            rgb = np.pad(np.asarray(color, dtype=np.float32) / np.float32(255.0),
                         ((1, 1), (1, 1), (0, 0)), mode="edge")
            cimg = o3d.t.geometry.Image(o3c.Tensor(rgb, device=self._device))
            self._vbg.integrate(blocks, dimg, cimg, o3c.Tensor(Kd, o3c.float64),
                                o3c.Tensor(Kc, o3c.float64), E, 1.0, float(cfg.depth_max),
                                float(cfg.trunc_voxels))
        else:
            self._integrate_weighted(blocks, depth, color, calib, cam_from_world, weight)
        self._roll(T)

    def _threshold(self) -> float:
        cfg = self.config
        thr = float(cfg.stereo_min_weight if cfg.weighting == "stereo" else cfg.min_weight)
        # Open3D keeps voxels with weight strictly above its threshold; ours is inclusive.
        return thr * (1.0 - 1e-6)

    def _observation_weight(self, depth: np.ndarray, calib: StereoCalib) -> np.ndarray | None:
        """Per-pixel stereo weight (None = uniform)."""
        cfg = self.config
        if cfg.weighting != "stereo":
            return None
        sigma_full = cfg.stereo_full_weight_sigma_voxels * cfg.voxel_size
        with np.errstate(divide="ignore", invalid="ignore"):
            sigma_z = depth * depth * (cfg.sigma_disparity_px / calib.fx_baseline)
            w = (sigma_full / sigma_z) ** 2
        return np.clip(np.nan_to_num(w, nan=1.0, posinf=1.0), cfg.stereo_weight_min,
                       1.0).astype(np.float32)

    def _integrate_weighted(self, blocks, depth: np.ndarray, color: np.ndarray,
                            calib: StereoCalib, cam_from_world: np.ndarray,
                            weight: np.ndarray | None) -> None:
        """Projective TSDF update with per-observation weights (numpy over active voxels).

        Same model as Open3D's integrator (projective sdf = depth - z along the optical axis,
        nearest pixel, tsdf = min(sdf/trunc, 1), voxels with sdf < -trunc untouched), with the
        running averages of tsdf and colour weighted by w = confidence * stereo weight, and
        'weight' accumulating w (with w = 1 this is exactly Open3D's update).
        """
        o3c = self._o3c
        cfg = self.config
        H, W = depth.shape
        r = int(cfg.block_resolution)
        r3 = r ** 3
        vs = float(cfg.voxel_size)
        hm = self._vbg.hashmap()
        hm.activate(blocks)
        buf, _ = hm.find(blocks)
        buf = buf.to(o3c.int64).cpu().numpy().reshape(-1)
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
        trunc = np.float32(cfg.trunc_voxels * cfg.voxel_size)
        sdf = d - z
        use = np.flatnonzero((d > 0) & (sdf >= -trunc))
        if use.size == 0:
            return
        sel, pix = sel[use], pix[use]
        obs_tsdf = np.minimum(sdf[use] * np.float32(1.0 / trunc), np.float32(1.0))
        idx = np.take(buf, sel // r3) * r3 + sel % r3
        w_px = np.ones(H * W, np.float32) if weight is None else weight.reshape(-1)
        stereo = self._observation_weight(depth, calib)
        if stereo is not None:
            w_px = w_px * stereo.reshape(-1)
        w_obs = np.take(w_px, pix).astype(np.float32, copy=False)
        obs_rgb = np.take(color.reshape(-1, 3), pix, axis=0).astype(np.float32)

        if self._device.get_type() == o3c.Device.DeviceType.CPU and not self._tensor_update:
            self._update_numpy(idx, obs_tsdf, w_obs, obs_rgb)
        else:
            self._update_tensor(idx, obs_tsdf, w_obs, obs_rgb)

    # Weighted running averages, in place. The numpy version works on views of CPU buffers;
    # the tensor version gathers and scatters through Open3D indexing (any device).

    def _update_numpy(self, idx, obs_tsdf, w_obs, obs_rgb) -> None:
        # take/put: about twice as fast as fancy indexing on these flat buffers.
        ts = self._flat("tsdf").numpy()[:, 0]
        wt = self._flat("weight").numpy()[:, 0]
        cl = self._flat("color").numpy()
        w_new = np.take(wt, idx) + w_obs
        a = w_obs / w_new
        t_old = np.take(ts, idx)
        np.put(ts, idx, t_old + (obs_tsdf - t_old) * a)
        c_old = np.take(cl, idx, axis=0)
        cl[idx] = c_old + (obs_rgb - c_old) * a[:, None]
        np.put(wt, idx, w_new)

    def _update_tensor(self, idx, obs_tsdf, w_obs, obs_rgb) -> None:
        o3c = self._o3c
        dev = self._device
        ti = o3c.Tensor(np.ascontiguousarray(idx, dtype=np.int64), device=dev)
        ts_t, wt_t, cl_t = self._flat("tsdf"), self._flat("weight"), self._flat("color")
        w_new = wt_t[ti].cpu().numpy()[:, 0] + w_obs
        a = w_obs / w_new
        ts_old = ts_t[ti].cpu().numpy()[:, 0]
        cl_old = cl_t[ti].cpu().numpy()
        ts_t[ti] = o3c.Tensor(np.ascontiguousarray((ts_old + (obs_tsdf - ts_old) * a)[:, None],
                                                   dtype=np.float32), device=dev)
        cl_t[ti] = o3c.Tensor(np.ascontiguousarray(cl_old + (obs_rgb - cl_old) * a[:, None],
                                                   dtype=np.float32), device=dev)
        wt_t[ti] = o3c.Tensor(np.ascontiguousarray(w_new[:, None], dtype=np.float32),
                              device=dev)

    # ---------------------------------------------------------------- rolling mode

    def _roll(self, world_from_cam: np.ndarray) -> None:
        radius = self.config.rolling_radius_m
        if radius is None or self.num_blocks == 0:
            return
        keys, buf = self._keys_np()
        size = self.config.block_resolution * self.config.voxel_size
        centres = (keys.astype(np.float64) + 0.5) * size
        far = np.linalg.norm(centres - world_from_cam[:3, 3], axis=1) > radius
        if far.any():
            self._write_out(keys, buf, far)

    def _write_out(self, keys: np.ndarray, buf: np.ndarray, drop: np.ndarray) -> None:
        """Extract the surface that involves the dropped blocks' voxels, keep it, and free
        those blocks.

        The extraction runs on a scratch grid of the dropped blocks plus their allocated
        neighbours, so cubes and edges straddling into a neighbour are complete; an element
        is kept when one of its voxels lies in a dropped block. Elements whose voxels are
        all in remaining blocks come out later, so nothing is lost or repeated.
        """
        o3c = self._o3c
        r = self.config.block_resolution
        packed = _pack(keys)
        drop_keys = keys[drop]
        drop_set = np.sort(packed[drop])
        offs = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"),
                        -1).reshape(-1, 3)
        around = _pack((drop_keys[:, None, :] + offs[None]).reshape(-1, 3))
        ring = np.isin(packed, around) & ~drop
        sel = drop | ring
        scratch_keys = keys[sel]
        scratch = self._new_grid(int(sel.sum()))
        shm = scratch.hashmap()
        kt = o3c.Tensor(np.ascontiguousarray(scratch_keys), device=self._device)
        shm.activate(kt)
        sbuf, _ = shm.find(kt)
        sbuf_np = sbuf.to(o3c.int64).cpu().numpy()
        for name in self._attrs:
            _set_blocks(scratch, name, sbuf_np, self._values_np(name, buf[sel]))

        def in_drop(vox: np.ndarray) -> np.ndarray:
            b = np.floor_divide(vox, r)
            pk = _pack(b)
            pos = np.clip(np.searchsorted(drop_set, pk), 0, drop_set.size - 1)
            return drop_set[pos] == pk

        vs = self.config.voxel_size
        thr = self._threshold()
        cloud = self._cloud_from(scratch.extract_point_cloud(thr))
        if len(cloud):
            q = cloud.points.astype(np.float64) / vs
            rq = np.rint(q)
            on_grid = np.abs(q - rq) < 1e-3
            lo = np.where(on_grid, rq, np.floor(q)).astype(np.int64)
            hi = np.where(on_grid, rq, np.floor(q) + 1).astype(np.int64)
            keep = in_drop(lo) | in_drop(hi)
            if keep.any():
                self._kept_points.append(PointCloud(
                    cloud.points[keep], cloud.colors[keep],
                    None if cloud.normals is None else cloud.normals[keep]))
        mesh = self._mesh_from(scratch.extract_triangle_mesh(thr))
        if mesh.num_triangles:
            cen = mesh.vertices[mesh.triangles].astype(np.float64).mean(axis=1) / vs
            v0 = np.floor(cen).astype(np.int64)
            keep = np.zeros(len(v0), bool)
            for c in np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"),
                              -1).reshape(-1, 3):
                keep |= in_drop(v0 + c)
            if keep.any():
                tris = mesh.triangles[keep]
                used, inv = np.unique(tris.reshape(-1), return_inverse=True)
                self._kept_meshes.append(Mesh(
                    mesh.vertices[used], inv.reshape(-1, 3).astype(np.int32),
                    mesh.colors[used], None if mesh.normals is None else mesh.normals[used]))
        # Zero the freed buffers: the hash map hands them out again without clearing them.
        dbuf = buf[drop]
        for name in self._attrs:
            _set_blocks(self._vbg, name, dbuf, 0.0)
        self._vbg.hashmap().erase(o3c.Tensor(np.ascontiguousarray(drop_keys),
                                             device=self._device))

    # ---------------------------------------------------------------- extraction

    @staticmethod
    def _cloud_from(pcd) -> PointCloud:
        pt = pcd.point
        if "positions" not in pt or pt["positions"].shape[0] == 0:
            return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                              np.zeros((0, 3), np.float32))
        pts = pt["positions"].cpu().numpy().astype(np.float32)
        cols = _to_uint8(pt["colors"].cpu().numpy()) if "colors" in pt else np.zeros(
            (len(pts), 3), np.uint8)
        nrm = pt["normals"].cpu().numpy().astype(np.float32) if "normals" in pt else None
        return PointCloud(pts, cols, nrm)

    @staticmethod
    def _mesh_from(tm) -> Mesh:
        vx = tm.vertex
        if "positions" not in vx or vx["positions"].shape[0] == 0:
            return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                        np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))
        verts = vx["positions"].cpu().numpy().astype(np.float32)
        tris = tm.triangle["indices"].cpu().numpy().astype(np.int32)
        cols = _to_uint8(vx["colors"].cpu().numpy()) if "colors" in vx else np.zeros(
            (len(verts), 3), np.uint8)
        nrm = vx["normals"].cpu().numpy().astype(np.float32) if "normals" in vx else None
        return Mesh(verts, tris, cols, nrm)

    def extract_point_cloud(self) -> PointCloud:
        """Surface points (zero crossings) of every voxel with weight >= min_weight, including
        the parts already rolled out of the grid."""
        parts = list(self._kept_points)
        if self.num_blocks:
            parts.append(self._cloud_from(
                self._vbg.extract_point_cloud(self._threshold())))
        parts = [p for p in parts if len(p)]
        if not parts:
            return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                              np.zeros((0, 3), np.float32))
        normals = (np.concatenate([p.normals for p in parts])
                   if all(p.normals is not None for p in parts) else None)
        return PointCloud(np.concatenate([p.points for p in parts]),
                          np.concatenate([p.colors for p in parts]), normals)

    def extract_mesh(self) -> Mesh:
        """Marching-cubes mesh of the map (rolled-out parts included, welded at the seams)."""
        parts = list(self._kept_meshes)
        if self.num_blocks:
            parts.append(self._mesh_from(
                self._vbg.extract_triangle_mesh(self._threshold())))
        parts = [m for m in parts if m.num_triangles]
        if not parts:
            return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                        np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))
        if len(parts) == 1:
            return parts[0]
        offsets = np.cumsum([0] + [m.num_vertices for m in parts[:-1]])
        verts = np.concatenate([m.vertices for m in parts])
        tris = np.concatenate([m.triangles + o for m, o in zip(parts, offsets, strict=True)])
        cols = np.concatenate([m.colors for m in parts])
        normals = (np.concatenate([m.normals for m in parts])
                   if all(m.normals is not None for m in parts) else None)
        # The pieces share the vertices on their seams (same edge, same voxel values): weld.
        _, first, inv = np.unique(verts, axis=0, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        return Mesh(verts[first], inv[tris].astype(np.int32), cols[first],
                    None if normals is None else normals[first])

    # ---------------------------------------------------------------- persistence

    def save(self, path) -> None:
        """Write the map (config, blocks, attributes, rolled-out pieces) to an .npz, atomically."""
        keys, buf = self._keys_np()
        arrays: dict[str, np.ndarray] = {
            "format_version": np.array(_FORMAT_VERSION),
            "config_json": np.array(json.dumps(asdict(self.config))),
            "num_integrated": np.array(self._num_integrated, dtype=np.int64),
            "block_coords": keys,
        }
        for name in self._attrs:
            arrays[f"attr_{name}"] = self._values_np(name, buf)
        if self._kept_points:
            kp = [p for p in self._kept_points]
            arrays["kept_points"] = np.concatenate([p.points for p in kp])
            arrays["kept_point_colors"] = np.concatenate([p.colors for p in kp])
            arrays["kept_point_normals"] = np.concatenate([
                p.normals if p.normals is not None else np.zeros_like(p.points) for p in kp])
        if self._kept_meshes:
            km = [m for m in self._kept_meshes]
            offsets = np.cumsum([0] + [m.num_vertices for m in km[:-1]])
            arrays["kept_vertices"] = np.concatenate([m.vertices for m in km])
            arrays["kept_triangles"] = np.concatenate(
                [m.triangles + o for m, o in zip(km, offsets, strict=True)]).astype(np.int32)
            arrays["kept_vertex_colors"] = np.concatenate([m.colors for m in km])
            arrays["kept_vertex_normals"] = np.concatenate([
                m.normals if m.normals is not None else np.zeros_like(m.vertices) for m in km])

        def write(fh: io.BufferedWriter) -> None:
            np.savez(fh, **arrays)

        _atomic_write_bytes(Path(path), write)

    @classmethod
    def load(cls, path, device: str | None = None) -> TsdfMap:
        """Read a map written by save(); ``device`` overrides the stored config's device."""
        path = Path(path)
        if not path.is_file():
            raise TsmapError(f"{path}: no such TSDF file (expected a tsdf.npz written by tsmap)")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError) as err:
            raise TsmapError(f"{path}: not a readable .npz TSDF file ({err})") from err
        if "config_json" not in data or "block_coords" not in data:
            raise TsmapError(f"{path}: missing config_json/block_coords; expected a tsdf.npz "
                             "written by tsmap")
        stored = json.loads(str(data["config_json"]))
        known = {f.name for f in fields(TsdfConfig)}
        config = TsdfConfig(**{k: v for k, v in stored.items() if k in known})
        if device is not None:
            config.device = device
        keys = np.ascontiguousarray(data["block_coords"], dtype=np.int32).reshape(-1, 3)
        config_for_grid = TsdfConfig(**asdict(config))
        config_for_grid.initial_block_count = max(config.initial_block_count, len(keys))
        tsdf = cls(config_for_grid)
        tsdf.config = config
        missing = [a for a in tsdf._attrs if f"attr_{a}" not in data]
        if missing:
            raise TsmapError(f"{path}: lacks attributes {missing} for weighting="
                             f"{config.weighting!r}")
        if len(keys):
            o3c = tsdf._o3c
            hm = tsdf._vbg.hashmap()
            kt = o3c.Tensor(keys, device=tsdf._device)
            hm.activate(kt)
            buf, _ = hm.find(kt)
            bi = buf.to(o3c.int64).cpu().numpy()
            for name in tsdf._attrs:
                _set_blocks(tsdf._vbg, name, bi, data[f"attr_{name}"])
        tsdf._num_integrated = int(data.get("num_integrated", 0))
        if "kept_points" in data:
            tsdf._kept_points = [PointCloud(data["kept_points"].astype(np.float32),
                                            data["kept_point_colors"].astype(np.uint8),
                                            data["kept_point_normals"].astype(np.float32))]
        if "kept_vertices" in data:
            tsdf._kept_meshes = [Mesh(data["kept_vertices"].astype(np.float32),
                                      data["kept_triangles"].astype(np.int32),
                                      data["kept_vertex_colors"].astype(np.uint8),
                                      data["kept_vertex_normals"].astype(np.float32))]
        return tsdf
