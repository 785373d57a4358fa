"""Shading: the linear colour of every ray hit under one directional light.

Lambertian shading is view independent and the textures are functions of the surface point,
band-limited by a pixel footprint that both eyes share, so the two eyes see the same surface
colour before their own gain and noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .config import CHUNK, SMALL
from .primitives import BOX, INNER_BOX, INNER_CYL, PLANE, SPHERE, Primitives
from .raycast import Hits, ray_grid
from .textures import (
    ASPHALT,
    GRASS,
    MARKING,
    PAT_BRICKS,
    PAT_GROUND,
    PAT_NONE,
    PAT_PLANKS,
    PAT_SKY,
    PAT_TILES,
    PAT_WINDOWS,
    SIDEWALK,
    Texture,
    cell_hash,
    periodic_band,
    smooth_band,
)

if TYPE_CHECKING:
    from .scene import SyntheticScene


@dataclass
class Light:
    """One directional light plus ambient: shade = ambient + diffuse * max(n . direction, 0)."""

    direction: np.ndarray  # unit, W, towards the light
    ambient: float
    diffuse: float


def shade_hits(scene: SyntheticScene, prims: Primitives, hits: Hits, w_from_cam, calib,
               rig_centre_w, light: Light, texture: Texture) -> tuple[np.ndarray, np.ndarray]:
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
    du_full, dv_full = ray_grid(calib)
    du, dv = du_full[order], dv_full[order]
    R = w_from_cam[:3, :3].astype(np.float32)
    org = w_from_cam[:3, 3].astype(np.float32)
    X, Y, Z = (np.empty(n, np.float32) for _ in range(3))
    for a0 in range(0, n, CHUNK):
        # world points: P_j = t * (R_j0 u + R_j1 v + R_j2) + o_j
        sl = slice(a0, min(a0 + CHUNK, n))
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
    small = counts < SMALL
    for i in np.nonzero(counts >= SMALL)[0]:
        end = starts[i] + counts[i]
        for a0 in range(starts[i], end, CHUNK):
            sl = slice(a0, min(a0 + CHUNK, end))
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
    for a in range(0, n, CHUNK):
        sl = slice(a, min(a + CHUNK, n))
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
        wa = periodic_band(a - 1.6, 3.2, 1.7, fp)
        wb = periodic_band(b - 1.75, 3.5, 1.7, fp) * np.clip((b - 1.2) / (2 * fp) + 0.5, 0.0, 1.0)
        win = wa * wb
        tint = 50.0 * cell_hash(np.floor(a / 3.2), np.floor(b / 3.5))
        frame = 0.25 * periodic_band(b - 1.75 + 0.9, 3.5, 0.12, fp) * wa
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
        mortar_h = periodic_band(b, row_h, 0.04, fp)
        mortar_v = periodic_band(a2, brick_w, 0.04, fp)
        mortar = np.maximum(mortar_h, mortar_v)
        var = cell_hash(np.floor(a2 / brick_w), row) - 0.5
        var *= np.clip(2.0 - fp * (8.0 / row_h), 0.0, 1.0)  # fade where a brick is < 4 px
        out = base * (1.0 + 0.35 * var)
        out *= 1 - mortar
        out += np.float32(200.0) * mortar
        return out
    if pk == PAT_PLANKS:
        gap = periodic_band(a, 0.2, 0.012, fp)
        var = cell_hash(np.floor(a / 0.2), np.floor(b / 1.7 + 0.37 * np.floor(a / 0.2))) - 0.5
        var *= np.clip(2.0 - fp * 40.0, 0.0, 1.0)
        return base * ((1.0 + 0.4 * var) * (1 - 0.6 * gap))
    if pk == PAT_TILES:
        t = np.maximum(periodic_band(a, 0.6, 0.03, fp), periodic_band(b, 0.6, 0.03, fp))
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
        on_walk = smooth_band(alat - 0.5 * (road.kerb + road.sidewalk),
                              0.5 * (road.sidewalk - road.kerb), fp)
        on_grass = np.clip((alat - road.sidewalk) / (2 * fp) + 0.5, 0, 1)
        col = np.empty((3, len(X)), np.float32)
        col[:] = ASPHALT[:, None]
        sel = np.nonzero(on_walk + on_grass > 0)[0]
        if len(sel):
            w, gr = on_walk[sel], on_grass[sel]
            tiles = 1 - 0.3 * np.maximum(periodic_band(X[sel], 0.6, 0.03, fp[sel]),
                                         periodic_band(Y[sel], 0.6, 0.03, fp[sel]))
            rest = 1 - w - gr
            tw = tiles * w
            for ch in range(3):
                col[ch, sel] = (ASPHALT[ch] * rest + SIDEWALK[ch] * tw + GRASS[ch] * gr)
        # markings: dashed centre line, solid edge lines
        sel = np.nonzero((alat < 0.075 + 2 * fp)
                         | (np.abs(alat - road.lane_edge) < 0.075 + 2 * fp))[0]
        if len(sel):
            la, f = lat[sel], fp[sel]
            dash = periodic_band(road.along(X[sel], Y[sel]) - 4.5, 9.0, 3.0, f)
            mark = np.maximum(smooth_band(la, 0.075, f) * dash,
                              smooth_band(np.abs(la) - road.lane_edge, 0.075, f))
            for ch in range(3):
                col[ch, sel] = col[ch, sel] * (1 - mark) + MARKING[ch] * mark
        return col
    return base

