"""The surfel map: per voxel the information-weighted moments of every point that fell in it.

KISS-ICP's own voxel map keeps the first points that reach a voxel. For a surface ahead these
are the farthest, noisiest observations, and where the range window cuts them they are biased
towards the camera; the better views as the camera approaches are dropped. Here each point
weighs 1 / its stereo variance, so the nearest views dominate, and a voxel's mean, normal and
thickness come from the moments of all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import pack_voxel_keys

from .stereo import outer6


def full3(a: np.ndarray) -> np.ndarray:
    """N x 3 x 3 symmetric matrices from their N x 6 upper triangles."""
    m = np.empty((len(a), 3, 3))
    m[:, 0, 0], m[:, 1, 1], m[:, 2, 2] = a[:, 0], a[:, 1], a[:, 2]
    m[:, 0, 1] = m[:, 1, 0] = a[:, 3]
    m[:, 0, 2] = m[:, 2, 0] = a[:, 4]
    m[:, 1, 2] = m[:, 2, 1] = a[:, 5]
    return m


@dataclass
class Surfels:
    """The usable surfels of a :class:`StereoSurfelMap`, with a k-d tree of their means."""

    mean: np.ndarray
    """M x 3 weighted means (world)."""
    normal: np.ndarray
    """M x 3 unit normals (eigenvector of the smallest covariance eigenvalue)."""
    variance: np.ndarray
    """M variances along the normal (m^2): the surfel's thickness plus its mean's noise."""
    mean_grad: np.ndarray | None = None
    """M x 3 derivatives of the means by the disparity offset (m / px), where the map holds
    them (see :meth:`StereoSurfelMap.add`)."""
    tree: object = field(repr=False, default=None)
    """scipy cKDTree over ``mean``."""

    def __len__(self) -> int:
        return len(self.mean)

    def residuals(self, world: np.ndarray, ray: np.ndarray, along_per_m: np.ndarray,
                  lateral: np.ndarray, max_distance_m: float, min_sigma_m: float):
        """Point-to-plane residuals of world points against their nearest surfel within
        ``max_distance_m``, each with its variance: the point's stereo noise projected on
        the normal (``ray``: its viewing ray, |p| long, in world axes; ``along_per_m`` and
        ``lateral``: :meth:`StereoNoise.sigmas`), the surfel's own and ``min_sigma_m``.

        Returns (index of the points with a surfel, the index of that surfel, its normal, the
        residuals, their variances).
        """
        dist, idx = self.tree.query(world, k=1, distance_upper_bound=max_distance_m)
        ok = np.flatnonzero(np.isfinite(dist))
        j = idx[ok]
        n = self.normal[j]
        r = np.einsum("ni,ni->n", n, world[ok] - self.mean[j])
        var = ((along_per_m[ok] * np.einsum("ni,ni->n", n, ray[ok])) ** 2 + lateral[ok] ** 2
               + self.variance[j] + min_sigma_m ** 2)
        return ok, j, n, r, var


class StereoSurfelMap:
    """Voxel map of information-weighted point moments.

    Each voxel accumulates, over every point that fell into it, the weight sum, the weighted
    first and second moments of the positions and the weighted sum of the points' own noise
    covariances, the point count and the number of frames that reached it; and the weighted
    sum of each point's derivative by the disparity offset, so that the map can follow a new
    estimate of it (:meth:`shift`).
    """

    def __init__(self, voxel_size_m: float, offset: float = 0.0) -> None:
        if not voxel_size_m > 0:
            raise ConfigError(f"surfel map voxel size must be > 0, got {voxel_size_m}")
        self.voxel = float(voxel_size_m)
        self.offset = float(offset)
        self.keys = np.zeros(0, np.int64)  # sorted
        self.w = np.zeros(0)
        self.m1 = np.zeros((0, 3))
        self.m2 = np.zeros((0, 6))
        self.noise = np.zeros((0, 6))
        self.count = np.zeros(0)
        self.frames = np.zeros(0)
        self.mg = np.zeros((0, 3))

    _FIELDS = ("w", "m1", "m2", "noise", "count", "frames", "mg")

    def __len__(self) -> int:
        return len(self.keys)

    def _keys(self, points: np.ndarray) -> np.ndarray:
        return pack_voxel_keys(np.floor((points + self.offset) / self.voxel))

    def add(self, points: np.ndarray, weights: np.ndarray, noise6: np.ndarray,
            grad: np.ndarray | None = None) -> None:
        """Accumulate world points with their weights, noise covariances (N x 6) and
        derivatives by the disparity offset (N x 3, m / px; None: zero)."""
        if len(points) == 0:
            return
        k = self._keys(points)
        uk, inv = np.unique(k, return_inverse=True)
        n = len(uk)

        def acc(values: np.ndarray) -> np.ndarray:
            if values.ndim == 1:
                return np.bincount(inv, weights=values, minlength=n)
            return np.stack([np.bincount(inv, weights=values[:, j], minlength=n)
                             for j in range(values.shape[1])], axis=1)

        w = weights
        parts = (acc(w), acc(w[:, None] * points), acc(w[:, None] * outer6(points)),
                 acc(w[:, None] * noise6), np.bincount(inv, minlength=n).astype(np.float64),
                 np.ones(n), np.zeros((n, 3)) if grad is None else acc(w[:, None] * grad))
        pos = np.searchsorted(self.keys, uk)
        hit = np.zeros(n, dtype=bool)
        inside = pos < len(self.keys)
        hit[inside] = self.keys[pos[inside]] == uk[inside]
        names = self._FIELDS
        at = pos[hit]
        for name, part in zip(names, parts, strict=True):
            getattr(self, name)[at] += part[hit]
        if (~hit).any():
            keys = np.concatenate([self.keys, uk[~hit]])
            order = np.argsort(keys, kind="stable")
            self.keys = keys[order]
            for name, part in zip(names, parts, strict=True):
                setattr(self, name, np.concatenate([getattr(self, name), part[~hit]])[order])

    def remove_far(self, origin: np.ndarray, radius: float) -> None:
        """Drop voxels whose mean is farther than ``radius`` from ``origin`` (KISS-ICP keeps
        its local map the same way)."""
        if len(self.keys) == 0:
            return
        mean = self.m1 / self.w[:, None]
        keep = np.linalg.norm(mean - np.asarray(origin)[None, :3], axis=1) <= radius
        for name in ("keys", *self._FIELDS):
            setattr(self, name, getattr(self, name)[keep])

    def shift(self, delta_px: float) -> None:
        """Move every voxel as its points move when the disparity offset grows by
        ``delta_px``: its mean by its mean derivative times ``delta_px``, its spread kept."""
        if len(self.keys) == 0 or not delta_px:
            return
        mean = self.m1 / self.w[:, None]
        step = self.mg / self.w[:, None] * delta_px
        moved = mean + step
        self.m2 += self.w[:, None] * (outer6(moved) - outer6(mean))
        self.m1 += self.w[:, None] * step

    def surfels(self, min_points: int, min_frames: int, max_planarity: float) -> Surfels:
        """The voxels with enough points and frames that are flat enough to have a normal."""
        from scipy.spatial import cKDTree

        use = (self.count >= min_points) & (self.frames >= min_frames)
        w, m1, m2, noise6, count, mg = (self.w[use], self.m1[use], self.m2[use],
                                        self.noise[use], self.count[use], self.mg[use])
        mean = m1 / w[:, None]
        cov = full3(m2 / w[:, None] - outer6(mean))
        evals, evecs = np.linalg.eigh(cov)
        flat = evals[:, 0] < max_planarity * evals[:, 1]
        normal = evecs[flat, :, 0]
        # The mean's own noise along the normal: the points' mean noise / their count.
        noise = full3(noise6[flat] / w[flat, None])
        mean_var = np.einsum("ni,nij,nj->n", normal, noise, normal) / count[flat]
        variance = np.maximum(evals[flat, 0], 0.0) + mean_var
        mean = mean[flat]
        mean_grad = mg[flat] / w[flat, None]
        return Surfels(mean=mean, normal=normal, variance=variance, mean_grad=mean_grad,
                       tree=cKDTree(mean) if len(mean) else None)


def shifted_grids(voxel_size_m: float, grids: int) -> list[StereoSurfelMap]:
    """Empty maps on ``grids`` voxel grids, each shifted by 1 / grids of a voxel along every
    axis from the one before: with one grid a registration depends on where the voxel
    borders fall."""
    return [StereoSurfelMap(voxel_size_m, voxel_size_m * k / grids) for k in range(grids)]
