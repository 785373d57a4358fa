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
import itertools
import json
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from tsmap.core import ConfigError, FrameError, StereoCalib, TsmapError
from tsmap.core.geometry import invert
from tsmap.core.io import atomic_write

_WEIGHTINGS = ("uniform", "stereo")
_DEVICES = ("auto", "cpu", "cuda")
_FORMAT_VERSION = 2
# Rolled-out surface gathers in memory up to this many bytes before it is written as one
# part file (a few dozen frames of a street drive; fewer, larger files).
_PART_BYTES = 16 << 20
PARTS_DIRNAME = "map_parts"
# The thinned copy of the rolled-out cloud kept for live views holds at most this many
# points (~15 MiB): every 2**k-th point of the route, k growing as the route does.
_PREVIEW_POINTS = 1_000_000
# Blocks beyond the rolling radius leave the grid in batches, once they are this fraction of
# it: extracting one frame's thin slice costs its whole neighbour ring each time (fusion CPU
# +35 % on the 188x620 street), batches cost about what no rolling costs (measured); the
# grid holds at most this fraction more.
_ROLL_BATCH_FRACTION = 0.125
"""The folder next to tsdf.npz that a streaming map writes its rolled-out surface to."""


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
    """Rolling mode: after each frame, blocks farther than this (m) from the camera are
    extracted into the kept cloud/mesh and dropped from the grid, so the grid's memory stays
    bounded however long the drive. 0: derived from the first frame's calibration as the
    farthest a fused voxel can lie (depth_max along the image corner's ray, plus the
    truncation band and half a block), so nothing in view is ever dropped. None: off (the
    whole map stays in the grid). A fixed radius below that reach drops blocks still in view
    and splits their surface. A place revisited after it rolled out is fused anew, not into
    the old surface."""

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
        if self.rolling_radius_m is not None and not self.rolling_radius_m >= 0:
            raise bad("rolling_radius_m", "a positive number of metres, 0 (derived from the "
                      "calibration) or None (off)")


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

    def __init__(self, config: TsdfConfig | None = None, parts_dir: Path | None = None):
        """``parts_dir``: in rolling mode, stream the rolled-out surface to part files there
        (created on first use) instead of keeping it in memory; export then reads it back
        piece by piece, so memory stays bounded for a drive of any length."""
        self.config = config if config is not None else TsdfConfig()
        self.config.validate()
        self._device = _resolve_device(self.config.device)
        self._attrs = ("tsdf", "weight", "color")
        # Use the device-generic voxel update on CPU too (tests exercise the CUDA code path).
        self._tensor_update = False
        self._vbg = self._new_grid(self.config.initial_block_count)
        self._num_integrated = 0
        # Rolling mode: the surface of the blocks dropped so far, and the seam vertices it
        # shares with blocks still in the grid (see _write_out).
        self._surface = _Surface(None if parts_dir is None else Path(parts_dir))
        self._seam = _Seam()
        self._radius: float | None = None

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
        """Bytes held: the grid's value buffers at their current capacity, the rolled-out
        surface still in memory and the seam table (not the part files on disk)."""
        r3 = self.config.block_resolution ** 3
        channels = sum(3 if a == "color" else 1 for a in self._attrs)
        grid = int(self._vbg.hashmap().capacity()) * (r3 * channels * 4 + 3 * 4)
        return grid + self._surface.memory_bytes + self._seam.memory_bytes

    @property
    def rolling_radius_m(self) -> float | None:
        """The rolling radius in use (None: off, or derived and no frame integrated yet)."""
        return self._radius

    @property
    def parts_dir(self) -> Path | None:
        """Where the rolled-out surface streams to (None: kept in memory)."""
        return self._surface.folder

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
        """Grow the hash map before activating ``extra`` blocks, to twice its capacity or
        more (the CUDA backend cannot rehash in the middle of an insertion).

        On the CPU the blocks move into a new grid instead of Open3D's in-place reserve:
        its rehash costs ~40 us per block of new capacity plus ~100 us per block held (on
        KITTI 1.4 s at 16k, holding the GIL), where a new grid costs ~7 us per block and
        the copy ~15 us per block held (measured 1.9-2.1 s against 0.45-0.58 s for 14k
        blocks into 32k)."""
        hm = self._vbg.hashmap()
        need = int(hm.size()) + int(extra)
        cap = int(hm.capacity())
        if need <= cap:
            return
        capacity = max(need, 2 * cap)
        if not _is_cpu(self._vbg.attribute(self._attrs[0])):
            hm.reserve(capacity)
            return
        self._vbg = self._grid_of(*self._keys_np(), capacity)

    def _grid_of(self, keys: np.ndarray, buf: np.ndarray, capacity: int):
        """A new grid of ``capacity`` blocks holding copies of the blocks ``keys`` (Kx3)
        found at buffer indices ``buf`` of this one."""
        o3c = self._o3c
        grid = self._new_grid(capacity)
        if len(keys):
            kt = o3c.Tensor(np.ascontiguousarray(keys), device=self._device)
            ghm = grid.hashmap()
            ghm.activate(kt)
            moved, _ = ghm.find(kt)
            moved = moved.to(o3c.int64).cpu().numpy()
            for name in self._attrs:
                _set_blocks(grid, name, moved, self._values_np(name, buf))
        return grid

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
            self._roll(T, calib)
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
        self._roll(T, calib)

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

    def _resolve_radius(self, calib: StereoCalib) -> float | None:
        cfg = self.config
        if cfg.rolling_radius_m is None:
            return None
        if cfg.rolling_radius_m > 0:
            return float(cfg.rolling_radius_m)
        # The farthest voxel a frame can update: depth_max along the ray through the outer
        # edge of the image corner farthest from the principal point, plus the truncation
        # band; a block's centre lies within half its diagonal of each of its voxels (one
        # voxel more for rounding).
        du = (max(calib.cx, calib.width - 1 - calib.cx) + 0.5) / calib.fx
        dv = (max(calib.cy, calib.height - 1 - calib.cy) + 0.5) / calib.fy
        reach = cfg.depth_max * math.sqrt(1.0 + du * du + dv * dv)
        block = cfg.block_resolution * cfg.voxel_size
        return (reach + cfg.trunc_voxels * cfg.voxel_size + 0.5 * math.sqrt(3.0) * block
                + cfg.voxel_size)

    def _roll(self, world_from_cam: np.ndarray, calib: StereoCalib) -> None:
        if self._radius is None:
            self._radius = self._resolve_radius(calib)
        radius = self._radius
        if radius is None or self.num_blocks == 0:
            return
        keys, buf = self._keys_np()
        size = self.config.block_resolution * self.config.voxel_size
        centres = (keys.astype(np.float64) + 0.5) * size
        far = np.linalg.norm(centres - world_from_cam[:3, 3], axis=1) > radius
        if far.any() and far.sum() >= _ROLL_BATCH_FRACTION * len(keys):
            self._write_out(keys, buf, far)

    def _write_out(self, keys: np.ndarray, buf: np.ndarray, drop: np.ndarray) -> None:
        """Extract the surface that involves the dropped blocks' voxels, keep it, and free
        those blocks.

        The extraction runs on a scratch grid of the dropped blocks plus their allocated
        neighbours, so cubes and edges straddling into a neighbour are complete; an element
        is kept when one of its voxels lies in a dropped block. Elements whose voxels are
        all in remaining blocks come out later, so nothing is lost or repeated.

        Mesh vertices get global numbers as they are kept: a vertex on an edge with a voxel
        still in the grid is remembered in the seam table, and a later piece that produces
        the same vertex (same edge, same voxel values) uses its number, which welds the
        seam without ever holding the whole mesh. Seam entries are retired once both voxels
        of their edge have left the grid.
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
        scratch = self._grid_of(keys[sel], buf[sel], int(sel.sum()))

        def in_drop(vox: np.ndarray) -> np.ndarray:
            pk = _pack(np.floor_divide(vox, r))
            pos = np.clip(np.searchsorted(drop_set, pk), 0, drop_set.size - 1)
            return drop_set[pos] == pk

        vs = self.config.voxel_size
        thr = self._threshold()
        cloud = self._cloud_from(scratch.extract_point_cloud(thr))
        kept_cloud = _empty_cloud()
        if len(cloud):
            lo, hi = _edge_voxels(cloud.points, vs)
            keep = in_drop(lo) | in_drop(hi)
            if keep.any():
                kept_cloud = PointCloud(cloud.points[keep], cloud.colors[keep],
                                        None if cloud.normals is None else cloud.normals[keep])
        mesh = self._mesh_from(scratch.extract_triangle_mesh(thr))
        kept_mesh = _empty_mesh()
        if mesh.num_triangles:
            cen = mesh.vertices[mesh.triangles].astype(np.float64).mean(axis=1) / vs
            v0 = np.floor(cen).astype(np.int64)
            keep = np.zeros(len(v0), bool)
            for c in np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"),
                              -1).reshape(-1, 3):
                keep |= in_drop(v0 + c)
            if keep.any():
                used, inv = np.unique(mesh.triangles[keep].reshape(-1), return_inverse=True)
                verts = mesh.vertices[used]
                ids, new = self._seam.weld(verts, self._surface.n_vertices)
                lo, hi = _edge_voxels(verts, vs)
                seam = new & ~(in_drop(lo) & in_drop(hi))
                self._seam.add(verts[seam], ids[seam], _pack(np.floor_divide(lo[seam], r)),
                               _pack(np.floor_divide(hi[seam], r)))
                kept_mesh = Mesh(verts[new], ids[inv.reshape(-1, 3)], mesh.colors[used][new],
                                 None if mesh.normals is None else mesh.normals[used][new])
        self._surface.add(kept_cloud, kept_mesh)
        # Zero the freed buffers: the hash map hands them out again without clearing them.
        dbuf = buf[drop]
        for name in self._attrs:
            _set_blocks(self._vbg, name, dbuf, 0.0)
        self._vbg.hashmap().erase(o3c.Tensor(np.ascontiguousarray(drop_keys),
                                             device=self._device))
        self._seam.retire(np.sort(packed[~drop]))

    # ---------------------------------------------------------------- extraction

    @staticmethod
    def _cloud_from(pcd) -> PointCloud:
        pt = pcd.point
        if "positions" not in pt or pt["positions"].shape[0] == 0:
            return _empty_cloud()
        pts = pt["positions"].cpu().numpy().astype(np.float32)
        cols = _to_uint8(pt["colors"].cpu().numpy()) if "colors" in pt else np.zeros(
            (len(pts), 3), np.uint8)
        nrm = pt["normals"].cpu().numpy().astype(np.float32) if "normals" in pt else None
        return PointCloud(pts, cols, nrm)

    @staticmethod
    def _mesh_from(tm) -> Mesh:
        vx = tm.vertex
        if "positions" not in vx or vx["positions"].shape[0] == 0:
            return _empty_mesh()
        verts = vx["positions"].cpu().numpy().astype(np.float32)
        tris = tm.triangle["indices"].cpu().numpy().astype(np.int32)
        cols = _to_uint8(vx["colors"].cpu().numpy()) if "colors" in vx else np.zeros(
            (len(verts), 3), np.uint8)
        nrm = vx["normals"].cpu().numpy().astype(np.float32) if "normals" in vx else None
        return Mesh(verts, tris, cols, nrm)

    def _live_cloud(self) -> PointCloud:
        if not self.num_blocks:
            return _empty_cloud()
        return self._cloud_from(self._vbg.extract_point_cloud(self._threshold()))

    def _live_mesh(self) -> Mesh:
        """The grid's mesh, its vertices numbered after the rolled-out ones (seams welded)."""
        if not self.num_blocks:
            return _empty_mesh()
        mesh = self._mesh_from(self._vbg.extract_triangle_mesh(self._threshold()))
        if not mesh.num_triangles:
            return _empty_mesh()
        ids, new = self._seam.weld(mesh.vertices, self._surface.n_vertices)
        return Mesh(mesh.vertices[new], ids[mesh.triangles], mesh.colors[new],
                    None if mesh.normals is None else mesh.normals[new])

    def extract_point_cloud(self) -> PointCloud:
        """Surface points (zero crossings) of every voxel with weight >= min_weight, including
        the parts already rolled out of the grid (read back from disk when streamed)."""
        return _concat_clouds([*self._surface.clouds(), self._live_cloud()])

    def extract_preview_cloud(self) -> PointCloud:
        """The grid's cloud plus an evenly thinned copy of the rolled-out one (at most
        _PREVIEW_POINTS points, held in memory): the whole route for a live view at a cost
        that does not grow with it. Equal to extract_point_cloud until the route outgrows
        the preview."""
        return _concat_clouds([self._surface.preview(), self._live_cloud()])

    def extract_mesh(self) -> Mesh:
        """Marching-cubes mesh of the map (rolled-out parts included, welded at the seams)."""
        pieces = [*self._surface.meshes(), self._live_mesh()]
        pieces = [m for m in pieces if m.num_vertices or m.num_triangles]
        if not pieces:
            return _empty_mesh()
        if len(pieces) == 1:
            return Mesh(pieces[0].vertices, pieces[0].triangles.astype(np.int32),
                        pieces[0].colors, pieces[0].normals)
        normals = (np.concatenate([m.normals for m in pieces])
                   if all(m.normals is not None for m in pieces) else None)
        # Triangles already hold global vertex numbers: the pieces' vertices in order.
        return Mesh(np.concatenate([m.vertices for m in pieces]),
                    np.concatenate([m.triangles for m in pieces]).astype(np.int32),
                    np.concatenate([m.colors for m in pieces]), normals)

    def _mesh_pieces(self, live: Mesh, vertices: bool = True):
        """The rolled-out mesh parts, one in memory at a time, then the grid's."""
        return itertools.chain(self._surface.meshes(vertices=vertices), (live,))

    def write_map(self, cloud_path, mesh_path, min_component_triangles: int = 0) -> dict:
        """Write cloud.ply and mesh.ply, the whole route, streaming the rolled-out parts one
        at a time. With ``min_component_triangles`` > 1 the mesh's pieces of fewer triangles
        go, and the cloud points outside the voxels of the kept vertices with them; only the
        triangle indices of the whole map (and a mask per vertex and point) are held at once.
        Returns the written sizes and what was removed."""
        from .cleanup import on_kept_voxels, small_components, voxel_keys
        from .export import write_ply_stream

        live = self._live_mesh()
        nv = self._surface.n_vertices + live.num_vertices
        nt = self._surface.n_triangles + live.num_triangles
        clean = min_component_triangles > 1
        if clean:
            tris = np.concatenate([m.triangles.astype(np.int32 if nv < 2 ** 31 else np.int64)
                                   for m in self._mesh_pieces(live, vertices=False)])
            keep_tri, keep_vert, removed = small_components(tris, nv, min_component_triangles)
            del tris
            new_id = np.cumsum(keep_vert) - 1
        else:
            keep_tri, keep_vert, removed = np.ones(nt, bool), np.ones(nv, bool), 0
        vs = float(self.config.voxel_size)
        kept_keys = []

        def vertices():
            start = 0
            for m in self._mesh_pieces(live):
                k = keep_vert[start:start + m.num_vertices]
                start += m.num_vertices
                if clean:
                    kept_keys.append(np.unique(voxel_keys(m.vertices[k], vs)))
                yield (m.vertices[k], m.colors[k], None if m.normals is None else m.normals[k])

        def faces():
            start = 0
            for m in self._mesh_pieces(live, vertices=False):
                k = keep_tri[start:start + m.num_triangles]
                start += m.num_triangles
                yield new_id[m.triangles[k]] if clean else m.triangles

        normals = self._surface.vertex_normals and (not live.num_vertices
                                                    or live.normals is not None)
        n_vert, n_tri = int(keep_vert.sum()), int(keep_tri.sum())
        write_ply_stream(mesh_path, n_vert, vertices, normals=normals, n_faces=n_tri,
                         faces=faces)

        live_cloud = self._live_cloud()

        def clouds():
            return itertools.chain(self._surface.clouds(), (live_cloud,))

        if clean:
            keys = np.unique(np.concatenate(kept_keys)) if kept_keys else np.zeros(0, np.int64)
            del kept_keys
            # The PLY header states the number of points: the masks first, kept for the write.
            masks = [on_kept_voxels(c.points, keys, vs) for c in clouds()]
            n_points = int(sum(int(m.sum()) for m in masks))
        total_points = self._surface.n_points + len(live_cloud)
        if not clean:
            n_points = total_points

        def points():
            for i, c in enumerate(clouds()):
                if not clean:
                    yield c.points, c.colors, c.normals
                    continue
                k = masks[i]
                yield c.points[k], c.colors[k], None if c.normals is None else c.normals[k]

        cnormals = self._surface.point_normals and (not len(live_cloud)
                                                    or live_cloud.normals is not None)
        write_ply_stream(cloud_path, n_points, points, normals=cnormals)
        return {"cloud_points": n_points, "mesh_vertices": n_vert, "mesh_triangles": n_tri,
                "min_component_triangles": int(min_component_triangles),
                "components_removed": removed,
                "triangles_removed": int(nt - n_tri),
                "points_removed": int(total_points - n_points)}

    # ---------------------------------------------------------------- persistence

    def save(self, path) -> None:
        """Write the map (config, blocks, attributes, rolled-out surface) to an .npz,
        atomically. A streaming map first writes its pending surface as a part file; the
        .npz records how many parts belong to this state."""
        path = Path(path)
        self._surface.flush()
        keys, buf = self._keys_np()
        arrays: dict[str, np.ndarray] = {
            "format_version": np.array(_FORMAT_VERSION),
            "config_json": np.array(json.dumps(asdict(self.config))),
            "num_integrated": np.array(self._num_integrated, dtype=np.int64),
            "block_coords": keys,
            "rolling_radius": np.array(np.nan if self._radius is None else self._radius),
        }
        for name in self._attrs:
            arrays[f"attr_{name}"] = self._values_np(name, buf)
        arrays.update(self._seam.arrays())
        folder = self._surface.folder
        if folder is not None:
            arrays["surface_dir"] = np.array(os.path.relpath(folder, path.parent))
        arrays.update(self._surface.arrays())

        def write(fh: io.BufferedWriter) -> None:
            np.savez(fh, **arrays)

        _atomic_write_bytes(path, write)

    @classmethod
    def load(cls, path, device: str | None = None, parts_dir: Path | None = None) -> TsdfMap:
        """Read a map written by save(); ``device`` overrides the stored config's device.

        A streaming map keeps streaming to its stored part folder (relative to ``path``);
        ``parts_dir`` makes a map saved without one stream from now on.
        """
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
        version = int(data.get("format_version", 1))
        if version > _FORMAT_VERSION:
            raise TsmapError(f"{path}: TSDF format {version} is newer than this tsmap reads "
                             f"({_FORMAT_VERSION})")
        stored = json.loads(str(data["config_json"]))
        known = {f.name for f in fields(TsdfConfig)}
        config = TsdfConfig(**{k: v for k, v in stored.items() if k in known})
        if device is not None:
            config.device = device
        keys = np.ascontiguousarray(data["block_coords"], dtype=np.int32).reshape(-1, 3)
        config_for_grid = TsdfConfig(**asdict(config))
        config_for_grid.initial_block_count = max(config.initial_block_count, len(keys))
        folder = (path.parent / str(data["surface_dir"]) if "surface_dir" in data
                  else parts_dir)
        tsdf = cls(config_for_grid, parts_dir=folder)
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
        radius = float(data.get("rolling_radius", np.nan))
        tsdf._radius = None if not math.isfinite(radius) else radius
        if version >= 2:
            tsdf._surface.load_arrays(data)
            tsdf._seam.load_arrays(data)
        else:
            tsdf._surface.load_version1(data)
        return tsdf


# ------------------------------------------------------------------ rolled-out surface


def _empty_cloud() -> PointCloud:
    return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                      np.zeros((0, 3), np.float32))


def _empty_mesh() -> Mesh:
    return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64),
                np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))


def _concat_clouds(parts: list[PointCloud]) -> PointCloud:
    parts = [p for p in parts if len(p)]
    if not parts:
        return _empty_cloud()
    normals = (np.concatenate([p.normals for p in parts])
               if all(p.normals is not None for p in parts) else None)
    return PointCloud(np.concatenate([p.points for p in parts]),
                      np.concatenate([p.colors for p in parts]), normals)


def _edge_voxels(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The two voxels of the grid edge each surface point lies on (equal on a grid point)."""
    q = points.astype(np.float64) / voxel_size
    rq = np.rint(q)
    on_grid = np.abs(q - rq) < 1e-3
    lo = np.where(on_grid, rq, np.floor(q)).astype(np.int64)
    hi = np.where(on_grid, rq, np.floor(q) + 1).astype(np.int64)
    return lo, hi


def _in_sorted(values: np.ndarray, sorted_set: np.ndarray) -> np.ndarray:
    if sorted_set.size == 0:
        return np.zeros(len(values), bool)
    pos = np.clip(np.searchsorted(sorted_set, values), 0, sorted_set.size - 1)
    return sorted_set[pos] == values


class _Seam:
    """Rolled-out mesh vertices on edges with a voxel still in the grid, by exact position."""

    def __init__(self) -> None:
        self.xyz = np.zeros((0, 3), np.float32)
        self.ids = np.zeros(0, np.int64)
        self.blocks = np.zeros((0, 2), np.int64)
        """Packed keys of the blocks of each edge's two voxels."""

    @property
    def memory_bytes(self) -> int:
        return self.xyz.nbytes + self.ids.nbytes + self.blocks.nbytes

    def weld(self, verts: np.ndarray, next_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(global number of each vertex, mask of the new ones): a vertex at a seam entry's
        exact position takes its number, the others are numbered from ``next_id`` on."""
        v = np.ascontiguousarray(verts, dtype=np.float32)
        n, k = len(v), len(self.ids)
        ids = np.empty(n, np.int64)
        new = np.ones(n, bool)
        if k and n:
            # Exact float bits as one 12-byte key; seam entries first, so a group whose first
            # member has an index below k contains a seam vertex.
            both = np.concatenate([self.xyz, v]).view(np.dtype((np.void, 12))).ravel()
            _, first, inv = np.unique(both, return_index=True, return_inverse=True)
            grp = inv.reshape(-1)[k:]
            hit = first[grp] < k
            ids[hit] = self.ids[first[grp[hit]]]
            new = ~hit
        ids[new] = next_id + np.arange(int(new.sum()), dtype=np.int64)
        return ids, new

    def add(self, xyz: np.ndarray, ids: np.ndarray, block_a: np.ndarray,
            block_b: np.ndarray) -> None:
        if len(ids):
            self.xyz = np.concatenate([self.xyz, np.asarray(xyz, np.float32)])
            self.ids = np.concatenate([self.ids, ids])
            self.blocks = np.concatenate([self.blocks, np.stack([block_a, block_b], 1)])

    def retire(self, live_sorted: np.ndarray) -> None:
        """Forget the entries no later piece can meet: both edge voxels have left the grid."""
        if not len(self.ids):
            return
        keep = (_in_sorted(self.blocks[:, 0], live_sorted)
                | _in_sorted(self.blocks[:, 1], live_sorted))
        self.xyz, self.ids, self.blocks = self.xyz[keep], self.ids[keep], self.blocks[keep]

    def arrays(self) -> dict[str, np.ndarray]:
        return {"seam_xyz": self.xyz, "seam_ids": self.ids, "seam_blocks": self.blocks}

    def load_arrays(self, data: dict) -> None:
        if "seam_ids" in data:
            self.xyz = data["seam_xyz"].astype(np.float32).reshape(-1, 3)
            self.ids = data["seam_ids"].astype(np.int64)
            self.blocks = data["seam_blocks"].astype(np.int64).reshape(-1, 2)


class _Surface:
    """The surface rolled out of the grid, in drop order: cloud pieces, and mesh pieces whose
    vertices are the next global vertex numbers and whose triangles hold global numbers.

    Kept in memory, or, with a ``folder``, written there as part files of ~_PART_BYTES each
    (``part_NNNNNN.npz``), so only the current part is in memory.
    """

    def __init__(self, folder: Path | None):
        self.folder = folder
        self.parts = 0
        """Part files that belong to the map (later-numbered files are stale leftovers)."""
        self.n_points = 0
        self.n_vertices = 0
        self.n_triangles = 0
        self.point_normals = True
        self.vertex_normals = True
        self._clouds: list[PointCloud] = []
        self._meshes: list[Mesh] = []
        self._bytes = 0
        self._cleaned = False
        # Every _preview_stride-th rolled-out point, counted along the route; None after a
        # load until first asked for (then rebuilt from the parts once).
        self._preview: list[PointCloud] | None = []
        self._preview_stride = 1
        self._preview_seen = 0

    @property
    def memory_bytes(self) -> int:
        return self._bytes + sum(c.points.nbytes + c.colors.nbytes
                                 for c in self._preview or [])

    def _extend_preview(self, cloud: PointCloud) -> None:
        idx = np.arange(self._preview_seen, self._preview_seen + len(cloud))
        self._preview_seen += len(cloud)
        keep = idx % self._preview_stride == 0
        self._preview.append(PointCloud(cloud.points[keep], cloud.colors[keep]))
        if sum(len(c) for c in self._preview) > _PREVIEW_POINTS:
            # Double the stride: keep the points whose route count is a multiple of it.
            stride = self._preview_stride * 2
            merged = _concat_clouds(self._preview)
            counts = np.arange(len(merged)) * self._preview_stride  # one per kept count
            sel = counts % stride == 0
            self._preview = [PointCloud(merged.points[sel], merged.colors[sel])]
            self._preview_stride = stride

    def preview(self) -> PointCloud:
        if self._preview is None:
            self._preview, self._preview_stride, self._preview_seen = [], 1, 0
            for c in self.clouds():
                self._extend_preview(c)
        return _concat_clouds(self._preview)

    def _part(self, i: int) -> Path:
        return self.folder / f"part_{i:06d}.npz"

    def add(self, cloud: PointCloud, mesh: Mesh) -> None:
        if len(cloud):
            self._clouds.append(cloud)
            if self._preview is not None:
                self._extend_preview(cloud)
            self.n_points += len(cloud)
            self.point_normals &= cloud.normals is not None
            self._bytes += cloud.points.nbytes * 2 + cloud.colors.nbytes
        if mesh.num_vertices or mesh.num_triangles:
            self._meshes.append(mesh)
            self.n_vertices += mesh.num_vertices
            self.n_triangles += mesh.num_triangles
            self.vertex_normals &= mesh.normals is not None
            self._bytes += (mesh.vertices.nbytes * 2 + mesh.colors.nbytes
                            + mesh.triangles.nbytes)
        if self.folder is not None and self._bytes >= _PART_BYTES:
            self.flush()

    def _pending_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        if self._clouds:
            c = _concat_clouds(self._clouds)
            out.update(kept_points=c.points, kept_point_colors=c.colors)
            if c.normals is not None:
                out["kept_point_normals"] = c.normals
        if self._meshes:
            m = self._meshes
            out.update(kept_vertices=np.concatenate([x.vertices for x in m]),
                       kept_vertex_colors=np.concatenate([x.colors for x in m]),
                       kept_triangles=np.concatenate([x.triangles for x in m]).astype(np.int64))
            if all(x.normals is not None for x in m):
                out["kept_vertex_normals"] = np.concatenate([x.normals for x in m])
        return out

    def flush(self) -> None:
        """Write the pending pieces as the next part file (streaming maps only)."""
        if self.folder is None or not (self._clouds or self._meshes):
            return
        from .export import write_npz

        self.folder.mkdir(parents=True, exist_ok=True)
        if not self._cleaned:
            # Parts numbered from here on belong to an older state of this folder (a run
            # overwritten, or the part of a crash after the last save): never mix them in.
            for f in self.folder.glob("part_*.npz"):
                stem = f.stem[len("part_"):]
                if stem.isdigit() and int(stem) >= self.parts:
                    f.unlink()
            self._cleaned = True
        write_npz(self._part(self.parts), self._pending_arrays())
        self.parts += 1
        self._clouds, self._meshes, self._bytes = [], [], 0

    def _load_part(self, i: int, names: tuple[str, ...]) -> dict[str, np.ndarray]:
        path = self._part(i)
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in names if k in z.files}
        except (OSError, ValueError) as err:
            raise TsmapError(f"{path}: part {i} of the rolled-out map is missing or "
                             f"unreadable ({err}); the map's tsdf.npz expects "
                             f"{self.parts} parts") from err

    def clouds(self):
        """Cloud pieces in order, one part file in memory at a time."""
        names = ("kept_points", "kept_point_colors", "kept_point_normals")
        for i in range(self.parts):
            a = self._load_part(i, names)
            if "kept_points" in a:
                yield PointCloud(a["kept_points"], a["kept_point_colors"],
                                 a.get("kept_point_normals"))
        yield from self._clouds

    def meshes(self, vertices: bool = True):
        """Mesh pieces in order (``vertices=False``: triangles only, for a faces pass)."""
        names = (("kept_vertices", "kept_vertex_colors", "kept_vertex_normals")
                 if vertices else ()) + ("kept_triangles",)
        for i in range(self.parts):
            a = self._load_part(i, names)
            if not a:
                continue
            v = a.get("kept_vertices", np.zeros((0, 3), np.float32))
            yield Mesh(v, a.get("kept_triangles", np.zeros((0, 3), np.int64)),
                       a.get("kept_vertex_colors", np.zeros((len(v), 3), np.uint8)),
                       a.get("kept_vertex_normals"))
        yield from self._meshes

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"surface_counts": np.array([self.parts, self.n_points, self.n_vertices,
                                           self.n_triangles], np.int64),
               "surface_normals": np.array([self.point_normals, self.vertex_normals])}
        out.update(self._pending_arrays())
        return out

    def load_arrays(self, data: dict) -> None:
        self._preview = None  # rebuilt from the parts when first asked for
        if "surface_counts" in data:
            self.parts, self.n_points, self.n_vertices, self.n_triangles = (
                int(v) for v in data["surface_counts"])
            self.point_normals, self.vertex_normals = (bool(v) for v in data["surface_normals"])
        if self.parts and self.folder is None:
            raise TsmapError(f"map with {self.parts} rolled-out parts but no part folder")
        if "kept_points" in data:
            self._clouds = [PointCloud(data["kept_points"].astype(np.float32),
                                       data["kept_point_colors"].astype(np.uint8),
                                       data.get("kept_point_normals"))]
        if "kept_vertices" in data:
            self._meshes = [Mesh(data["kept_vertices"].astype(np.float32),
                                 data["kept_triangles"].astype(np.int64),
                                 data["kept_vertex_colors"].astype(np.uint8),
                                 data.get("kept_vertex_normals"))]
        self._bytes = sum(c.points.nbytes * 2 + c.colors.nbytes for c in self._clouds) + sum(
            m.vertices.nbytes * 2 + m.colors.nbytes + m.triangles.nbytes for m in self._meshes)

    def load_version1(self, data: dict) -> None:
        """Format 1 kept its pieces unwelded (welded at extraction): weld them once here."""
        if "kept_points" in data:
            c = PointCloud(data["kept_points"].astype(np.float32),
                           data["kept_point_colors"].astype(np.uint8),
                           data["kept_point_normals"].astype(np.float32))
            self.add(c, _empty_mesh())
        if "kept_vertices" in data:
            verts = data["kept_vertices"].astype(np.float32)
            _, first, inv = np.unique(verts, axis=0, return_index=True, return_inverse=True)
            tris = inv.reshape(-1)[data["kept_triangles"].astype(np.int64)]
            self.add(_empty_cloud(), Mesh(verts[first], tris,
                                          data["kept_vertex_colors"][first].astype(np.uint8),
                                          data["kept_vertex_normals"][first].astype(np.float32)))
