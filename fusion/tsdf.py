"""TSDF fusion on Open3D's tensor VoxelBlockGrid: integrate depth, extract cloud and mesh, save.

A TsdfMap holds the grid (grid.py), the weighted integrator it feeds (integrator.py) and,
in rolling mode, the surface it has rolled out of the grid (rolling.py); tsdf.npz and its
part files are read and written by persist.py. With a frame store (framestore.py) it keeps
each integration's inputs and can fuse itself again at corrected poses (reintegrate).
Open3D is imported inside the functions that need it, so importing this module stays cheap.
"""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np
from tsmap.core import ConfigError, FrameError, StereoCalib, TsmapError
from tsmap.core.config import check_literals
from tsmap.core.device import DeviceName
from tsmap.core.geometry import invert

from . import persist
from .export import write_map_ply
from .framestore import FRAMES_DIRNAME, ColorCodec, FrameStore
from .grid import ATTRS, BlockGrid, o3d, open3d_device
from .integrator import integrate_weighted
from .persist import PARTS_DIRNAME
from .rolling import RolledSurface
from .types import Mesh, PointCloud, concat_clouds, concat_meshes, empty_cloud, empty_mesh

__all__ = ["FRAMES_DIRNAME", "PARTS_DIRNAME", "Mesh", "PointCloud", "TsdfConfig", "TsdfMap"]

# A rebuilt streaming map writes its parts to a new folder beside the old one, named
# ``<parts folder>.r<N>``; tsdf.npz names the folder its state lives in.
_GENERATION = re.compile(r"(?P<base>.+)\.r(?P<gen>\d+)")


@dataclass
class TsdfConfig:
    """Configuration of a TsdfMap."""

    # --- user settings
    voxel_size: float = 0.1
    """Voxel edge length in metres (0.1 suits street scenes at KITTI resolution)."""
    depth_max: float = 30.0
    """Depths beyond this many metres are ignored (stereo depth error grows with depth^2)."""
    rolling_radius_m: float | None = None
    """Rolling mode: after each frame, blocks farther than this (m) from the camera are
    extracted into the kept cloud/mesh and dropped from the grid, so the grid's memory stays
    bounded however long the drive. 0: derived from the first frame's calibration as the
    farthest a fused voxel can lie (depth_max along the image corner's ray, plus the
    truncation band and half a block), so nothing in view is ever dropped. None: off (the
    whole map stays in the grid). A fixed radius below that reach drops blocks still in view
    and splits their surface. A place revisited after it rolled out is fused anew, not into
    the old surface."""
    min_component_triangles: int = 50
    """At export, mesh components of fewer triangles than this (and the cloud points on
    them) are dropped as floaters; 0 keeps everything."""

    # --- advanced
    trunc_voxels: float = 6.0
    """Truncation distance in voxels: the signed distance is clipped at trunc_voxels*voxel_size.
    Projective distances shrink on surfaces seen at grazing angles (the road), so a narrow band
    misses the voxels just below them: 4 voxels leave holes in the road ahead
    (docs/experiments/map-accuracy.md)."""
    depth_min: float = 0.3
    """Depths below this many metres are ignored."""
    block_resolution: int = 8
    """Voxels per block edge (4, 8, 16 or 32; 8 or 16 suit); blocks are the unit of
    allocation and of rolling."""
    initial_block_count: int = 4096
    """Blocks allocated up front; the hash map grows (doubling) whenever a frame needs more."""
    device: DeviceName = "auto"
    """"auto" (CUDA:0 when Open3D sees a CUDA device, else CPU), "cpu" or "cuda"."""
    weighting: Literal["uniform", "stereo"] = "stereo"
    """"stereo" (each observation weighs ~1/sigma_z^2 with sigma_z = z^2*sigma_d/(fx*b), times
    the depth's per-pixel confidence; the weighted running average and the extraction
    threshold ``stereo_min_weight`` both use it) or "uniform" (every observation weighs 1;
    Open3D's built-in integrator). Stereo weighting makes far more of the map on real KITTI
    right to 0.2 m (docs/experiments/map-accuracy.md, "What fusion does for the map")."""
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

    def __post_init__(self) -> None:
        check_literals(self)
        checks = (
            ("voxel_size", self.voxel_size > 0, "a positive number of metres"),
            ("trunc_voxels", self.trunc_voxels >= 1, "at least 1"),
            ("depth_max", 0 <= self.depth_min < self.depth_max,
             f"greater than depth_min={self.depth_min}"),
            ("block_resolution", self.block_resolution in (4, 8, 16, 32), "4, 8, 16 or 32"),
            ("initial_block_count", self.initial_block_count >= 1, "at least 1"),
            ("sigma_disparity_px", self.sigma_disparity_px > 0, "a positive number of pixels"),
            ("stereo_full_weight_sigma_voxels", self.stereo_full_weight_sigma_voxels > 0,
             "a positive number"),
            ("stereo_weight_min", 0 < self.stereo_weight_min <= 1, "in (0, 1]"),
            ("min_weight", self.min_weight >= 0, "zero or positive"),
            ("stereo_min_weight", self.stereo_min_weight >= 0, "zero or positive"),
            ("min_component_triangles", self.min_component_triangles >= 0,
             "zero or a positive number of triangles"),
            ("rolling_radius_m", self.rolling_radius_m is None or self.rolling_radius_m >= 0,
             "a positive number of metres, 0 (derived from the calibration) or None (off)"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ConfigError.field(name, getattr(self, name), expected)


class TsdfMap:
    """A truncated signed distance map fused from depth images and camera poses."""

    def __init__(self, config: TsdfConfig | None = None, parts_dir: Path | None = None,
                 frames_dir: Path | None = None, frames_color: ColorCodec = "jpeg"):
        """``parts_dir``: in rolling mode, stream the rolled-out surface to part files there
        (created on first use) instead of keeping it in memory; export then reads it back
        piece by piece, so memory stays bounded for a drive of any length.

        ``frames_dir``: keep each integration's inputs there (framestore.py; colour as
        ``frames_color``), so that reintegrate() can fuse the map again at new poses; every
        integrate() then names its frame index. The map itself is the same with or without."""
        self.config = config if config is not None else TsdfConfig()
        cfg = self.config
        self._grid = BlockGrid(cfg.voxel_size, cfg.block_resolution, cfg.initial_block_count,
                               open3d_device(cfg.device))
        # Use the device-generic voxel update on CPU too (tests exercise the CUDA code path).
        self._tensor_update = False
        self._num_integrated = 0
        # Rolling mode: the surface of the blocks dropped so far (and the seam it shares
        # with blocks still in the grid).
        self._surface = RolledSurface(None if parts_dir is None else Path(parts_dir))
        self._radius: float | None = None
        self._frames = None if frames_dir is None else FrameStore(Path(frames_dir),
                                                                  frames_color)
        # The part folder the last save() or load() named in a tsdf.npz: a rebuild keeps it
        # until the next save names the new one.
        self._saved_parts_dir: Path | None = None

    # ---------------------------------------------------------------- properties

    @property
    def device(self) -> str:
        """The Open3D device the grid lives on ("CPU:0" or "CUDA:0")."""
        return str(self._grid.device)

    @property
    def num_blocks(self) -> int:
        """Voxel blocks currently allocated in the grid (not counting rolled-out ones)."""
        return self._grid.num_blocks

    @property
    def num_integrated(self) -> int:
        """Frames integrated so far."""
        return self._num_integrated

    @property
    def memory_bytes(self) -> int:
        """Bytes held: the grid's value buffers at their current capacity, the rolled-out
        surface still in memory and the seam table (not the part files on disk)."""
        return self._grid.memory_bytes + self._surface.memory_bytes

    @property
    def rolling_radius_m(self) -> float | None:
        """The rolling radius in use (None: off, or derived and no frame integrated yet)."""
        return self._radius

    @property
    def parts_dir(self) -> Path | None:
        """Where the rolled-out surface streams to (None: kept in memory)."""
        return self._surface.folder

    @property
    def frames(self) -> FrameStore | None:
        """The store of the integrations' inputs (None: the map keeps none)."""
        return self._frames

    # ---------------------------------------------------------------- integration

    def integrate(self, depth_m: np.ndarray, color: np.ndarray, calib: StereoCalib,
                  world_from_cam: np.ndarray, weight: np.ndarray | None = None,
                  frame_index: int | None = None) -> None:
        """Fuse one depth image seen from ``world_from_cam``.

        depth_m: HxW metres, 0 (or non-finite) where invalid; apply any validity mask first.
        color: HxWx3 uint8 RGB of the same size. weight: optional HxW per-pixel confidence
        (>= 0, 0 = skip) that scales the observation's weight. frame_index: the frame's
        index, required when the map keeps its frames (the key of its stored inputs).
        """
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
        if self._frames is not None:
            if frame_index is None:
                raise FrameError(f"integrate: the map keeps its frames in {self._frames.folder}"
                                 "; expected the frame's frame_index")
            self._frames.write(frame_index, depth, color, calib, T, weight, cfg.depth_min,
                               cfg.depth_max)
        self._fuse(depth, ok, color, calib, T, weight)
        if self._frames is not None:
            self._frames.commit()

    def _fuse(self, depth: np.ndarray, ok: np.ndarray, color: np.ndarray, calib: StereoCalib,
              T: np.ndarray, weight: np.ndarray | None) -> None:
        """integrate() past its checks: ``depth`` is 0 outside ``ok``."""
        o3 = o3d()
        o3c = o3.core
        cfg = self.config
        H, W = depth.shape
        # Open3D's "extrinsic" is cam_from_world; this is the one place it is formed.
        cam_from_world = invert(T)
        K = o3c.Tensor(calib.K, o3c.float64)
        E = o3c.Tensor(cam_from_world, o3c.float64)
        dimg = o3.t.geometry.Image(o3c.Tensor(depth, device=self._grid.device))
        self._num_integrated += 1
        if not ok.any():
            self._roll(T, calib)
            return
        vbg = self._grid.vbg
        blocks = vbg.compute_unique_block_coordinates(
            dimg, K, E, 1.0, float(cfg.depth_max), float(cfg.trunc_voxels))
        self._grid.reserve(int(blocks.shape[0]))
        vbg = self._grid.vbg  # a CPU grid moves into a new one as it grows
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
            cimg = o3.t.geometry.Image(o3c.Tensor(rgb, device=self._grid.device))
            vbg.integrate(blocks, dimg, cimg, o3c.Tensor(Kd, o3c.float64),
                          o3c.Tensor(Kc, o3c.float64), E, 1.0, float(cfg.depth_max),
                          float(cfg.trunc_voxels))
        else:
            w_px = np.ones((H, W), np.float32) if weight is None else weight
            stereo = self._observation_weight(depth, calib)
            if stereo is not None:
                w_px = w_px * stereo
            integrate_weighted(self._grid, blocks, depth, color, calib, cam_from_world, w_px,
                               cfg.trunc_voxels * cfg.voxel_size, self._tensor_update)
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
        if self._radius is not None:
            self._surface.roll(self._grid, world_from_cam[:3, 3], self._radius,
                               self._threshold())

    # ---------------------------------------------------------------- re-integration

    def frame_poses(self) -> dict[int, np.ndarray]:
        """The pose each kept frame is fused at, by frame index (empty: no frame store)."""
        store = self._frames
        return {} if store is None else {i: store.pose(i) for i in store.order}

    @classmethod
    def from_frames(cls, path, poses: dict[int, np.ndarray],
                    parts_dir: Path | None = None) -> TsdfMap:
        """A new map fused from the frame store of the map saved at ``path`` (its settings,
        its frames in their order), each frame at its pose in ``poses`` (the others at the
        pose they were fused at); the saved map itself is not touched. ``parts_dir``: where
        a rolling map streams its parts."""
        stored = persist.read_map(path, ATTRS)
        if stored.frames_dir is None:
            raise TsmapError(f"{path}: the map keeps no frames (expected a map saved with "
                             "frames_dir)")
        known = {f.name for f in fields(TsdfConfig)}
        config = TsdfConfig(**{k: v for k, v in stored.config.items() if k in known})
        store = FrameStore.from_arrays(stored.frames_dir, stored.frames)
        fresh = cls(config, parts_dir=parts_dir)
        for index in store.order:
            f = store.read(index)
            fresh.integrate(f.depth_m, f.color, f.calib, poses.get(index, f.world_from_cam),
                            weight=f.weight)
        return fresh

    def reintegrate(self, poses: dict[int, np.ndarray]) -> dict:
        """Fuse the map again from its frame store, each frame at its pose in ``poses`` (by
        frame index; frames not in it keep their current pose, indices the store lacks are
        ignored), in the order they were first fused.

        The new map is built beside the old one: a rolling map rolls out as the first pass
        did (bounded memory), a streaming one into a new part folder; it replaces the old
        map only once complete, so a failure on the way leaves the old map as it was.
        Returns {"ms", "frames" (re-integrated), "moved" (frames whose pose changed)}.
        """
        t0 = time.perf_counter()
        store = self._frames
        if store is None:
            raise TsmapError("reintegrate: this map keeps no frames (expected a TsdfMap "
                             "made with frames_dir)")
        if len(store) != self._num_integrated:
            raise TsmapError(f"reintegrate: the frame store ({store.folder}) holds "
                             f"{len(store)} of the map's {self._num_integrated} frames; a "
                             "map can be fused again only from all of its frames")
        new_poses = {}
        for i, p in poses.items():
            if int(i) in store:
                p = np.asarray(p, dtype=np.float64)
                if p.shape != (4, 4) or not np.all(np.isfinite(p)):
                    raise FrameError(f"reintegrate: pose of frame {i}: expected a finite 4x4 "
                                     "transform")
                new_poses[int(i)] = p
        moved = sum(not np.array_equal(p, store.pose(i)) for i, p in new_poses.items())
        old_folder = self._surface.folder
        folder = old_folder
        if old_folder is not None and self.config.rolling_radius_m is not None:
            folder = _next_generation(old_folder)
            if folder.exists():
                shutil.rmtree(folder)
        # Sized as the grid is now: the rebuild's grid would grow to about that, moving into
        # a new one at each doubling.
        capacity = int(self._grid.vbg.hashmap().capacity())
        fresh = TsdfMap(dataclasses.replace(
            self.config, initial_block_count=max(self.config.initial_block_count, capacity)),
            parts_dir=folder)
        fresh.config = self.config
        fresh._tensor_update = self._tensor_update
        try:
            for index in store.order:
                f = store.read(index)
                fresh.integrate(f.depth_m, f.color, f.calib, new_poses.get(index,
                                                                          f.world_from_cam),
                                weight=f.weight)
        except BaseException:
            if folder != old_folder and folder.exists():
                shutil.rmtree(folder)
            raise
        self._grid, self._surface = fresh._grid, fresh._surface
        self._radius, self._num_integrated = fresh._radius, fresh._num_integrated
        store.set_poses(new_poses)
        if folder != old_folder and old_folder != self._saved_parts_dir and old_folder.exists():
            shutil.rmtree(old_folder)  # no tsdf.npz names it
        return {"ms": (time.perf_counter() - t0) * 1e3, "frames": len(store.order),
                "moved": int(moved)}

    # ---------------------------------------------------------------- extraction

    def _live_cloud(self) -> PointCloud:
        if not self.num_blocks:
            return empty_cloud()
        return self._grid.point_cloud(self._threshold())

    def _live_mesh(self) -> Mesh:
        """The grid's mesh, its vertices numbered after the rolled-out ones (seams welded)."""
        if not self.num_blocks:
            return empty_mesh()
        mesh = self._grid.mesh(self._threshold())
        if not mesh.num_triangles:
            return empty_mesh()
        return self._surface.number(mesh)

    def extract_point_cloud(self) -> PointCloud:
        """Surface points (zero crossings) of every voxel with weight >= min_weight, including
        the parts already rolled out of the grid (read back from disk when streamed)."""
        return concat_clouds([*self._surface.clouds(), self._live_cloud()])

    def extract_preview_cloud(self) -> PointCloud:
        """The grid's cloud plus an evenly thinned copy of the rolled-out one (at most
        rolling._PREVIEW_POINTS points, held in memory): the whole route for a live view at a
        cost that does not grow with it. Equal to extract_point_cloud until the route
        outgrows the preview."""
        return concat_clouds([self._surface.preview(), self._live_cloud()])

    def extract_mesh(self) -> Mesh:
        """Marching-cubes mesh of the map (rolled-out parts included, welded at the seams)."""
        pieces = [*self._surface.meshes(), self._live_mesh()]
        pieces = [m for m in pieces if m.num_vertices or m.num_triangles]
        if not pieces:
            return empty_mesh()
        whole = pieces[0] if len(pieces) == 1 else concat_meshes(pieces)
        return Mesh(whole.vertices, whole.triangles.astype(np.int32), whole.colors,
                    whole.normals)

    def write_map(self, cloud_path, mesh_path, min_component_triangles: int = 0) -> dict:
        """Write cloud.ply and mesh.ply, the whole route, streaming the rolled-out parts one
        at a time. With ``min_component_triangles`` > 1 the mesh's pieces of fewer triangles
        go, and the cloud points outside the voxels of the kept vertices with them (see
        export.write_map_ply). Returns the written sizes and what was removed."""
        pieces = self._surface.with_live(self._live_mesh(), self._live_cloud())
        return write_map_ply(pieces, cloud_path, mesh_path, self.config.voxel_size,
                             min_component_triangles)

    # ---------------------------------------------------------------- persistence

    def save(self, path) -> None:
        """Write the map (config, blocks, attributes, rolled-out surface) to an .npz,
        atomically. A streaming map first writes its pending surface as a part file; the
        .npz records how many parts belong to this state."""
        self._surface.flush()
        keys, buf = self._grid.keys()
        store = self._frames
        if store is not None:
            store.sync()
        persist.write_map(path, asdict(self.config), keys,
                          {name: self._grid.values(name, buf) for name in ATTRS},
                          self._num_integrated, self._radius, self._surface.arrays(),
                          self._surface.folder, None if store is None else store.folder,
                          None if store is None else store.arrays())
        folder = self._surface.folder
        if folder is not None and store is not None:
            # The folders of earlier states (before a rebuild) and of rebuilds a crash cut
            # short: no tsdf.npz names them now.
            for old in _generations(folder):
                if old != folder:
                    shutil.rmtree(old)
            self._saved_parts_dir = folder

    @classmethod
    def load(cls, path, device: str | None = None, parts_dir: Path | None = None,
             frames_dir: Path | None = None, frames_color: ColorCodec = "jpeg") -> TsdfMap:
        """Read a map written by save(); ``device`` overrides the stored config's device.

        A streaming map keeps streaming to its stored part folder (relative to ``path``);
        ``parts_dir`` makes a map saved without one stream from now on. Likewise a map that
        keeps its frames keeps its stored frame store (the frames the checkpoint lists; the
        files of later ones go at the next integration), and ``frames_dir`` makes one saved
        without a store keep the frames fused from now on (``frames_color``: their colour
        codec).
        """
        stored = persist.read_map(path, ATTRS)
        known = {f.name for f in fields(TsdfConfig)}
        config = TsdfConfig(**{k: v for k, v in stored.config.items() if k in known})
        if device is not None:
            config = dataclasses.replace(config, device=device)
        grid_config = dataclasses.replace(
            config, initial_block_count=max(config.initial_block_count, len(stored.keys)))
        folder = parts_dir if stored.parts_dir is None else stored.parts_dir
        tsdf = cls(grid_config, parts_dir=folder)
        tsdf.config = config
        tsdf._grid.put_blocks(stored.keys, stored.values)
        tsdf._num_integrated = stored.num_integrated
        tsdf._radius = stored.rolling_radius
        tsdf._surface.load_arrays(stored.surface)
        tsdf._saved_parts_dir = folder
        if stored.frames_dir is not None:
            tsdf._frames = FrameStore.from_arrays(stored.frames_dir, stored.frames)
        elif frames_dir is not None:
            tsdf._frames = FrameStore(Path(frames_dir), frames_color)
        return tsdf


def _next_generation(folder: Path) -> Path:
    """The part folder a rebuild of the map streaming to ``folder`` writes to."""
    m = _GENERATION.fullmatch(folder.name)
    base = m.group("base") if m else folder.name
    taken = [int(g.group("gen")) for p in _generations(folder)
             if (g := _GENERATION.fullmatch(p.name))]
    return folder.with_name(f"{base}.r{max([0, *taken]) + 1}")


def _generations(folder: Path) -> list[Path]:
    """The existing part folders of ``folder``'s family: ``<base>`` and ``<base>.r<N>``."""
    m = _GENERATION.fullmatch(folder.name)
    base = m.group("base") if m else folder.name
    parent = folder.parent
    if not parent.is_dir():
        return []
    out = []
    for p in parent.iterdir():
        g = _GENERATION.fullmatch(p.name)
        if p.is_dir() and (p.name == base or (g is not None and g.group("base") == base)):
            out.append(p)
    return out
