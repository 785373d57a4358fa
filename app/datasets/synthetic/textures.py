"""Surface appearance: the material table, the street ground's colours, the band-limited
building blocks of the surface patterns, and the multi-scale solid noise texture.

Everything here is a function of the 3D surface point and the pixel footprint there, so both
eyes see the same texture and neither aliases.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .road import Road

PAT_NONE, PAT_WINDOWS, PAT_BRICKS, PAT_PLANKS, PAT_GROUND, PAT_SKY, PAT_TILES = range(7)
"""Surface patterns, the values of :attr:`Materials.pattern` (drawn by :mod:`.shading`)."""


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


class MaterialTable:
    """Collects named materials row by row (the index of a row is its material id)."""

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


# base colours of the street's ground regions (and of its markings)
ASPHALT = np.array([92, 92, 96], np.float32)
SIDEWALK = np.array([160, 154, 146], np.float32)
GRASS = np.array([78, 118, 58], np.float32)
MARKING = np.array([235, 235, 225], np.float32)


def ground_colors(road: Road, x, y):
    """Unlit base colour (n x 3 float32) of the street ground at W points (x, y): asphalt,
    sidewalk or grass by the distance from the road's centre line."""
    lat = np.abs(road.lateral(x, y))[:, None]
    col = np.where(lat < road.kerb, ASPHALT, np.where(lat < road.sidewalk, SIDEWALK, GRASS))
    return col.astype(np.float32)


def smooth_band(dist, half_width, fp):
    """Coverage of a band |dist| < half_width, its edges ramped over two pixel footprints fp
    (a one-pixel ramp still aliases under sub-pixel resampling)."""
    return np.clip((half_width - np.abs(dist)) / (2.0 * fp) + 0.5, 0.0, 1.0)


def periodic_band(coord, period, width, fp):
    """Coverage of bands of ``width`` centred at multiples of ``period``, band-limited: the
    pattern fades to its mean where a period spans fewer than 4 pixels."""
    f = coord / period
    g = (0.5 - np.abs(f - np.floor(f) - 0.5)) * period
    cov = smooth_band(g, 0.5 * width, fp)
    k = np.clip(fp * (8.0 / period) - 1.0, 0.0, 1.0)
    return cov + k * (width / period - cov)


def cell_hash(i, j):
    """Deterministic pseudo-random value in [0, 1) per integer cell (i, j)."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 7) & 1023).astype(np.float32) / 1023.0


class Texture:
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

