"""The synthetic worlds' roads: the street's gently curving centre line and the block's closed
loop round a rectangle, each with lanes, kerb and sidewalk in the world W."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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

    def __post_init__(self) -> None:
        # lateral_fast's lookup table (start node, x, 1 / sqrt(1 + x'^2)); not a field, so
        # the scene's dict holds the road's shape only.
        self._tab: tuple[int, np.ndarray, np.ndarray] | None = None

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
        tab = self._tab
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

    def along(self, x, y):
        """A coordinate running along the road, for the dashes of its centre line: y."""
        return y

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


@dataclass
class BlockRoad:
    """A closed road whose centre line runs at ``corner`` metres from the rectangle
    [-hx, hx] x [-hy, hy] of W (four straights joined by quarter circles of radius ``corner``);
    driven counter-clockwise, so that the right (positive lateral) side is the outside."""

    hx: float = 50.0
    hy: float = 35.0
    corner: float = 12.0
    lane_edge: float = 3.5
    """|lateral| of the solid edge lines."""
    kerb: float = 5.0
    """|lateral| where the asphalt (with its parking strip) ends and the sidewalk begins."""
    sidewalk: float = 8.0
    """|lateral| where the sidewalk ends and grass begins."""

    @property
    def perimeter(self) -> float:
        return 4.0 * (self.hx + self.hy) + 2.0 * math.pi * self.corner

    def lateral(self, x, y):
        """Signed distance (m) from the centre line, positive outside the block (exact)."""
        qx = np.abs(np.asarray(x, np.float64)) - self.hx
        qy = np.abs(np.asarray(y, np.float64)) - self.hy
        out = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        return out + np.minimum(np.maximum(qx, qy), 0.0) - self.corner

    def lateral_fast(self, x, y):
        """:meth:`lateral` in float32 (the shading's form; elementwise, so order-free)."""
        qx = np.abs(np.asarray(x, np.float32)) - np.float32(self.hx)
        qy = np.abs(np.asarray(y, np.float32)) - np.float32(self.hy)
        out = np.hypot(np.maximum(qx, np.float32(0)), np.maximum(qy, np.float32(0)))
        out += np.minimum(np.maximum(qx, qy), np.float32(0))
        out -= np.float32(self.corner)
        return out

    def along(self, x, y):
        """A coordinate running along the road, for the dashes of its centre line: x on the
        east-west streets, y on the north-south ones (the corners take the nearer)."""
        ew = np.abs(np.asarray(y)) - self.hy > np.abs(np.asarray(x)) - self.hx
        return np.where(ew, x, y)

    def straights(self):
        """The four straights as (start point on the centre line, unit tangent, unit outward
        normal, length), in driving order from the start (middle of the south street)."""
        hx, hy, r = self.hx, self.hy, self.corner
        return [(np.array([-hx, -hy - r]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), 2 * hx),
                (np.array([hx + r, -hy]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), 2 * hy),
                (np.array([hx, hy + r]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), 2 * hx),
                (np.array([-hx - r, hy]), np.array([0.0, -1.0]), np.array([-1.0, 0.0]), 2 * hy)]

    def frame_at(self, s: float):
        """Centre-line point, unit tangent (driving direction), outward normal and curvature
        of the centre line at arc length ``s`` (mod the perimeter) from the start."""
        hx, hy, r = self.hx, self.hy, self.corner
        s = (float(s) % self.perimeter + hx) % self.perimeter  # from the south street's west end
        for k, (p0, t, n, length) in enumerate(self.straights()):
            if s <= length:
                return p0 + s * t, t, n, 0.0
            s -= length
            arc = 0.5 * math.pi * r
            if s <= arc or k == 3:
                phi = math.atan2(n[1], n[0]) + min(s, arc) / r
                nn = np.array([math.cos(phi), math.sin(phi)])
                c = np.array([(hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy)][k], np.float64)
                return c + r * nn, np.array([-nn[1], nn[0]]), nn, 1.0 / r
            s -= arc
        raise AssertionError("unreachable")
