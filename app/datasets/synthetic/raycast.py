"""Ray casting: which primitive each pixel of a pinhole camera sees, and at what depth.

Every primitive is culled against the view and projected to a screen window; only the pixels
of its window are hit-tested, in closed form (:mod:`.intersect`). Bounded primitives go near
to far, so a window already covered by nearer hits is skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tsmap.core import StereoCalib
from tsmap.core.geometry import invert

from .config import CHUNK, NEAR, SMALL
from .intersect import enclosure_reach, ray_box, ray_cyl, ray_sphere
from .primitives import BOX, CYL, INNER_BOX, INNER_CYL, PLANE, SPHERE, Primitives


@dataclass
class Hits:
    """The nearest hit of every pixel's ray: its depth and which primitive it is on."""

    t: np.ndarray  # HxW float32 depth (camera z), inf = none
    pid: np.ndarray  # HxW int32, -1 = none


class Caster:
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
        zmin = np.full(P, NEAR)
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
        cross = ((za - NEAR) * (zb - NEAR) < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, (NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
        ip = a + s[..., None] * (b - a)
        pts = np.concatenate([cam, ip], axis=1)  # (n, 20, 3)
        ok = np.concatenate([z > NEAR, cross], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            zz = np.where(ok, np.maximum(pts[..., 2], NEAR), 1.0)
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
        zmin[bi] = np.maximum(np.where(ok, pts[..., 2], np.inf).min(1), NEAR)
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

    def cast(self, prims: Primitives, cam_from_w: np.ndarray) -> Hits:
        """The nearest hit of every pixel's ray among ``prims`` seen from ``cam_from_w``."""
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
                if area <= SMALL:
                    # small windows are batched (fewer calls); hidden ones skipped first
                    if t[v0:v1, u0:u1].max() >= zmin[i]:
                        small.append((i, wins[i]))
                        n_small += area
                    if n_small >= CHUNK:
                        self._cast_batch(small, kinds, Rlc32, olc32, size32, t, pid)
                        small, n_small = [], 0
                    continue
            if small:
                self._cast_batch(small, kinds, Rlc32, olc32, size32, t, pid)
                small, n_small = [], 0
            R, R32, o, size = Rlc[i], Rlc32[i], olc32[i], size32[i]
            if k in (INNER_BOX, INNER_CYL):
                # the enclosure is nowhere nearer than reach (the camera is inside it)
                reach = enclosure_reach(k, o, size)
                cand = t > np.float32(reach)
                if k == INNER_CYL:
                    cand &= t > self._cyl_exit_bound(R32, o, size)
                flat = np.flatnonzero(cand)
                if len(flat) == 0:
                    continue
                for a in range(0, len(flat), CHUNK):
                    fl = flat[a:a + CHUNK]
                    dxs, dys = du_full[fl], dv_full[fl]
                    dl = [R32[m, 0] * dxs + (R32[m, 1] * dys + R32[m, 2]) for m in range(3)]
                    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                        if k == INNER_BOX:
                            th = ray_box(o, size, dl, True)
                        else:
                            th = ray_cyl(o, size[0], size[2], dl, True)
                        tf = t.reshape(-1)
                        hit = th < tf[fl]
                        hit &= th > NEAR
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
        return Hits(t, pid)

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
        du, dv = ray_grid(self.calib)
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
                    th[sel] = ray_box(o, h, dl, False)
                elif k == SPHERE:
                    th[sel] = ray_sphere(o, h[:, 0], dl)
                else:
                    th[sel] = ray_cyl(o, h[:, 0], h[:, 2], dl, False)
        tf, pf = t.reshape(-1), pid.reshape(-1)
        ok = th > NEAR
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
                    th = ray_box(o, size, dl, False)
                elif k == SPHERE:
                    th = ray_sphere(o, size[0], dl)
                else:
                    th = ray_cyl(o, size[0], size[2], dl, False)
            hit = th < tw
            hit &= th > NEAR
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
    """Split a screen window into row bands of at most about CHUNK pixels."""
    v0, v1, u0, u1 = win
    rows = max(1, CHUNK // max(1, u1 - u0))
    for a in range(v0, v1, rows):
        yield a, min(a + rows, v1), u0, u1


_RAY_GRIDS: dict = {}


def ray_grid(calib):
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

