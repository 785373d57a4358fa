"""The synthetic stereo sequence: both eyes rendered per frame with the sensor model, and the
exact ground truth (poses, disparity, occlusion, moving-object masks, the map truth)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from tsmap.core import ConfigError, StereoFrame
from tsmap.core.geometry import backproject, invert, transform_points

from ..base import SequenceBase, SequenceInfo
from .config import CHUNK, SyntheticConfig
from .raycast import Caster
from .scene import SyntheticScene
from .shading import shade_hits
from .textures import Texture
from .worlds import world_class


@dataclass
class SyntheticRender:
    """Everything rendered for one frame (left camera unless named right)."""

    left: np.ndarray  # HxWx3 uint8
    right: np.ndarray  # HxWx3 uint8
    disparity: np.ndarray  # HxW float32, exact, > 0
    depth: np.ndarray  # HxW float32, m
    right_depth: np.ndarray  # HxW float32, m, of the right camera
    occlusion: np.ndarray  # HxW bool, left pixels the right camera does not see
    dynamic: np.ndarray  # HxW bool, pixels of moving objects
    world_from_cam: np.ndarray  # 4x4, sequence world


class SyntheticSequence(SequenceBase):
    """A rendered synthetic stereo sequence with exact ground truth (a StereoSequence)."""

    format = "synthetic"

    def __init__(self, config: SyntheticConfig):
        self.config = config
        world = world_class(config.scene)
        base = world.calib
        w = base.width if config.width is None else int(config.width)
        h = base.height if config.height is None else int(config.height)
        self.calib = base if (w, h) == (base.width, base.height) else base.resized(w, h)
        self._world = world(config.seed, int(config.frames), config.fps, config.dynamic,
                            laps=int(config.laps), revisit=config.revisit)
        wl = self._world
        self._n = int(wl.frames)  # block and orbit: set by their laps
        self._w_from_cam = np.stack([wl.w_from_cam(i / config.fps) for i in range(self._n)])
        seq_from_w = invert(self._w_from_cam[0])
        self._poses = seq_from_w @ self._w_from_cam
        self._poses[0] = np.eye(4)
        self.scene = SyntheticScene(config.scene, wl.statics, wl.materials, seq_from_w,
                                    wl.road, wl.extent)
        self._texture = Texture(config.seed)
        self._caster = Caster(self.calib)
        self._cache: dict[int, SyntheticRender] = {}
        self._depth_cache: dict[int, np.ndarray] = {}
        self.max_depth = world.max_depth
        """Default range of :meth:`visible_surface_samples` (m)."""

    # ------------------------------------------------------------- protocol
    def __len__(self) -> int:
        return self._n

    def _check(self, index: int) -> int:
        n = len(self)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"synthetic:{self.config.scene}: frame index must be an integer, "
                            f"not {index!r}")
        if not -n <= index < n:
            raise IndexError(f"synthetic:{self.config.scene}: frame {index} out of range "
                             f"0..{n - 1}")
        return int(index) % n

    def __getitem__(self, index: int) -> StereoFrame:
        """Frame ``index`` (negative counts from the end) with its exact ground truth; the
        arrays are the caller's own (copies of the cached render)."""
        i = self._check(index)
        r = self.render(i)
        return StereoFrame(index=i, timestamp_s=i / self.config.fps, left=r.left.copy(),
                           right=r.right.copy(), calib=self.calib,
                           gt_world_from_cam=r.world_from_cam.copy(),
                           gt_disparity=r.disparity.copy(), gt_occlusion=r.occlusion.copy(),
                           gt_dynamic=r.dynamic.copy())

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def info(self) -> SequenceInfo:
        c = self.config
        return SequenceInfo(format=self.format, path=f"synthetic:{c.scene}", frames=len(self),
                            width=self.calib.width, height=self.calib.height, calib=self.calib,
                            gt_poses=True, gt_disparity_frames=list(range(len(self))),
                            duration_s=(len(self) - 1) / c.fps,
                            extras={"scene": c.scene, "seed": c.seed, "dynamic": c.dynamic,
                                    "primitives": len(self.scene.statics),
                                    **({"laps": c.laps, "revisit": c.revisit}
                                       if c.scene in ("block", "orbit") else {})})

    def gt_poses(self) -> np.ndarray:
        """N x 4 x 4 world_from_cam of the left camera, frame 0 = identity."""
        return self._poses.copy()

    def timestamps(self) -> np.ndarray:
        return np.arange(len(self), dtype=np.float64) / self.config.fps

    # --------------------------------------------------------------- render
    def _cams(self, i: int):
        wfc = self._w_from_cam[i]
        right = wfc.copy()
        right[:3, 3] = wfc[:3, 3] + wfc[:3, 0] * self.calib.baseline_m
        return wfc, right

    def depth(self, index: int) -> np.ndarray:
        """Exact left depth (m) of a frame, geometry only (no shading)."""
        i = self._check(index)
        if i in self._cache:
            return self._cache[i].depth
        if i not in self._depth_cache:
            prims, _ = self._world.prims_at(i / self.config.fps)
            wfc, _ = self._cams(i)
            hits = self._caster.cast(prims, invert(wfc))
            self._depth_cache = {i: (hits.t, prims.dynamic[hits.pid])}
        return self._depth_cache[i][0]

    def render(self, index: int) -> SyntheticRender:
        """Render frame ``index``: both eyes, exact disparity/depth, occlusion, dynamic mask.

        The last render is cached and returned as is: treat its arrays as read-only.
        """
        i = self._check(index)
        if i in self._cache:
            return self._cache[i]
        c, cal = self.config, self.calib
        prims, _ = self._world.prims_at(i / c.fps)
        wl, wr = self._cams(i)
        rig = 0.5 * (wl[:3, 3] + wr[:3, 3])

        def eye(w_from_cam, gain, e):
            hits = self._caster.cast(prims, invert(w_from_cam))
            col, order = shade_hits(self.scene, prims, hits, w_from_cam, cal, rig,
                                self._world.light, self._texture)
            # back to image order by a gather (several times faster than scattering rows)
            n = len(order)
            inv = np.empty(n, np.intp)
            inv[order] = np.arange(n)
            img = np.take(self._sensor(col, gain, i, e), inv, axis=0)
            return hits, img.reshape(cal.height, cal.width, 3)

        if c.threads > 1:
            # numpy releases the GIL in its loops: the eyes render in parallel, same bytes
            fut = _pool().submit(eye, wr, c.exposure_gain_right, 1)
            hl, left = eye(wl, 1.0, 0)
            hr, right = fut.result()
        else:
            hl, left = eye(wl, 1.0, 0)
            hr, right = eye(wr, c.exposure_gain_right, 1)
        z = hl.t
        disp = (np.float32(cal.fx * cal.baseline_m) / z).astype(np.float32)
        occ = _occlusion(z, hr.t, disp)
        dyn = prims.dynamic[hl.pid]
        pose = self._poses[i]
        r = SyntheticRender(left, right, disp, z, hr.t, occ, dyn, pose)
        self._cache = {i: r}  # one frame: loaders are read sequentially
        return r

    def _sensor(self, rgb: np.ndarray, gain: float, i: int, eye: int) -> np.ndarray:
        """Exposure gain, Gaussian sensor noise (seeded per frame and eye), 8-bit rounding."""
        rng = np.random.Generator(np.random.SFC64([self.config.seed, i, eye, 99]))
        std = np.float32(self.config.noise_std)
        table = _gauss_table() * std if std > 0 else None
        flat = rgb.reshape(-1)
        out = np.empty(flat.shape, np.uint8)
        for a in range(0, len(flat), 3 * CHUNK):
            img = flat[a:a + 3 * CHUNK]
            if gain != 1.0:
                img *= np.float32(gain)
            if table is not None:
                img += np.take(table, rng.integers(0, 65536, len(img), dtype=np.uint16))
            img += 0.5  # round half up by the truncation below
            np.clip(img, 0.0, 255.0, out=img)
            out[a:a + 3 * CHUNK] = img
        return out.reshape(rgb.shape)

    # ---------------------------------------------------------- map truth
    def visible_surface_samples(self, frames=None, stride: int = 4,
                                max_depth: float | None = None) -> np.ndarray:
        """Sequence-world points on the static surfaces seen by the left camera.

        Back-projects the exact depth of the chosen frames (all by default) on a ``stride``
        pixel grid, keeping static (non-moving) pixels nearer than ``max_depth`` (40 m street,
        10 m handheld by default): the true visible surface, for map completeness.
        """
        if stride < 1:
            raise ConfigError(f"stride={stride!r}: expected an integer >= 1")
        md = self.max_depth if max_depth is None else float(max_depth)
        idx = range(len(self)) if frames is None else [self._check(f) for f in frames]
        out = []
        for i in idx:
            if i in self._cache:
                z, dyn = self._cache[i].depth, self._cache[i].dynamic
            else:
                self.depth(i)
                z, dyn = self._depth_cache[i]
            pts, _ = backproject(z, self.calib.K, valid=~dyn, max_depth=md, stride=stride)
            out.append(transform_points(self._poses[i], pts))
        return np.concatenate(out) if out else np.zeros((0, 3))


_POOL = None
_GAUSS: np.ndarray | None = None


def _gauss_table() -> np.ndarray:
    """Standard normal quantiles at the centres of 65536 equal-probability bins: indexing it
    with uniform 16-bit integers draws Gaussian noise (tails cut at 4.3 sigma) several times
    faster than ``standard_normal``."""
    global _GAUSS
    if _GAUSS is None:
        from statistics import NormalDist

        inv = NormalDist().inv_cdf
        _GAUSS = np.array([inv((k + 0.5) / 65536.0) for k in range(65536)], np.float32)
    return _GAUSS


def _pool():
    """One shared worker thread for the right eye, created on first use in each process (a
    forked child, e.g. a data-loader worker, does not inherit the parent's thread)."""
    global _POOL
    import os

    if _POOL is None or _POOL[0] != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="tsmap-synth"))
    return _POOL[1]


def _occlusion(z_left, z_right, disp, tol: float = 0.02) -> np.ndarray:
    """Left pixels whose point the right camera does not see.

    The left point at column u lands at u - d in the right image (same row, same depth). It is
    visible when one of the two right pixels around u - d sees a surface at least as far as the
    point (within ``tol`` relative), and occluded when both see something closer or u - d is
    outside the right image.
    """
    H, W = z_left.shape
    ur = np.arange(W, dtype=np.float32)[None, :] - disp
    inside = (ur >= 0) & (ur <= W - 1)
    i0 = np.floor(ur).astype(np.int32)
    np.clip(i0, 0, W - 2, out=i0)
    i0 += (np.arange(H, dtype=np.int32) * W)[:, None]  # flat index into the right image
    zf = z_right.reshape(-1)
    zr = np.maximum(zf[i0], zf[i0 + 1])
    visible = zr >= z_left * np.float32(1.0 - tol)
    visible &= inside
    return ~visible


def make_synthetic(config: SyntheticConfig | None = None, **overrides) -> SyntheticSequence:
    """A synthetic sequence from a config and/or field overrides (``make_synthetic(frames=5)``)."""
    base = config if config is not None else SyntheticConfig()
    names = {f for f in SyntheticConfig.__dataclass_fields__}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ConfigError(f"unknown synthetic option(s) {', '.join(bad)}: expected "
                          f"{', '.join(sorted(names))}")
    return SyntheticSequence(replace(base, **overrides))
