"""Closed-form ray-primitive intersections in a primitive's local frame, in float32.

A ray is ``o + t * dl`` with ``dl = (dx, dy, 1)`` turned into the local frame, so ``t`` is the
camera depth. Each ray test takes one primitive's parameters or per-ray ones (n x ...) and
returns the depth of the first hit (the exit for an enclosure around the camera), inf for a
miss.
"""

from __future__ import annotations

import math

import numpy as np

from .config import NEAR
from .primitives import INNER_BOX


def enclosure_reach(kind, o, size) -> float:
    """A depth below which no ray from local point o (inside) can hit the enclosure's walls:
    the distance from o to the nearest wall (depth <= distance along the ray)."""
    if kind == INNER_BOX:
        d = float(np.min(size - np.abs(o)))
    else:
        d = min(float(size[0]) - math.hypot(float(o[0]), float(o[1])),
                float(size[2]) - abs(float(o[2])))
    return max(d * 0.999, 0.0)


def ray_box(o, h, dl, inner):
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


def ray_sphere(o, r, dl):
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


def ray_cyl(o, r, hh, dl, inner):
    """Capped cylinder along local z; ``inner``: the camera is inside, take the exit.
    o, r, hh are one primitive's or per ray. The side is solved from the closest approach
    to the axis (see :func:`ray_sphere`)."""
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
        inside &= tc > NEAR
        if facing is not None:
            inside &= facing
        np.minimum(out, tc, out=out, where=inside)
    return out

