"""The synthetic stereo world: procedural scenes with exact ground truth.

Scenes:
- ``street``: a car drives at 8-12 m/s along a gently curving two-lane road (camera 1.65 m
  above the ground, looking forward, KITTI colour-pair geometry by default: 1242x375,
  fx = fy = 721.5377, baseline 0.54 m, 10 Hz). Buildings (facades with window grids, bricks,
  plain low-texture paint or rough concrete), poles, trees (cylinder + sphere), parked cars,
  spheres and columns line both sides; a lead car with a varying gap and recurring oncoming
  cars move independently.
- ``handheld``: smooth 6-DoF motion (translation and rotation about all axes) in a room
  (7.2 x 9.2 x 2.8 m: brick, tiled, textured and plain walls, plank floor, plain ceiling)
  with furniture; a floating box and a bouncing ball move independently. 640x480, fx = fy =
  320 (90 degree field of view), baseline 0.12 m.

A scene is a set of analytic primitives (ground plane, boxes, capped cylinders, spheres, an
inside-out box for rooms and an inside-out capped cylinder as a far backdrop). Frames are
rendered by vectorised ray casting: every primitive is culled against the view, projected to a
screen window, and hit-tested in closed form for the pixels of that window only. Surfaces are
textured as a function of the 3D surface point (so both eyes see the same texture), band-limited
by the pixel footprint so that neither eye aliases. Shading is Lambertian under one directional
light (view independent, so both eyes see the same brightness before their gain and noise).

Coordinates: the scene is built in an internal world ``W`` (x east, y north, z up). Everything a
caller gets -- poses, ``surface_distance`` inputs, meshes, back-projected samples -- is in the
*sequence world*: the left camera frame of frame 0 (x right, y down, z forward), so the first
ground-truth pose is the identity.

Every pixel has a finite depth: rays that miss the scene hit the far backdrop (street, a sky
and hills cylinder 250 m or more away) or the room walls (handheld), so ground-truth disparity
is dense and positive everywhere. The backdrop is a static surface like any other
(``surface_distance`` includes it, ``mesh`` leaves it out unless asked).

Ground truth per frame: exact left disparity (fx * baseline / z of the left ray hit, float32)
and depth; occlusion (left pixels whose surface point the right camera does not see: hidden
behind a nearer surface, or falling outside the right image -- the left image's left edge);
and a mask of the independently moving objects. The map truth (``surface_distance``,
``visible_surface_samples``, ``mesh``) covers the static scene only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from tsmap.core import ConfigError, StereoCalib, StereoFrame
from tsmap.core.geometry import backproject, invert, transform_points

from .base import SequenceInfo

SCENES = ("street", "handheld")
"""Scene names :class:`SyntheticConfig` accepts."""

MIN_SIZE = 96
"""Smallest image height and width the renderer accepts."""

# primitive kinds
PLANE, INNER_CYL, INNER_BOX, BOX, CYL, SPHERE = range(6)
KIND_NAMES = ("plane", "inner_cylinder", "inner_box", "box", "cylinder", "sphere")

# texture patterns
PAT_NONE, PAT_WINDOWS, PAT_BRICKS, PAT_PLANKS, PAT_GROUND, PAT_SKY, PAT_TILES = range(7)

_NEAR = 0.05
"""Nearest depth (m) a ray may hit; no primitive is ever closer to a camera."""


# ------------------------------------------------------------------------------- config


@dataclass
class SyntheticConfig:
    """What synthetic sequence to generate."""

    scene: str = "street"
    """``street`` (car on a road, KITTI geometry) or ``handheld`` (6-DoF motion in a room)."""
    frames: int = 60
    """Number of stereo pairs."""
    height: int | None = None
    """Image height in pixels; None -> the scene default (375 street, 480 handheld)."""
    width: int | None = None
    """Image width in pixels; None -> the scene default (1242 street, 640 handheld)."""
    seed: int = 0
    """Seed of the world layout, the motion and the sensor noise (same seed -> same bytes)."""
    noise_std: float = 2.0
    """Gaussian sensor noise, standard deviation in uint8 levels (independent per eye/frame)."""
    exposure_gain_right: float = 1.04
    """Brightness gain of the right eye relative to the left (exposure difference)."""
    dynamic: bool = True
    """Include independently moving objects (cars in street, a floating box in handheld)."""
    fps: float = 10.0
    """Frame rate (Hz); sets the timestamps and the distance moved between frames."""
    threads: int = 2
    """Render the two eyes in parallel threads when > 1 (the same bytes as one thread)."""

    def validate(self) -> None:
        """Raise ConfigError naming the first invalid value."""
        if self.scene not in SCENES:
            raise ConfigError(f"synthetic scene {self.scene!r} is unknown: expected one of "
                              f"{', '.join(SCENES)}")
        if not _is_int(self.frames) or self.frames < 1:
            raise ConfigError(f"synthetic frames={self.frames!r}: expected an integer >= 1")
        for name in ("height", "width"):
            v = getattr(self, name)
            if v is not None and (not _is_int(v) or v < MIN_SIZE):
                raise ConfigError(f"synthetic {name}={v!r}: expected an integer >= {MIN_SIZE} "
                                  "(or None for the scene default)")
        for name in ("noise_std", "exposure_gain_right", "fps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                raise ConfigError(f"synthetic {name}={v!r}: expected a number")
        if not (self.noise_std >= 0 and math.isfinite(self.noise_std)):
            raise ConfigError(f"synthetic noise_std={self.noise_std!r}: expected a finite "
                              "value >= 0")
        if not (self.exposure_gain_right > 0 and math.isfinite(self.exposure_gain_right)):
            raise ConfigError(f"synthetic exposure_gain_right={self.exposure_gain_right!r}: "
                              "expected a finite value > 0")
        if not _is_int(self.threads) or self.threads < 1:
            raise ConfigError(f"synthetic threads={self.threads!r}: expected an integer >= 1")
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise ConfigError(f"synthetic fps={self.fps!r}: expected a finite value > 0")


def _is_int(v) -> bool:
    """An integer value (int, numpy integer or integral float), not a bool."""
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, np.integer)):
        return True
    return isinstance(v, (float, np.floating)) and math.isfinite(v) and float(v).is_integer()


def default_calib(scene: str) -> StereoCalib:
    """The scene's native calibration (street: KITTI colour pair; handheld: 90 deg VGA)."""
    if scene == "street":
        return StereoCalib(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline_m=0.54,
                           width=1242, height=375)
    return StereoCalib(fx=320.0, fy=320.0, cx=319.5, cy=239.5, baseline_m=0.12, width=640,
                       height=480)


# ---------------------------------------------------------------------------- primitives


@dataclass
class Primitives:
    """A set of primitives in the internal world W (arrays, one row per primitive).

    ``size``: box half extents (x, y, z); cylinder (radius, radius, half height); sphere
    (radius, radius, radius); plane unused. Local frames: cylinders' axis is local z, the
    plane is local z = 0. ``face_mat``: material per face -- boxes 2*axis + (positive side),
    cylinders 0 side / 1 caps, spheres and planes 0.
    """

    kind: np.ndarray  # (P,) int8
    center: np.ndarray  # (P, 3) float64, W
    rot: np.ndarray  # (P, 3, 3) float64, W_from_local
    size: np.ndarray  # (P, 3) float64
    face_mat: np.ndarray  # (P, 6) int16
    dynamic: np.ndarray  # (P,) bool

    def __len__(self) -> int:
        return len(self.kind)

    @staticmethod
    def empty() -> Primitives:
        return Primitives(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                          np.zeros((0, 3)), np.zeros((0, 6), np.int16), np.zeros(0, bool))

    @staticmethod
    def concat(parts: list[Primitives]) -> Primitives:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Primitives.empty()
        return Primitives(*(np.concatenate([getattr(p, f) for p in parts])
                            for f in ("kind", "center", "rot", "size", "face_mat", "dynamic")))

    def to_dict(self) -> dict:
        return {"kind": self.kind.tolist(), "center": self.center.tolist(),
                "rot": self.rot.tolist(), "size": self.size.tolist(),
                "face_mat": self.face_mat.tolist(), "dynamic": self.dynamic.tolist()}

    @staticmethod
    def from_dict(d: dict) -> Primitives:
        return Primitives(np.asarray(d["kind"], np.int8).reshape(-1),
                          np.asarray(d["center"], np.float64).reshape(-1, 3),
                          np.asarray(d["rot"], np.float64).reshape(-1, 3, 3),
                          np.asarray(d["size"], np.float64).reshape(-1, 3),
                          np.asarray(d["face_mat"], np.int16).reshape(-1, 6),
                          np.asarray(d["dynamic"], bool).reshape(-1))


class _Builder:
    """Collects primitives row by row."""

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, kind, center, size, mats, yaw: float = 0.0, rot=None, dynamic=False) -> int:
        if rot is None:
            c, s = math.cos(yaw), math.sin(yaw)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        mats = list(mats) if np.ndim(mats) else [mats]
        mats = (mats * 6)[:6] if len(mats) < 6 else mats
        self.rows.append((kind, np.asarray(center, float), np.asarray(rot, float),
                          np.asarray(size, float), mats, dynamic))
        return len(self.rows) - 1

    def box(self, center, half, mats, yaw=0.0, **kw):
        return self.add(BOX, center, half, mats, yaw=yaw, **kw)

    def cylinder(self, center, radius, half_height, mats, **kw):
        return self.add(CYL, center, (radius, radius, half_height), mats, **kw)

    def sphere(self, center, radius, mat, **kw):
        return self.add(SPHERE, center, (radius, radius, radius), mat, **kw)

    def build(self) -> Primitives:
        if not self.rows:
            return Primitives.empty()
        k, c, r, s, m, d = zip(*self.rows, strict=True)
        return Primitives(np.array(k, np.int8), np.array(c), np.array(r), np.array(s),
                          np.array(m, np.int16), np.array(d, bool))


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- materials


@dataclass
class Materials:
    """Surface appearance table: colour, noise texture and pattern per material."""

    rgb: np.ndarray  # (M, 3) float32, 0..255
    noise_amp: np.ndarray  # (M,) float32, relative contrast of the multi-scale noise
    noise_scale: np.ndarray  # (M,) float32, spatial frequency multiplier (1 = base octaves)
    pattern: np.ndarray  # (M,) int8, PAT_*
    names: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"rgb": self.rgb.tolist(), "noise_amp": self.noise_amp.tolist(),
                "noise_scale": self.noise_scale.tolist(), "pattern": self.pattern.tolist(),
                "names": list(self.names)}

    @staticmethod
    def from_dict(d: dict) -> Materials:
        return Materials(np.asarray(d["rgb"], np.float32).reshape(-1, 3),
                         np.asarray(d["noise_amp"], np.float32),
                         np.asarray(d["noise_scale"], np.float32),
                         np.asarray(d["pattern"], np.int8), list(d.get("names", [])))


class _MaterialTable:
    def __init__(self):
        self.rows: list[tuple] = []
        self.index: dict[str, int] = {}

    def add(self, name, rgb, amp=0.25, scale=1.0, pattern=PAT_NONE) -> int:
        self.index[name] = len(self.rows)
        self.rows.append((name, rgb, amp, scale, pattern))
        return self.index[name]

    def build(self) -> Materials:
        names, rgb, amp, scale, pat = zip(*self.rows, strict=True)
        return Materials(np.array(rgb, np.float32), np.array(amp, np.float32),
                         np.array(scale, np.float32), np.array(pat, np.int8), list(names))


# --------------------------------------------------------------------------------- road


@dataclass
class Road:
    """A road whose centre line is the graph x = f(y) of a sum of sinusoids (gentle turns)."""

    amps: tuple[float, ...] = (0.0,)
    lengths: tuple[float, ...] = (400.0,)
    phases: tuple[float, ...] = (0.0,)
    lane_edge: float = 3.5
    """|lateral| of the solid edge lines; lanes are 3.5 m wide, centred at +-1.75 m."""
    kerb: float = 5.0
    """|lateral| where the asphalt (with its parking strip) ends and the sidewalk begins."""
    sidewalk: float = 8.0
    """|lateral| where the sidewalk ends and grass begins."""

    def x(self, y):
        out = np.zeros_like(np.asarray(y, dtype=np.float64))
        for a, L, p in zip(self.amps, self.lengths, self.phases, strict=True):
            out = out + a * np.sin(2 * np.pi * np.asarray(y, np.float64) / L + p)
        return out

    def dxdy(self, y):
        out = np.zeros_like(np.asarray(y, dtype=np.float64))
        for a, L, p in zip(self.amps, self.lengths, self.phases, strict=True):
            out = out + a * 2 * np.pi / L * np.cos(2 * np.pi * np.asarray(y, np.float64) / L + p)
        return out

    def lateral(self, x, y):
        """Signed distance to the right of the centre line (small-slope approximation)."""
        y = np.asarray(y, np.float64)
        return (np.asarray(x, np.float64) - self.x(y)) / np.sqrt(1.0 + self.dxdy(y) ** 2)

    def lateral_fast(self, x, y):
        """:meth:`lateral` through a 0.25 m lookup table (float32 in, float32 out).

        The nodes sit on the fixed lattice y = k / 4 and the weight between two nodes is taken
        from y alone (y * 4 and its fractional part are exact in float32), so a point gets the
        same value whichever range the table was last built for. It had been interpolated from
        y minus the table's start: the render of a frame then depended on which frames were
        rendered before it, and with two threads on which eye rebuilt the table first."""
        g = np.asarray(y, np.float32) * np.float32(4.0)
        k = np.floor(g)
        g -= k
        k0, k1 = int(k.min()), int(k.max())
        tab = getattr(self, "_tab", None)
        if tab is None or k0 < tab[0] or k1 + 1 >= tab[0] + len(tab[1]):
            start = k0 - 400  # 100 m of margin each way: frames move by metres
            ys = 0.25 * np.arange(start, k1 + 402, dtype=np.float64)
            tab = (start, self.x(ys).astype(np.float32),
                   (1.0 / np.sqrt(1.0 + self.dxdy(ys) ** 2)).astype(np.float32))
            self._tab = tab
        start, xs, inv = tab
        i = k.astype(np.int64)
        i -= start
        cx = xs[i]
        cx += g * (xs[i + 1] - cx)
        ci = inv[i]
        ci += g * (inv[i + 1] - ci)
        return (x - cx) * ci

    def arc_table(self, y0: float, y1: float, step: float = 0.1):
        ys = np.arange(y0, y1 + step, step)
        ds = np.sqrt(1.0 + self.dxdy(ys) ** 2) * step
        s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]))])
        return s, ys

    def frame_at(self, s, lat, table):
        """Position on the ground and heading (rad, clockwise from +y) at arc length s."""
        s_tab, y_tab = table
        y = np.interp(s, s_tab, y_tab)
        psi = np.arctan(self.dxdy(y))
        x = self.x(y)
        pos = np.stack([x + lat * np.cos(psi), y - lat * np.sin(psi), np.zeros_like(x)], -1)
        return pos, psi


# --------------------------------------------------------------------------------- scene


class SyntheticScene:
    """The static geometry of a synthetic world, in the sequence world frame for callers.

    ``surface_distance`` and ``mesh`` use the static primitives only (dynamic objects are not
    part of the map); the ground plane is infinite for ``surface_distance`` and a finite grid
    patch over the driven area in ``mesh``.
    """

    def __init__(self, name: str, statics: Primitives, materials: Materials,
                 seq_from_w: np.ndarray, road: Road | None = None,
                 extent: tuple[float, float, float, float] = (-50, 50, -50, 50)):
        self.name = name
        self.statics = statics
        self.materials = materials
        self.seq_from_w = np.asarray(seq_from_w, np.float64)
        self.w_from_seq = invert(self.seq_from_w)
        self.road = road
        self.extent = tuple(float(v) for v in extent)
        """(xmin, xmax, ymin, ymax) in W of the area the camera can see well (mesh ground)."""

    # ----------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        return {"name": self.name, "statics": self.statics.to_dict(),
                "materials": self.materials.to_dict(), "seq_from_w": self.seq_from_w.tolist(),
                "road": None if self.road is None else asdict(self.road),
                "extent": list(self.extent)}

    @staticmethod
    def from_dict(d: dict) -> SyntheticScene:
        road = None
        if d.get("road") is not None:
            r = dict(d["road"])
            for k in ("amps", "lengths", "phases"):
                r[k] = tuple(r[k])
            road = Road(**r)
        return SyntheticScene(d["name"], Primitives.from_dict(d["statics"]),
                              Materials.from_dict(d["materials"]),
                              np.asarray(d["seq_from_w"], np.float64), road,
                              tuple(d["extent"]))

    # ----------------------------------------------------------------- distances
    def surface_distance(self, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Exact unsigned distance (m) from Nx3 sequence-world points to the nearest static
        surface (union of the static primitives, backdrop included, moving objects excluded)."""
        P = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.empty(len(P))
        if len(P) == 0:
            return out
        Pw = transform_points(self.w_from_seq, P)
        order = np.argsort(Pw[:, 1], kind="stable")  # spatially coherent chunks
        st = self.statics
        bound = _bounding_radius(st)
        for a in range(0, len(P), chunk):
            idx = order[a:a + chunk]
            out[idx] = _chunk_distance(Pw[idx], st, bound)
        return out

    # ----------------------------------------------------------------------- mesh
    def mesh(self, include_backdrop: bool = False, ground_cell: float = 2.0,
             segments: int = 24):
        """Triangle mesh of the static primitives in the sequence world.

        Returns ``(vertices Nx3 float64, triangles Mx3 int32, colors Nx3 uint8)``; colours are
        the unlit material base colours (asphalt, sidewalk or grass by region on the street
        ground), each face owning its vertices. Boxes are exact, cylinders and
        spheres tessellated with ``segments`` around, the ground a grid of ``ground_cell``
        metres over the scene extent. The far backdrop is left out unless asked for.
        """
        verts, tris, cols = [], [], []
        n0 = 0
        st, mats = self.statics, self.materials
        for i in range(len(st)):
            k = int(st.kind[i])
            if k == INNER_CYL and not include_backdrop:
                continue
            if k == PLANE:
                v, t, c = self._ground_mesh(i, ground_cell)
            else:
                v, t, fm = _primitive_mesh(k, st.size[i], segments)
                v = v @ st.rot[i].T + st.center[i]
                c = mats.rgb[st.face_mat[i, fm]]  # faces own their vertices
            verts.append(v)
            tris.append(t + n0)
            cols.append(c)
            n0 += len(v)
        V = transform_points(self.seq_from_w, np.concatenate(verts))
        T = np.concatenate(tris).astype(np.int32)
        C = np.clip(np.concatenate(cols), 0, 255).astype(np.uint8)
        return V, T, C

    def _ground_mesh(self, i, cell):
        st = self.statics
        x0, x1, y0, y1 = self.extent
        nx = max(1, int(math.ceil((x1 - x0) / cell)))
        ny = max(1, int(math.ceil((y1 - y0) / cell)))
        xs = np.linspace(x0, x1, nx + 1)
        ys = np.linspace(y0, y1, ny + 1)
        X, Y = np.meshgrid(xs, ys, indexing="xy")
        local = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
        v = local @ st.rot[i].T + st.center[i]
        idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        t = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        mat = self.materials.rgb[st.face_mat[i, 0]]
        col = np.repeat(mat[None], len(v), 0)
        if self.road is not None:
            col = _ground_colors(self.road, v[:, 0], v[:, 1])
        return v, t, col


def _bounding_radius(st: Primitives) -> np.ndarray:
    r = np.linalg.norm(st.size, axis=1)
    r[st.kind == SPHERE] = st.size[st.kind == SPHERE, 0]
    r[np.isin(st.kind, (PLANE, INNER_CYL, INNER_BOX))] = np.inf
    return r


def _sdf_box(p, h):
    q = np.abs(p) - h
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def _sdf_capped_cyl(p, r, hh):
    q = np.stack([np.hypot(p[:, 0], p[:, 1]) - r, np.abs(p[:, 2]) - hh], 1)
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _primitive_udf(kind, center, rot, size, Pw):
    p = (Pw - center) @ rot  # local = rot^T (P - c)
    if kind == PLANE:
        return np.abs(p[:, 2])
    if kind in (BOX, INNER_BOX):
        return np.abs(_sdf_box(p, size))
    if kind in (CYL, INNER_CYL):
        return np.abs(_sdf_capped_cyl(p, size[0], size[2]))
    return np.abs(np.linalg.norm(p, axis=1) - size[0])


def _chunk_distance(Pw, st: Primitives, bound) -> np.ndarray:
    best = np.full(len(Pw), np.inf)
    unbounded = np.nonzero(~np.isfinite(bound))[0]
    for i in unbounded:
        best = np.minimum(best, _primitive_udf(st.kind[i], st.center[i], st.rot[i],
                                               st.size[i], Pw))
    lo, hi = Pw.min(0), Pw.max(0)
    bi = np.nonzero(np.isfinite(bound))[0]
    if len(bi) == 0:
        return best
    # a primitive can only improve a point if its bounding sphere is nearer than the chunk's
    # current worst distance
    gap = np.linalg.norm(np.maximum(np.maximum(lo - st.center[bi], st.center[bi] - hi), 0.0),
                         axis=1) - bound[bi]
    for i in bi[gap < best.max()]:
        lb = np.linalg.norm(Pw - st.center[i], axis=1) - bound[i]
        sel = np.nonzero(lb < best)[0]
        if len(sel) == 0:
            continue
        d = _primitive_udf(st.kind[i], st.center[i], st.rot[i], st.size[i], Pw[sel])
        best[sel] = np.minimum(best[sel], d)
    return best


def _primitive_mesh(kind, size, n):
    """Local-frame mesh of one primitive: (vertices, triangles, face index per vertex)."""
    if kind in (BOX, INNER_BOX):
        V, T, F = [], [], []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                a1, a2 = [a for a in range(3) if a != axis]
                quad = []
                for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    p = np.zeros(3)
                    p[axis] = sign * size[axis]
                    p[a1] = s1 * size[a1]
                    p[a2] = s2 * size[a2]
                    quad.append(p)
                base = len(V)
                V.extend(quad)
                # winding so the normal points outward (inward for a room)
                outward = (sign > 0) == ((a1, a2) in ((1, 2), (2, 0), (0, 1)))
                if kind == INNER_BOX:
                    outward = not outward
                if outward:
                    T += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
                else:
                    T += [(base, base + 2, base + 1), (base, base + 3, base + 2)]
                F += [2 * axis + (sign > 0)] * 4
        return np.array(V), np.array(T), np.array(F)
    if kind in (CYL, INNER_CYL):
        r, hh = size[0], size[2]
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        ring = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        bot = np.concatenate([ring, np.full((n, 1), -hh)], 1)
        top = np.concatenate([ring, np.full((n, 1), hh)], 1)
        V = np.concatenate([bot, top, bot, top, [[0, 0, -hh], [0, 0, hh]]])
        F = np.array([0] * (2 * n) + [1] * (2 * n + 2))
        j = np.arange(n)
        k = (j + 1) % n
        side = np.concatenate([np.stack([j, k, n + k], 1), np.stack([j, n + k, n + j], 1)])
        cb, ct = 4 * n, 4 * n + 1
        caps = np.concatenate([np.stack([np.full(n, cb), 2 * n + k, 2 * n + j], 1),
                               np.stack([np.full(n, ct), 3 * n + j, 3 * n + k], 1)])
        T = np.concatenate([side, caps])
        if kind == INNER_CYL:
            T = T[:, ::-1]
        return V, T, F
    r = size[0]
    nl = max(4, n // 2)
    th = np.linspace(0, np.pi, nl + 1)
    ph = np.linspace(0, 2 * np.pi, n, endpoint=False)
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    V = r * np.stack([np.sin(TH) * np.cos(PH), np.sin(TH) * np.sin(PH), np.cos(TH)], -1)
    V = V.reshape(-1, 3)
    idx = np.arange((nl + 1) * n).reshape(nl + 1, n)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    T = np.concatenate([np.stack([a.ravel(), c.ravel(), d.ravel()], 1),
                        np.stack([a.ravel(), d.ravel(), b.ravel()], 1)])
    return V, T, np.zeros(len(V), int)


# ----------------------------------------------------------------------------- texture

_ASPHALT = np.array([92, 92, 96], np.float32)
_SIDEWALK = np.array([160, 154, 146], np.float32)
_GRASS = np.array([78, 118, 58], np.float32)
_MARKING = np.array([235, 235, 225], np.float32)


def _ground_colors(road: Road, x, y):
    lat = np.abs(road.lateral(x, y))[:, None]
    col = np.where(lat < road.kerb, _ASPHALT, np.where(lat < road.sidewalk, _SIDEWALK, _GRASS))
    return col.astype(np.float32)


def _smooth_band(dist, half_width, fp):
    """Coverage of a band |dist| < half_width, its edges ramped over two pixel footprints fp
    (a one-pixel ramp still aliases under sub-pixel resampling)."""
    return np.clip((half_width - np.abs(dist)) / (2.0 * fp) + 0.5, 0.0, 1.0)


def _periodic_band(coord, period, width, fp):
    """Coverage of bands of ``width`` centred at multiples of ``period``, band-limited: the
    pattern fades to its mean where a period spans fewer than 4 pixels."""
    f = coord / period
    g = (0.5 - np.abs(f - np.floor(f) - 0.5)) * period
    cov = _smooth_band(g, 0.5 * width, fp)
    k = np.clip(fp * (8.0 / period) - 1.0, 0.0, 1.0)
    return cov + k * (width / period - cov)


def _cell_hash(i, j):
    """Deterministic pseudo-random value in [0, 1) per integer cell (i, j)."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 7) & 1023).astype(np.float32) / 1023.0


class _Texture:
    """Multi-scale solid noise: a sum of smooth periodic waves along random 3D directions with
    geometrically spaced frequencies, each faded out where its period covers fewer than 4-8
    pixels (no aliasing). The wave is the C1 piecewise-parabolic sine (harmonics fall as
    1/n^3), several times cheaper than ``np.sin``. Evaluated in cache-sized chunks, all
    components of a chunk at once (components x pixels rows); components faded out over a
    whole chunk are skipped (they are exactly zero there)."""

    FREQS = (0.2 * 1.62 ** np.arange(11)).astype(np.float32)  # 0.2 .. 25 cycles/m
    CHUNK = 8192

    def __init__(self, seed: int):
        rng = np.random.default_rng([seed, 777])
        d = rng.normal(size=(len(self.FREQS), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        self.w = (d * self.FREQS[:, None]).astype(np.float32)  # K x 3, cycles/m
        self.phase = rng.uniform(0, 1, len(self.FREQS)).astype(np.float32)
        amp = self.FREQS ** -0.1
        # parabolic wave 4 g (1 - |g|) has std ~0.73; normalise the sum to unit-ish std
        self.amp = (4.0 * amp / np.sqrt((amp ** 2).sum() * 0.53)).astype(np.float32)
        self._wc = [np.ascontiguousarray(self.w[:, j:j + 1]) for j in range(3)]  # K x 1 each
        self._fade = np.array([-8.0 * f for f in self.FREQS], np.float32)[:, None]

    def __call__(self, X, Y, Z, scale, fp):
        """Noise (about unit std) at points (X, Y, Z) (float32 arrays), frequency multiplier
        ``scale`` and pixel footprint ``fp`` (m) per point."""
        n = len(X)
        out = np.empty(n, np.float32)
        F = self.FREQS
        K = len(F)
        # reused work buffers: fresh ones this size would be page-faulted in on every chunk
        G, Hb = (np.empty(K * self.CHUNK, np.float32) for _ in range(2))
        phase, amp = self.phase[:, None], self.amp[:, None]
        for a in range(0, n, self.CHUNK):
            sl = slice(a, min(a + self.CHUNK, n))
            m = sl.stop - a
            s = scale[sl]
            x, y, z = X[sl] * s, Y[sl] * s, Z[sl] * s
            f = fp[sl] * s  # texture-metres per pixel
            fmin, fmax = float(f.min()), float(f.max())
            # components from kn on are faded out on the whole chunk; from kf on they fade
            kn = int(np.count_nonzero(F * np.float32(fmin) < 0.25))
            if kn == 0:
                out[sl] = 0.0
                continue
            kf = min(int(np.count_nonzero(F * np.float32(fmax) <= 0.125)), kn)
            g = G[:kn * m].reshape(kn, m)  # components x pixels: long contiguous rows
            h = Hb[:kn * m].reshape(kn, m)
            np.multiply(x, self._wc[0][:kn], out=g)
            np.multiply(y, self._wc[1][:kn], out=h)
            g += h
            np.multiply(z, self._wc[2][:kn], out=h)
            g += h
            g += phase[:kn]
            # g in [-1, 1) over a period, wave = g (1 - |g|)
            np.floor(g, out=h)
            g -= h
            g *= 2.0
            g -= 1.0
            np.abs(g, out=h)
            np.subtract(1.0, h, out=h)
            g *= h
            if kf < kn:
                w = h[:kn - kf]
                np.multiply(f, self._fade[kf:kn], out=w)
                w += 2.0
                np.clip(w, 0.0, 1.0, out=w)
                g[kf:] *= w
            g *= amp[:kn]
            # a reduction across rows adds them in order: the same sum as one at a time
            np.add.reduce(g, axis=0, out=out[sl])
        return out


# -------------------------------------------------------------------------- ray casting


@dataclass
class _Hits:
    t: np.ndarray  # HxW float32 depth (camera z), inf = none
    pid: np.ndarray  # HxW int32, -1 = none


class _Caster:
    """Ray casting of a primitive set from one pinhole camera (rays have z = 1, so t = z)."""

    EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7),
                      (0, 4), (1, 5), (2, 6), (3, 7)])
    SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)

    def __init__(self, calib: StereoCalib):
        self.calib = calib
        self.W, self.H = calib.width, calib.height
        self.dx = ((np.arange(self.W) - calib.cx) / calib.fx).astype(np.float32)
        self.dy = ((np.arange(self.H) - calib.cy) / calib.fy).astype(np.float32)
        self._flat: tuple[np.ndarray, np.ndarray] | None = None

    def _flat_rays(self):
        """Per-pixel dx, dy in flat image order (the same values as ``dx``, ``dy``)."""
        if self._flat is None:
            self._flat = (np.tile(self.dx, self.H), np.repeat(self.dy, self.W))
        return self._flat

    def windows(self, prims: Primitives, cam_from_w: np.ndarray):
        """Screen window (v0, v1, u0, u1) per primitive (None when it cannot be seen) and the
        nearest depth any of its points can have (a bound from its bounding box)."""
        P = len(prims)
        c = self.calib
        full = (0, self.H, 0, self.W)
        out = [full] * P
        zmin = np.full(P, _NEAR)
        bounded = ~np.isin(prims.kind, (PLANE, INNER_CYL, INNER_BOX))
        bi = np.nonzero(bounded)[0]
        if len(bi) == 0:
            return out, zmin
        local = self.SIGNS[None] * prims.size[bi, None, :]  # (n, 8, 3)
        w = np.einsum("nij,nkj->nki", prims.rot[bi], local) + prims.center[bi, None, :]
        cam = w @ cam_from_w[:3, :3].T + cam_from_w[:3, 3]
        z = cam[..., 2]
        a, b = cam[:, self.EDGES[:, 0]], cam[:, self.EDGES[:, 1]]
        za, zb = a[..., 2], b[..., 2]
        cross = ((za - _NEAR) * (zb - _NEAR) < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, (_NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
        ip = a + s[..., None] * (b - a)
        pts = np.concatenate([cam, ip], axis=1)  # (n, 20, 3)
        ok = np.concatenate([z > _NEAR, cross], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            zz = np.where(ok, np.maximum(pts[..., 2], _NEAR), 1.0)
            u = c.fx * pts[..., 0] / zz + c.cx
            v = c.fy * pts[..., 1] / zz + c.cy
        big = 1e9
        u = np.clip(u, -big, big)
        v = np.clip(v, -big, big)
        umin = np.where(ok, u, big).min(1)
        umax = np.where(ok, u, -big).max(1)
        vmin = np.where(ok, v, big).min(1)
        vmax = np.where(ok, v, -big).max(1)
        any_ok = ok.any(1)
        zmin[bi] = np.maximum(np.where(ok, pts[..., 2], np.inf).min(1), _NEAR)
        u0 = np.clip(np.floor(umin) - 1, 0, self.W).astype(int)
        u1 = np.clip(np.ceil(umax) + 2, 0, self.W).astype(int)
        v0 = np.clip(np.floor(vmin) - 1, 0, self.H).astype(int)
        v1 = np.clip(np.ceil(vmax) + 2, 0, self.H).astype(int)
        for j, i in enumerate(bi):
            if not any_ok[j] or u1[j] <= u0[j] or v1[j] <= v0[j]:
                out[i] = None
            else:
                out[i] = (v0[j], v1[j], u0[j], u1[j])
        return out, zmin

    def cast(self, prims: Primitives, cam_from_w: np.ndarray) -> _Hits:
        H, W = self.H, self.W
        t = np.full((H, W), np.inf, np.float32)
        pid = np.full((H, W), -1, np.int32)
        w_from_cam = invert(cam_from_w)
        wins, zmin = self.windows(prims, cam_from_w)
        kinds = prims.kind
        # bounded primitives near to far in their screen windows (a window band already nearer
        # everywhere is skipped), then planes in the part of the image below their horizon,
        # then enclosures (room, backdrop) only where nothing nearer was hit
        bounded = [i for i in range(len(prims)) if kinds[i] in (BOX, CYL, SPHERE)
                   and wins[i] is not None]
        bounded.sort(key=lambda i: zmin[i])
        order = (bounded + [i for i in range(len(prims)) if kinds[i] == PLANE]
                 + [i for i in range(len(prims)) if kinds[i] in (INNER_BOX, INNER_CYL)])
        # local_from_cam of every primitive: rot^T (w_from_cam - c)
        Rlc = np.einsum("nji,jk->nik", prims.rot, w_from_cam[:3, :3])
        olc = np.einsum("nji,nj->ni", prims.rot, w_from_cam[:3, 3] - prims.center)
        Rlc32, olc32, size32 = (a.astype(np.float32) for a in (Rlc, olc, prims.size))
        small: list[tuple[int, tuple]] = []
        n_small = 0
        du_full, dv_full = self._flat_rays()
        for i in order:
            k = kinds[i]
            if k in (BOX, CYL, SPHERE):
                v0, v1, u0, u1 = wins[i]
                area = (v1 - v0) * (u1 - u0)
                if area <= _SMALL:
                    # small windows are batched (fewer calls); hidden ones skipped first
                    if t[v0:v1, u0:u1].max() >= zmin[i]:
                        small.append((i, wins[i]))
                        n_small += area
                    if n_small >= _CHUNK:
                        self._cast_batch(small, kinds, Rlc32, olc32, size32, t, pid)
                        small, n_small = [], 0
                    continue
            if small:
                self._cast_batch(small, kinds, Rlc32, olc32, size32, t, pid)
                small, n_small = [], 0
            R, R32, o, size = Rlc[i], Rlc32[i], olc32[i], size32[i]
            if k in (INNER_BOX, INNER_CYL):
                # the enclosure is nowhere nearer than reach (the camera is inside it)
                reach = _enclosure_reach(k, o, size)
                cand = t > np.float32(reach)
                if k == INNER_CYL:
                    cand &= t > self._cyl_exit_bound(R32, o, size)
                flat = np.flatnonzero(cand)
                if len(flat) == 0:
                    continue
                for a in range(0, len(flat), _CHUNK):
                    fl = flat[a:a + _CHUNK]
                    dxs, dys = du_full[fl], dv_full[fl]
                    dl = [R32[m, 0] * dxs + (R32[m, 1] * dys + R32[m, 2]) for m in range(3)]
                    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                        if k == INNER_BOX:
                            th = _ray_box(o, size, dl, True)
                        else:
                            th = _ray_cyl(o, size[0], size[2], dl, True)
                        tf = t.reshape(-1)
                        hit = th < tf[fl]
                        hit &= th > _NEAR
                    sel = fl[hit]
                    tf[sel] = th[hit]
                    pid.reshape(-1)[sel] = i
                continue
            win = self._plane_window(R, o) if k == PLANE else wins[i]
            if win is None:
                continue
            for v0, v1, u0, u1 in _bands(win):
                tw = t[v0:v1, u0:u1]
                if k != PLANE and tw.max() < zmin[i]:
                    continue  # hidden behind what is already drawn
                self._cast_window(i, k, R32, o, size, tw, pid[v0:v1, u0:u1], v0, v1, u0, u1)
        if small:
            self._cast_batch(small, kinds, Rlc32, olc32, size32, t, pid)
        return _Hits(t, pid)

    def _cyl_exit_bound(self, R32, o, size):
        """Per pixel, a depth below which the ray from o (inside the capped cylinder) cannot
        leave it: the nearer of the cap plane it heads for and the side wall's nearest
        possible distance (radius minus the axis offset, over the longest ray), with a
        margin far above float32 rounding. Pixels already nearer skip the exact test."""
        r, hh = float(size[0]), float(size[2])
        o0, o1, o2 = (float(v) for v in o)
        d2 = 1.0 + max(self.dx[0] ** 2, self.dx[-1] ** 2) + max(self.dy[0] ** 2, self.dy[-1] ** 2)
        side = (r - math.hypot(o0, o1)) / math.sqrt(float(d2))
        dz = (R32[2, 0] * self.dx)[None, :] + (R32[2, 1] * self.dy + R32[2, 2])[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            cap = np.where(dz < 0, np.float32(-hh - o2), np.float32(hh - o2))
            cap /= dz
        np.clip(cap, -np.inf, np.float32(side), out=cap)
        cap *= np.float32(0.999)
        return cap

    def _cast_batch(self, items, kinds, Rlc, olc, size, t, pid):
        """Hit-test many small windows at once: (pixel, primitive) pairs with per-pair
        parameters, nearest hit per pixel by a scatter-min."""
        W = self.W
        flat = np.concatenate([(np.arange(v0, v1, dtype=np.int64)[:, None] * W
                                + np.arange(u0, u1)).ravel() for _, (v0, v1, u0, u1) in items])
        ids = np.repeat(np.array([i for i, _ in items], np.int64),
                        [(w[1] - w[0]) * (w[3] - w[2]) for _, w in items])
        du, dv = _ray_grid(self.calib)
        dx, dy = du[flat], dv[flat]
        th = np.full(len(flat), np.inf, np.float32)
        pk = kinds[ids]
        for k in (BOX, CYL, SPHERE):
            sel = np.nonzero(pk == k)[0]
            if len(sel) == 0:
                continue
            j = ids[sel]
            R, o, h = Rlc[j], olc[j], size[j]
            x, y = dx[sel], dy[sel]
            dl = [R[:, m, 0] * x + R[:, m, 1] * y + R[:, m, 2] for m in range(3)]
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                if k == BOX:
                    th[sel] = _ray_box(o, h, dl, False)
                elif k == SPHERE:
                    th[sel] = _ray_sphere(o, h[:, 0], dl)
                else:
                    th[sel] = _ray_cyl(o, h[:, 0], h[:, 2], dl, False)
        tf, pf = t.reshape(-1), pid.reshape(-1)
        ok = th > _NEAR
        ok &= th < tf[flat]
        flat, th, ids = flat[ok], th[ok], ids[ok]
        np.minimum.at(tf, flat, th)
        won = th == tf[flat]
        pf[flat[won]] = ids[won]

    def _cast_window(self, i, k, R32, o, size, tw, pw, v0, v1, u0, u1):
        """Hit-test primitive i over one window; nearer hits update depth tw and id pw."""
        dxw, dyw = self.dx[u0:u1], self.dy[v0:v1]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if k == PLANE:
                dz = (R32[2, 0] * dxw)[None, :] + (R32[2, 1] * dyw + R32[2, 2])[:, None]
                th = np.divide(-o[2], dz)
            else:
                dl = [(R32[m, 0] * dxw)[None, :] + (R32[m, 1] * dyw + R32[m, 2])[:, None]
                      for m in range(3)]
                if k == BOX:
                    th = _ray_box(o, size, dl, False)
                elif k == SPHERE:
                    th = _ray_sphere(o, size[0], dl)
                else:
                    th = _ray_cyl(o, size[0], size[2], dl, False)
            hit = th < tw
            hit &= th > _NEAR
        np.copyto(tw, th, where=hit)
        np.copyto(pw, np.int32(i), where=hit)

    def _plane_window(self, R, o):
        """Rows/columns whose rays head towards the plane z = 0 (local) from the camera side."""
        a, b, c = (float(v) for v in R[2])
        side = 1.0 if o[2] > 0 else -1.0  # rays must have dz of the opposite sign to o_z
        a, b, c = a * side, b * side, c * side
        rowmin = min(a * self.dx[0], a * self.dx[-1]) + b * self.dy + c
        colmin = min(b * self.dy[0], b * self.dy[-1]) + a * self.dx + c
        rows = np.nonzero(rowmin < 0)[0]
        cols = np.nonzero(colmin < 0)[0]
        if len(rows) == 0 or len(cols) == 0:
            return None
        return rows[0], rows[-1] + 1, cols[0], cols[-1] + 1


def _bands(win):
    """Split a screen window into row bands of at most about _CHUNK pixels."""
    v0, v1, u0, u1 = win
    rows = max(1, _CHUNK // max(1, u1 - u0))
    for a in range(v0, v1, rows):
        yield a, min(a + rows, v1), u0, u1


def _enclosure_reach(kind, o, size) -> float:
    """A depth below which no ray from local point o (inside) can hit the enclosure's walls:
    the distance from o to the nearest wall (depth <= distance along the ray)."""
    if kind == INNER_BOX:
        d = float(np.min(size - np.abs(o)))
    else:
        d = min(float(size[0]) - math.hypot(float(o[0]), float(o[1])),
                float(size[2]) - abs(float(o[2])))
    return max(d * 0.999, 0.0)


def _ray_box(o, h, dl, inner):
    """Box |p_k| <= h_k (local); o and h are one primitive's (3,) or per ray (n, 3)."""
    tn = tf = None
    for k in range(3):
        # A ray exactly parallel to a slab (component 0) would give inf - inf = NaN below and
        # lose the hit; a tiny component keeps every bound finite with the same answer.
        inv = np.float32(1.0) / np.where(dl[k] == 0, np.float32(1e-20), dl[k])
        mid = inv * (-o[..., k])
        half = np.abs(inv)
        half *= h[..., k]
        lo = mid - half
        mid += half
        if tn is None:
            tn, tf = lo, mid
        else:
            np.maximum(tn, lo, out=tn)
            np.minimum(tf, mid, out=tf)
    if inner:
        return tf
    tn[tn > tf] = np.inf
    return tn


def _ray_sphere(o, r, dl):
    """Sphere of radius r at the local origin (o, r per primitive or per ray).

    Solved from the ray's closest approach to the centre, which keeps float32 exact to a few
    micrometres where the textbook discriminant b^2 - ac cancels catastrophically."""
    a = dl[0] * dl[0] + dl[1] * dl[1] + dl[2] * dl[2]
    tc = dl[0] * o[..., 0] + dl[1] * o[..., 1] + dl[2] * o[..., 2]
    tc /= a
    np.negative(tc, out=tc)
    h2 = r * r - (o[..., 0] + tc * dl[0]) ** 2 - (o[..., 1] + tc * dl[1]) ** 2 \
        - (o[..., 2] + tc * dl[2]) ** 2
    ok = h2 >= 0
    np.clip(h2, 0, np.inf, out=h2)  # clip: faster than maximum with a scalar
    h2 /= a
    tc -= np.sqrt(h2, out=h2)
    return np.where(ok, tc, np.float32(np.inf))


def _ray_cyl(o, r, hh, dl, inner):
    """Capped cylinder along local z; ``inner``: the camera is inside, take the exit.
    o, r, hh are one primitive's or per ray. The side is solved from the closest approach
    to the axis (see :func:`_ray_sphere`)."""
    o0, o1, o2 = o[..., 0], o[..., 1], o[..., 2]
    a = dl[0] * dl[0] + dl[1] * dl[1]
    tc = dl[0] * o0 + dl[1] * o1
    tc /= a
    np.negative(tc, out=tc)
    h2 = r * r - (o0 + tc * dl[0]) ** 2 - (o1 + tc * dl[1]) ** 2
    ok = h2 >= 0
    np.clip(h2, 0, np.inf, out=h2)  # clip: faster than maximum with a scalar
    h2 /= a
    sq = np.sqrt(h2, out=h2)
    ts = tc + sq if inner else tc - sq
    zs = dl[2] * ts
    zs += o2
    ok &= np.abs(zs, out=zs) <= hh
    out = np.where(ok, ts, np.float32(np.inf))
    # caps z = +-hh inside the disc; from outside only the cap facing the camera can be hit
    if inner:
        caps = ((hh, None), (-hh, None))
    elif np.ndim(o2) == 0:
        caps = ((hh, None),) if o2 > hh else ((-hh, None),) if o2 < -hh else ()
    else:
        caps = ((hh, o2 > hh), (-hh, o2 < -hh))
    dz = dl[2]
    for zc, facing in caps:
        tc = (zc - o2) / dz
        px = tc * dl[0]
        px += o0
        py = tc * dl[1]
        py += o1
        px *= px
        py *= py
        px += py
        inside = px <= r * r
        inside &= tc > _NEAR
        if facing is not None:
            inside &= facing
        np.minimum(out, tc, out=out, where=inside)
    return out


# ------------------------------------------------------------------------------ shading


@dataclass
class _Light:
    direction: np.ndarray  # unit, W, towards the light
    ambient: float
    diffuse: float


def _shade(scene: SyntheticScene, prims: Primitives, hits: _Hits, w_from_cam, calib,
           rig_centre_w, light: _Light, texture: _Texture) -> np.ndarray:
    """Linear RGB (float32, 0..255) of the hits, as ``(colours n x 3, order)``: colours are in
    primitive order, ``order`` gives each one's flat pixel index.

    Pixels are processed in primitive order (one sort), so every per-primitive step works on
    contiguous slices; primitives are ranked by their main surface pattern first, so the
    texture blocks rarely mix patterns. The caller scatters the final 8-bit pixels back to
    image order.
    """
    H, W = hits.t.shape
    n = H * W
    P = len(prims)
    pid = hits.pid.reshape(-1)
    pat0 = scene.materials.pattern[prims.face_mat[:, 0]]
    prim_order = np.lexsort((np.arange(P), pat0))
    rank = np.empty(P, np.int16 if P < 32768 else np.int32)
    rank[prim_order] = np.arange(P)
    key = rank[pid]
    order = np.argsort(key, kind="stable")  # radix sort for 16-bit keys
    counts_r = np.bincount(key, minlength=P)
    starts_r = np.concatenate([[0], np.cumsum(counts_r)])
    counts = np.empty(P, np.int64)
    counts[prim_order] = counts_r
    starts = starts_r[rank]  # first sorted position of each primitive id
    t = hits.t.reshape(-1)[order]
    du_full, dv_full = _ray_grid(calib)
    du, dv = du_full[order], dv_full[order]
    R = w_from_cam[:3, :3].astype(np.float32)
    org = w_from_cam[:3, 3].astype(np.float32)
    X, Y, Z = (np.empty(n, np.float32) for _ in range(3))
    for a0 in range(0, n, _CHUNK):
        # world points: P_j = t * (R_j0 u + R_j1 v + R_j2) + o_j
        sl = slice(a0, min(a0 + _CHUNK, n))
        u, v, ts = du[sl], dv[sl], t[sl]
        for P, j in ((X, 0), (Y, 1), (Z, 2)):
            d = R[j, 0] * u
            d += R[j, 1] * v
            d += R[j, 2]
            d *= ts
            d += org[j]
            P[sl] = d
    shade = np.empty(n, np.float32)
    cosang = np.empty(n, np.float32)
    mat = np.empty(n, np.int16)
    ca = np.zeros(n, np.float32)  # in-face coordinates (m)
    cb = np.zeros(n, np.float32)
    L = light.direction.astype(np.float32)
    rig = rig_centre_w.astype(np.float32)
    rot, cen = prims.rot.astype(np.float32), prims.center.astype(np.float32)
    size = prims.size.astype(np.float32)
    # large primitives one by one on contiguous slices (scalar parameters); the many small
    # ones batched per kind with per-pixel parameters, to keep the call count low
    small = counts < _SMALL
    for i in np.nonzero(counts >= _SMALL)[0]:
        end = starts[i] + counts[i]
        for a0 in range(starts[i], end, _CHUNK):
            sl = slice(a0, min(a0 + _CHUNK, end))
            _shade_primitive(prims.kind[i], rot[i], cen[i], size[i], prims.face_mat[i],
                             X[sl], Y[sl], Z[sl], rig, L, light, shade[sl], cosang[sl], mat[sl],
                             ca[sl], cb[sl])
    if small.any():
        code = np.where(small & (counts > 0), prims.kind, -1).astype(np.int8)
        pid_sorted = pid[order]
        code_sorted = code[pid_sorted]
        for k in np.unique(code[code >= 0]):
            idx = np.nonzero(code_sorted == k)[0]
            ids = pid_sorted[idx]
            outs = [np.empty(len(idx), a.dtype) for a in (shade, cosang, mat, ca, cb)]
            _shade_primitive(k, rot[ids], cen[ids], size[ids], prims.face_mat[ids],
                             X[idx], Y[idx], Z[idx], rig, L, light, *outs)
            for dst, src in zip((shade, cosang, mat, ca, cb), outs, strict=True):
                dst[idx] = src
    M = scene.materials
    rgb_t = np.ascontiguousarray(M.rgb.T)
    out = np.empty((n, 3), np.float32)
    for a in range(0, n, _CHUNK):
        sl = slice(a, min(a + _CHUNK, n))
        m = mat[sl]
        # pixel footprint (m) from depth and the obliquity seen from the rig centre: the same
        # value for a surface point in both eyes, so both eyes get the same texture
        cs = np.clip(cosang[sl], 0.15, 1.0)
        fp = t[sl] * np.float32(1.0 / calib.fx)
        fp /= cs
        x, y, z = X[sl], Y[sl], Z[sl]
        noise = texture(x, y, z, M.noise_scale[m], fp)
        # channels first (3 x pixels): per-pixel factors broadcast along long rows, which
        # is several times faster than along rows of 3
        rgb = np.empty((3, len(m)), np.float32)
        for ch in range(3):
            np.take(rgb_t[ch], m, out=rgb[ch])
        pat = M.pattern[m]
        cuts = np.flatnonzero(pat[1:] != pat[:-1]) + 1
        if len(cuts) <= 32:  # the usual case in primitive order: a few constant runs
            ca_s, cb_s = ca[sl], cb[sl]
            edges = [0, *cuts.tolist(), len(pat)]
            for r0, r1 in zip(edges[:-1], edges[1:], strict=True):
                pk = pat[r0]
                if pk == PAT_NONE:
                    continue
                r = slice(r0, r1)
                res = _pattern(pk, rgb[:, r], ca_s[r], cb_s[r], x[r], y[r], z[r], fp[r], scene)
                if r1 - r0 == len(pat):
                    rgb = res
                else:
                    rgb[:, r] = res
        else:
            for pk in np.nonzero(np.bincount(pat, minlength=8))[0]:
                if pk == PAT_NONE:
                    continue
                idx = np.nonzero(pat == pk)[0]
                rgb[:, idx] = _pattern(pk, rgb[:, idx], ca[sl][idx], cb[sl][idx], x[idx], y[idx],
                                    z[idx], fp[idx], scene)
        noise *= M.noise_amp[m]
        noise += 1.0
        noise *= shade[sl]
        rgb *= noise
        out[sl] = rgb.T
    return out, order


_CHUNK = 32768
"""Pixels per block in the renderer's inner loops: small enough to stay in cache."""

_RAY_GRIDS: dict = {}


def _ray_grid(calib):
    """Flat per-pixel (x/z, y/z) of the camera rays, cached per calibration."""
    g = _RAY_GRIDS.get(calib)
    if g is None:
        H, W = calib.height, calib.width
        du = (np.arange(W, dtype=np.float32) - np.float32(calib.cx)) / np.float32(calib.fx)
        dv = (np.arange(H, dtype=np.float32) - np.float32(calib.cy)) / np.float32(calib.fy)
        g = (np.tile(du, H), np.repeat(dv, W))
        if len(_RAY_GRIDS) > 8:
            _RAY_GRIDS.clear()
        _RAY_GRIDS[calib] = g
    return g


_SMALL = 2048
"""Primitives with fewer pixels than this are shaded together (batched per kind)."""


def _pick(table, index):
    """table[index] for one primitive's table (1D) or per-pixel tables (n x m)."""
    if table.ndim == 1:
        return table[index]
    return np.take_along_axis(table, np.asarray(index)[:, None], 1)[:, 0]


def _shade_primitive(k, Ri, c, h, fm, X, Y, Z, rig, L, light, shade, cosang, mat, ca, cb):
    """Normal, light, obliquity, material and in-face coordinates of pixels of kind ``k``.

    ``Ri`` (W_from_local), ``c``, ``h`` (size) and ``fm`` (face materials) are one
    primitive's (3x3, 3, 3, 6) or per pixel (n x ...); the last five arguments are outputs.
    """
    cx, cy, cz = c[..., 0], c[..., 1], c[..., 2]
    gx, gy, gz = X - cx, Y - cy, Z - cz
    if k == PLANE:  # patterns use world x, y directly; constant normal
        mat[:] = _pick(fm, np.zeros(len(X), np.int64)) if fm.ndim > 1 else fm[0]
        nrm = (Ri[..., 0, 2], Ri[..., 1, 2], Ri[..., 2, 2])
    elif k == SPHERE:
        inv = np.float32(1.0) / h[..., 0]
        nrm = (gx * inv, gy * inv, gz * inv)
        mat[:] = _pick(fm, np.zeros(len(X), np.int64)) if fm.ndim > 1 else fm[0]
    else:
        # local = R^T (P - c)
        p = [Ri[..., 0, m] * gx + Ri[..., 1, m] * gy + Ri[..., 2, m] * gz for m in range(3)]
        if k in (BOX, INNER_BOX):
            h0, h1, h2 = h[..., 0], h[..., 1], h[..., 2]
            ax0 = np.abs(p[0]) / h0
            ax1 = np.abs(p[1]) / h1
            ax2 = np.abs(p[2]) / h2
            is0 = (ax0 >= ax1) & (ax0 >= ax2)
            is2 = ~is0 & (ax2 >= ax1)
            is1 = ~(is0 | is2)
            pa = np.where(is0, p[0], np.where(is2, p[2], p[1]))
            pos = pa > 0
            if fm.ndim == 1:
                # one primitive: face index 2 axis + positive side (uint8), material and
                # signed normal looked up per face (the values the selects would give)
                face = np.add(is1, is1, dtype=np.uint8)
                face += is2 * np.uint8(4)
                face += pos
                np.take(fm, face, out=mat)
                sg = np.array([-1.0, 1.0] * 3, np.float32)
                if k == INNER_BOX:
                    sg = -sg
                nrm = tuple(np.take(Ri[j, [0, 0, 1, 1, 2, 2]] * sg, face) for j in range(3))
            else:
                ax = is1.astype(np.int64) + 2 * is2
                mat[:] = _pick(fm, 2 * ax + pos)
                sgn = np.where(pos, np.float32(1.0), np.float32(-1.0))
                if k == INNER_BOX:
                    sgn = -sgn
                nrm = tuple(np.where(is0, Ri[..., j, 0],
                                     np.where(is2, Ri[..., j, 2], Ri[..., j, 1])) * sgn
                            for j in range(3))
            # vertical faces: (along the face, height above the bottom); top/bottom: (x, y)
            ca[:] = np.where(is0, p[1] + h1, p[0] + h0)
            cb[:] = np.where(is2, p[1] + h1, p[2] + h2)
        else:  # cylinders
            r, hh = h[..., 0], h[..., 2]
            rad = np.sqrt(p[0] * p[0] + p[1] * p[1])
            cap = np.abs(np.abs(p[2]) - hh) < np.abs(rad - r)
            mat[:] = _pick(fm, cap.astype(np.int64))
            inv = np.float32(1.0) / np.clip(rad, np.float32(1e-6), np.float32(np.inf))
            side = ~cap
            n0 = p[0] * inv * side
            n1 = p[1] * inv * side
            n2 = np.sign(p[2]) * cap
            if k == INNER_CYL:
                n0, n1, n2 = -n0, -n1, -n2
            nrm = tuple(Ri[..., j, 0] * n0 + Ri[..., j, 1] * n1 + Ri[..., j, 2] * n2
                        for j in range(3))
            ca[:] = np.where(cap, p[0], np.arctan2(p[1], p[0]) * r)
            cb[:] = np.where(cap, p[1], p[2] + hh)
    lam = nrm[0] * L[0] + nrm[1] * L[1] + nrm[2] * L[2]
    shade[:] = np.float32(light.ambient) + np.float32(light.diffuse) * np.clip(lam, 0, np.inf)
    gx += cx - rig[0]
    gy += cy - rig[1]
    gz += cz - rig[2]
    dist = np.sqrt(gx * gx + gy * gy + gz * gz)
    cosang[:] = np.abs(gx * nrm[0] + gy * nrm[1] + gz * nrm[2]) / np.clip(dist, 1e-6, np.inf)


def _pattern(pk, base, a, b, X, Y, Z, fp, scene):
    """Surface pattern over base colours ``base`` (3 x n, channels first) at in-face
    coordinates (a, b), world points (X, Y, Z) and pixel footprints fp; returns 3 x n."""
    if pk == PAT_WINDOWS:
        wa = _periodic_band(a - 1.6, 3.2, 1.7, fp)
        wb = _periodic_band(b - 1.75, 3.5, 1.7, fp) * np.clip((b - 1.2) / (2 * fp) + 0.5, 0.0, 1.0)
        win = wa * wb
        tint = 50.0 * _cell_hash(np.floor(a / 3.2), np.floor(b / 3.5))
        frame = 0.25 * _periodic_band(b - 1.75 + 0.9, 3.5, 0.12, fp) * wa
        keep = 1 - frame
        out = base * (1 - win)
        glass = np.empty_like(tint)
        for ch, g0 in enumerate((55.0, 70.0, 95.0)):
            # base (1 - win) + glass win, darkened by the frame
            np.add(np.float32(g0), tint, out=glass)
            glass *= win
            out[ch] += glass
        out *= keep
        return out
    if pk == PAT_BRICKS:
        row_h, brick_w = 0.3, 0.6
        row = np.floor(b / row_h)
        a2 = a + 0.5 * brick_w * (row % 2)
        mortar_h = _periodic_band(b, row_h, 0.04, fp)
        mortar_v = _periodic_band(a2, brick_w, 0.04, fp)
        mortar = np.maximum(mortar_h, mortar_v)
        var = _cell_hash(np.floor(a2 / brick_w), row) - 0.5
        var *= np.clip(2.0 - fp * (8.0 / row_h), 0.0, 1.0)  # fade where a brick is < 4 px
        out = base * (1.0 + 0.35 * var)
        out *= 1 - mortar
        out += np.float32(200.0) * mortar
        return out
    if pk == PAT_PLANKS:
        gap = _periodic_band(a, 0.2, 0.012, fp)
        var = _cell_hash(np.floor(a / 0.2), np.floor(b / 1.7 + 0.37 * np.floor(a / 0.2))) - 0.5
        var *= np.clip(2.0 - fp * 40.0, 0.0, 1.0)
        return base * ((1.0 + 0.4 * var) * (1 - 0.6 * gap))
    if pk == PAT_TILES:
        t = np.maximum(_periodic_band(a, 0.6, 0.03, fp), _periodic_band(b, 0.6, 0.03, fp))
        return base * (1 - 0.35 * t)
    if pk == PAT_SKY:
        elev = np.clip((Z - 15.0) / 120.0, 0.0, 1.0)
        hill_h = 12.0 + 14.0 * np.sin(a / 57.0) ** 2 + 5.0 * np.sin(a / 13.0 + 1.0) ** 2
        k = np.clip((hill_h - Z) / (2 * fp) + 0.5, 0.0, 1.0)
        out = base * k
        low, high = 1 - elev, 1 - k
        for ch, (c0, c1) in enumerate(((120.0, 60.0), (165.0, 105.0), (225.0, 200.0))):
            # hills over a sky graded from c0 at the horizon to c1 overhead
            sky = np.float32(c0) * low
            sky += np.float32(c1) * elev
            sky *= high
            out[ch] += sky
        return out
    if pk == PAT_GROUND and scene.road is not None:
        road = scene.road
        lat = road.lateral_fast(X, Y)
        alat = np.abs(lat)
        # regions: asphalt | sidewalk (tiled) | grass, box-filtered at the borders
        on_walk = _smooth_band(alat - 0.5 * (road.kerb + road.sidewalk),
                               0.5 * (road.sidewalk - road.kerb), fp)
        on_grass = np.clip((alat - road.sidewalk) / (2 * fp) + 0.5, 0, 1)
        col = np.empty((3, len(X)), np.float32)
        col[:] = _ASPHALT[:, None]
        sel = np.nonzero(on_walk + on_grass > 0)[0]
        if len(sel):
            w, gr = on_walk[sel], on_grass[sel]
            tiles = 1 - 0.3 * np.maximum(_periodic_band(X[sel], 0.6, 0.03, fp[sel]),
                                         _periodic_band(Y[sel], 0.6, 0.03, fp[sel]))
            rest = 1 - w - gr
            tw = tiles * w
            for ch in range(3):
                col[ch, sel] = (_ASPHALT[ch] * rest + _SIDEWALK[ch] * tw + _GRASS[ch] * gr)
        # markings: dashed centre line, solid edge lines
        sel = np.nonzero((alat < 0.075 + 2 * fp)
                         | (np.abs(alat - road.lane_edge) < 0.075 + 2 * fp))[0]
        if len(sel):
            la, f = lat[sel], fp[sel]
            dash = _periodic_band(Y[sel] - 4.5, 9.0, 3.0, f)
            mark = np.maximum(_smooth_band(la, 0.075, f) * dash,
                              _smooth_band(np.abs(la) - road.lane_edge, 0.075, f))
            for ch in range(3):
                col[ch, sel] = col[ch, sel] * (1 - mark) + _MARKING[ch] * mark
        return col
    return base


# ------------------------------------------------------------------------------ worlds


@dataclass
class _DynamicObject:
    """Rigid parts (in the object's frame) moved by ``pose(t) -> W_from_object``."""

    parts: Primitives
    pose: object  # callable t -> 4x4


class _World:
    """A generated scene plus its camera trajectory and moving objects (internal frame W)."""

    def __init__(self, scene_name: str, seed: int, frames: int, fps: float, dynamic: bool):
        self.seed = seed
        self.rng = np.random.default_rng([seed, 1])
        self.frames, self.fps = frames, fps
        self.duration = max(frames - 1, 0) / fps
        self.mt = _MaterialTable()
        self.b = _Builder()
        self.dyn: list[_DynamicObject] = []
        self.road: Road | None = None
        if scene_name == "street":
            self._street(dynamic)
        else:
            self._handheld(dynamic)
        self.statics = self.b.build()
        self.materials = self.mt.build()

    # -------------------------------------------------------------------- street
    def _street(self, dynamic: bool):
        rng, mt, b = self.rng, self.mt, self.b
        self.light = _Light(np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82]),
                            0.55, 0.5)
        self.road = road = Road(amps=(float(rng.uniform(12, 22)), float(rng.uniform(2, 5))),
                                lengths=(float(rng.uniform(350, 550)), float(rng.uniform(90, 160))),
                                phases=(float(rng.uniform(0, 2 * np.pi)),
                                        float(rng.uniform(0, 2 * np.pi))))
        speed = float(rng.uniform(8.0, 12.0))
        self.speed = speed
        # The world is generated for a length rounded up to whole 500 m blocks, each kind of
        # object from its own random stream, so sequences of different lengths share their
        # frames: frame i of a 20-frame and of a 200-frame sequence are the same bytes.
        length = _STREET_BLOCK * math.ceil((speed * self.duration * 1.15 + 20.0) / _STREET_BLOCK)
        t_max = (length - 20.0) / (speed * 1.15)
        self.table = road.arc_table(-120.0, length + 400.0)
        self.s0 = 100.0  # arc length of the start (the table starts 120 m behind y = 0)
        self.lat_ego = 1.75
        self.cam_height = 1.65
        self.wobble = rng.uniform(0, 2 * np.pi, 4)

        ground = mt.add("ground", _ASPHALT.tolist(), 0.22, 1.0, PAT_GROUND)
        back = mt.add("backdrop", [88, 108, 84], 0.35, 0.04, PAT_SKY)
        facades = [mt.add("facade_windows_a", [176, 150, 122], 0.2, 1.0, PAT_WINDOWS),
                   mt.add("facade_windows_b", [150, 160, 170], 0.18, 1.4, PAT_WINDOWS),
                   mt.add("facade_bricks", [150, 76, 56], 0.18, 1.0, PAT_BRICKS),
                   mt.add("facade_plain", [212, 206, 190], 0.04, 0.6, PAT_NONE),
                   mt.add("facade_concrete", [140, 138, 132], 0.35, 1.8, PAT_NONE)]
        roof = mt.add("roof", [96, 84, 80], 0.3, 1.0)
        metal = mt.add("pole", [120, 124, 130], 0.15, 3.0)
        bark = mt.add("bark", [96, 70, 48], 0.35, 4.0)
        leaves = mt.add("leaves", [64, 110, 48], 0.5, 2.5)
        car_cols = [mt.add(f"car_{i}", c, 0.12, 2.0) for i, c in enumerate(
            ([170, 30, 30], [30, 60, 150], [200, 200, 205], [40, 40, 45], [210, 170, 40],
             [60, 120, 90]))]
        glass = mt.add("car_glass", [40, 50, 60], 0.1, 2.0)
        deco = [mt.add("deco_a", [200, 120, 60], 0.45, 2.0), mt.add("deco_b", [90, 150, 190],
                                                                    0.45, 2.0)]
        column = mt.add("column", [220, 190, 120], 0.3, 1.0, PAT_BRICKS)

        # ground plane and backdrop, sized to hold the drive
        b.add(PLANE, (0, 0, 0), (0, 0, 0), ground)
        s_end = self.s0 + length
        p_a, _ = road.frame_at(np.array([self.s0 - 60.0, s_end + 250.0]), 0.0, self.table)
        mid = p_a.mean(0)
        radius = max(280.0, 0.5 * float(np.linalg.norm(p_a[1] - p_a[0])) + 250.0)
        # the backdrop's floor lies below the ground plane, hidden by it
        b.add(INNER_CYL, (mid[0], mid[1], 149.0), (radius, radius, 150.0),
              [back, back, back, back, back, back])
        self.extent = (float(min(p_a[:, 0]) - 60), float(max(p_a[:, 0]) + 60),
                       float(p_a[0, 1]), float(p_a[1, 1]))

        def place(s, lat, z, yaw_off=0.0):
            pos, psi = road.frame_at(np.array([s]), lat, self.table)
            return np.array([pos[0, 0], pos[0, 1], z]), -float(psi[0]) + yaw_off

        def stream(kind, side):
            return np.random.default_rng([self.seed, 100 + 10 * kind + (side > 0)])

        for side in (-1.0, 1.0):
            # buildings: a row of boxes with gaps, facing the road
            rng = stream(0, side)
            s = self.s0 - 50.0 + rng.uniform(0, 8)
            while s < s_end + 200.0:
                w = rng.uniform(8, 24)
                d = rng.uniform(8, 16)
                h = rng.uniform(6, 26)
                setback = road.sidewalk + 1.0 + rng.uniform(0, 3)
                c, yaw = place(s + w / 2, side * (setback + d / 2), h / 2)
                fac = facades[int(rng.integers(len(facades)))]
                mats = [fac, fac, fac, fac, roof, roof]
                b.box(c, (w / 2, d / 2, h / 2), mats, yaw=yaw + np.pi / 2)
                s += w + (rng.uniform(2, 10) if rng.random() < 0.45 else rng.uniform(0.3, 1))
            # poles
            rng = stream(1, side)
            s = self.s0 - 30.0 + rng.uniform(0, 10)
            while s < s_end + 150.0:
                hgt = rng.uniform(5, 8)
                r = rng.uniform(0.07, 0.13)
                c, _ = place(s, side * (road.kerb + 0.4), hgt / 2)
                b.cylinder(c, r, hgt / 2, [metal, metal])
                if rng.random() < 0.5:
                    b.sphere(c + np.array([0, 0, hgt / 2 + 0.2]), 0.25, metal)
                s += rng.uniform(14, 26)
            # trees on the sidewalk
            rng = stream(2, side)
            s = self.s0 - 30.0 + rng.uniform(0, 12)
            while s < s_end + 150.0:
                trunk_h = rng.uniform(2.0, 3.2)
                c, _ = place(s, side * (road.sidewalk - 1.2), trunk_h / 2)
                b.cylinder(c, rng.uniform(0.15, 0.25), trunk_h / 2, [bark, bark])
                crown = rng.uniform(1.2, 2.0)
                b.sphere(c + np.array([0, 0, trunk_h / 2 + crown * 0.8]), crown, leaves)
                s += rng.uniform(12, 30)
            # parked cars in the parking strip
            rng = stream(3, side)
            s = self.s0 - 20.0 + rng.uniform(0, 10)
            while s < s_end + 150.0:
                if rng.random() < 0.55:
                    col = car_cols[int(rng.integers(len(car_cols)))]
                    self._car(b, place, s, side * 4.3, col, glass)
                s += rng.uniform(5.5, 12)
            # sculptures: spheres and columns on the sidewalk
            rng = stream(4, side)
            s = self.s0 - 10.0 + rng.uniform(0, 20)
            while s < s_end + 150.0:
                lat = side * rng.uniform(road.kerb + 1.2, road.sidewalk - 0.5)
                if rng.random() < 0.5:
                    r = rng.uniform(0.4, 0.9)
                    c, _ = place(s, lat, r)
                    b.sphere(c, r, deco[int(rng.integers(2))])
                else:
                    hgt = rng.uniform(2.0, 3.5)
                    c, _ = place(s, lat, hgt / 2)
                    b.cylinder(c, rng.uniform(0.4, 0.7), hgt / 2, [column, roof])
                s += rng.uniform(15, 35)

        if dynamic:
            # a car ahead in the ego lane whose gap opens and closes (so it stays in view of
            # long sequences), and oncoming cars in the other lane every few seconds
            rng = stream(5, 1.0)

            def car_parts():
                cb = _Builder()
                self._car(cb, lambda s_, lat_, z_: (np.array([0.0, 0.0, z_]), 0.0), 0.0, 0.0,
                          car_cols[int(rng.integers(len(car_cols)))], glass)
                parts = cb.build()
                parts.dynamic[:] = True
                return parts

            gap0, gap_amp = rng.uniform(12, 16), rng.uniform(3, 6)
            w_gap, ph_gap = rng.uniform(0.25, 0.45), rng.uniform(0, 2 * np.pi)
            s0 = self.s0

            def lead_s(t):
                return s0 + speed * t + gap0 + gap_amp * math.sin(w_gap * t + ph_gap)

            self.dyn.append(_DynamicObject(car_parts(), self._road_mover(lead_s, 1.75, False)))
            meet = 2.4
            while meet <= t_max + 6.0:
                v_onc = rng.uniform(8, 12)
                s_meet = s0 + speed * meet

                def onc_s(t, s_meet=s_meet, meet=meet, v_onc=v_onc):
                    return s_meet - v_onc * (t - meet)

                self.dyn.append(_DynamicObject(car_parts(),
                                               self._road_mover(onc_s, -1.75, True)))
                meet += rng.uniform(5.0, 9.0)

    @staticmethod
    def _car(b, place, s, lat, col, glass):
        c, yaw = place(s, lat, 0.75)
        R = _yaw_matrix(yaw)
        b.box(c, (0.9, 2.1, 0.45), col, rot=R)
        b.box(c + R @ np.array([0.0, -0.2, 0.65]), (0.8, 1.1, 0.3),
              [glass, glass, glass, glass, col, col], rot=R)

    def _road_mover(self, s_of_t, lat, backwards):
        """W_from_object of a car at arc length s_of_t(t), lateral ``lat``, facing along the
        road (against it when ``backwards``)."""
        road, table = self.road, self.table

        def pose(t):
            pos, psi = road.frame_at(np.array([s_of_t(t)]), lat, table)
            yaw = -float(psi[0]) + (np.pi if backwards else 0.0)
            T = np.eye(4)
            T[:3, :3] = _yaw_matrix(yaw)
            T[:3, 3] = pos[0]
            return T

        return pose

    def _street_pose(self, t: float) -> np.ndarray:
        s = self.s0 + self.speed * t
        pos, psi = self.road.frame_at(np.array([s]), self.lat_ego, self.table)
        ph = self.wobble
        pitch = 0.004 * math.sin(2.1 * t + ph[0]) + 0.002 * math.sin(5.3 * t + ph[1])
        roll = 0.003 * math.sin(1.7 * t + ph[2])
        bounce = 0.01 * math.sin(6.0 * t + ph[3])
        R = _yaw_matrix(-float(psi[0])) @ _CAM_AXES @ _rot_x(pitch) @ _rot_z(roll)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pos[0] + np.array([0.0, 0.0, self.cam_height + bounce])
        return T

    # ------------------------------------------------------------------ handheld
    def _handheld(self, dynamic: bool):
        rng, mt, b = self.rng, self.mt, self.b
        self.light = _Light(np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87]),
                            0.6, 0.4)
        hx, hy, hz = 3.6, 4.6, 1.4
        floor = mt.add("floor_planks", [150, 105, 65], 0.2, 1.5, PAT_PLANKS)
        ceiling = mt.add("ceiling", [225, 225, 220], 0.03, 0.5)
        wall_b = mt.add("wall_bricks", [165, 85, 62], 0.15, 1.5, PAT_BRICKS)
        wall_p = mt.add("wall_plain", [200, 196, 182], 0.05, 0.8)
        wall_t = mt.add("wall_textured", [120, 150, 160], 0.45, 2.0)
        wall_w = mt.add("wall_tiles", [190, 190, 200], 0.25, 2.0, PAT_TILES)
        wood = mt.add("wood", [140, 95, 55], 0.35, 3.0, PAT_PLANKS)
        fabric = [mt.add("fabric_a", [70, 90, 140], 0.5, 4.0), mt.add("fabric_b", [150, 60, 60],
                                                                      0.5, 4.0)]
        metal = mt.add("metal", [150, 150, 160], 0.3, 5.0)
        deco = [mt.add("deco_a", [210, 170, 60], 0.5, 5.0), mt.add("deco_b", [60, 160, 120],
                                                                   0.5, 5.0)]
        mover = mt.add("mover", [230, 120, 30], 0.45, 6.0)
        # room: faces -x, +x, -y, +y, floor, ceiling
        b.add(INNER_BOX, (0, 0, hz), (hx, hy, hz), [wall_t, wall_w, wall_p, wall_b, floor,
                                                     ceiling])
        self.extent = (-hx, hx, -hy, hy)
        # furniture against the walls, the middle stays free for the camera
        b.box((-hx + 0.45, 1.0, 1.0), (0.45, 1.2, 1.0), [wood] * 6)  # cabinet
        b.box((-hx + 0.3, -2.2, 0.9), (0.3, 0.9, 0.9), [wood] * 6)  # shelf
        for k in range(3):
            b.box((-hx + 0.35, -2.2 + rng.uniform(-0.6, 0.6), 0.3 + 0.6 * k + 0.12),
                  (0.15, rng.uniform(0.08, 0.2), 0.12), fabric[k % 2], yaw=rng.uniform(-.3, .3))
        b.box((hx - 0.5, -1.5, 0.25), (0.5, 1.1, 0.25), fabric[0])  # sofa seat
        b.box((hx - 0.12, -1.5, 0.6), (0.12, 1.1, 0.35), fabric[0])  # sofa back
        tx, ty = 1.6, 3.1
        b.box((tx, ty, 0.74), (0.8, 0.5, 0.03), [wood] * 6)  # table top
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.cylinder((tx + sx * 0.7, ty + sy * 0.4, 0.355), 0.035, 0.355, [metal, metal])
        b.sphere((tx - 0.3, ty, 0.77 + 0.12), 0.12, deco[0])
        b.cylinder((tx + 0.35, ty + 0.1, 0.77 + 0.15), 0.07, 0.15, [deco[1], deco[1]])
        b.box((-1.6, 3.9, 0.45), (0.9, 0.4, 0.45), [wood] * 6, yaw=0.12)  # dresser
        b.sphere((-2.6, 3.8, 0.3), 0.3, deco[1])
        b.cylinder((2.9, 3.9, 1.2), 0.15, 1.2, [metal, metal])  # lamp post
        b.sphere((2.9, 3.9, 2.5), 0.25, deco[0])
        b.cylinder((-2.5, -3.9, 0.4), 0.3, 0.4, [deco[0], metal])  # bin
        b.box((1.0, -4.0, 0.5), (1.0, 0.35, 0.5), [wood] * 6, yaw=-0.05)
        self.hand = rng.uniform(0, 2 * np.pi, 8)
        if dynamic:
            parts = _Builder()
            parts.box((0, 0, 0), (0.22, 0.22, 0.22), mover)
            mp = parts.build()
            mp.dynamic[:] = True
            ph = rng.uniform(0, 2 * np.pi)

            def pose(t):
                T = np.eye(4)
                T[:3, :3] = _yaw_matrix(0.8 * t) @ _rot_x(0.5 * t)
                T[:3, 3] = (1.1 * math.sin(0.9 * t + ph), 2.4 + 0.3 * math.cos(0.7 * t),
                            1.3 + 0.35 * math.sin(1.3 * t))
                return T

            self.dyn.append(_DynamicObject(mp, pose))
            bp = _Builder()
            bp.sphere((0, 0, 0), 0.15, deco[1])
            sp = bp.build()
            sp.dynamic[:] = True

            def pose2(t):
                T = np.eye(4)
                T[:3, 3] = (-1.2 + 0.5 * math.sin(1.1 * t), 2.2 + 0.6 * math.sin(0.6 * t + ph),
                            0.15 + 0.9 * abs(math.sin(1.8 * t)))
                return T

            self.dyn.append(_DynamicObject(sp, pose2))

    def _handheld_pose(self, t: float) -> np.ndarray:
        p = self.hand
        pos = np.array([0.6 * math.sin(0.55 * t + p[0]) + 0.2 * math.sin(1.3 * t + p[1]),
                        -0.8 + 0.7 * math.sin(0.4 * t + p[2]),
                        1.45 + 0.2 * math.sin(0.8 * t + p[3])])
        yaw = 0.45 * math.sin(0.5 * t + p[4])
        pitch = 0.18 * math.sin(0.7 * t + p[5]) - 0.08
        roll = 0.12 * math.sin(0.9 * t + p[6])
        R = _yaw_matrix(-yaw) @ _CAM_AXES @ _rot_x(pitch) @ _rot_z(roll)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pos
        return T

    # -------------------------------------------------------------------- common
    def w_from_cam(self, t: float) -> np.ndarray:
        return self._street_pose(t) if self.road is not None else self._handheld_pose(t)

    def prims_at(self, t: float) -> tuple[Primitives, int]:
        """All primitives at time t (statics first) and the number of statics."""
        parts = [self.statics]
        for obj in self.dyn:
            T = obj.pose(t)
            q = obj.parts
            parts.append(Primitives(q.kind.copy(), q.center @ T[:3, :3].T + T[:3, 3],
                                    np.einsum("ij,njk->nik", T[:3, :3], q.rot), q.size.copy(),
                                    q.face_mat.copy(), q.dynamic.copy()))
        return Primitives.concat(parts), len(self.statics)


_STREET_BLOCK = 500.0
"""The street world is generated in whole blocks of this many metres of road."""

_CAM_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""W_from_cam of a level camera looking along +y (cam x = east, cam y = down, cam z = north)."""


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------- sequence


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


class SyntheticSequence:
    """A rendered synthetic stereo sequence with exact ground truth (a StereoSequence)."""

    format = "synthetic"

    def __init__(self, config: SyntheticConfig):
        config.validate()
        self.config = config
        base = default_calib(config.scene)
        w = base.width if config.width is None else int(config.width)
        h = base.height if config.height is None else int(config.height)
        self.calib = base if (w, h) == (base.width, base.height) else base.resized(w, h)
        self._world = _World(config.scene, config.seed, int(config.frames), config.fps,
                             config.dynamic)
        wl = self._world
        self._w_from_cam = np.stack([wl.w_from_cam(i / config.fps)
                                     for i in range(int(config.frames))])
        seq_from_w = invert(self._w_from_cam[0])
        self._poses = seq_from_w @ self._w_from_cam
        self._poses[0] = np.eye(4)
        self.scene = SyntheticScene(config.scene, wl.statics, wl.materials, seq_from_w,
                                    wl.road, wl.extent)
        self._texture = _Texture(config.seed)
        self._caster = _Caster(self.calib)
        self._cache: dict[int, SyntheticRender] = {}
        self._depth_cache: dict[int, np.ndarray] = {}
        self.max_depth = 40.0 if config.scene == "street" else 10.0
        """Default range of :meth:`visible_surface_samples` (m)."""

    # ------------------------------------------------------------- protocol
    def __len__(self) -> int:
        return int(self.config.frames)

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
                                    "primitives": len(self.scene.statics)})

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
            col, order = _shade(self.scene, prims, hits, w_from_cam, cal, rig,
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
        for a in range(0, len(flat), 3 * _CHUNK):
            img = flat[a:a + 3 * _CHUNK]
            if gain != 1.0:
                img *= np.float32(gain)
            if table is not None:
                img += np.take(table, rng.integers(0, 65536, len(img), dtype=np.uint16))
            img += 0.5  # round half up by the truncation below
            np.clip(img, 0.0, 255.0, out=img)
            out[a:a + 3 * _CHUNK] = img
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
