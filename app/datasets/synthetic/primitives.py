"""Analytic primitives: the table a scene is made of, its builder, exact distances, meshes.

Kinds: an infinite ground plane, boxes, capped cylinders, spheres, an inside-out box (a room)
and an inside-out capped cylinder (a far backdrop). Each primitive has a local frame
(``rot`` is W_from_local) in which its surface has a closed form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PLANE, INNER_CYL, INNER_BOX, BOX, CYL, SPHERE = range(6)
"""Primitive kinds, the values of :attr:`Primitives.kind`."""
KIND_NAMES = ("plane", "inner_cylinder", "inner_box", "box", "cylinder", "sphere")


def rot_x(a: float) -> np.ndarray:
    """Rotation by ``a`` (rad) about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` (rad) about z (a yaw in the world W, z up)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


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


class Builder:
    """Collects primitives row by row."""

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, kind, center, size, mats, yaw: float = 0.0, rot=None, dynamic=False) -> int:
        if rot is None:
            rot = rot_z(yaw)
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


def bounding_radius(st: Primitives) -> np.ndarray:
    """Radius of a sphere about each primitive's centre that holds it (inf for the plane and
    the enclosures)."""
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


def chunk_distance(Pw, st: Primitives, bound) -> np.ndarray:
    """Unsigned distance from W points ``Pw`` (a spatially coherent chunk) to the nearest
    surface of ``st``, with ``bound`` its :func:`bounding_radius`."""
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


def primitive_mesh(kind, size, n):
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

