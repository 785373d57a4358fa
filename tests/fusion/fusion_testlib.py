"""Analytic scenes for the fusion tests: worlds made of planes, rendered exactly."""

from __future__ import annotations

import numpy as np
from tsmap.core import StereoCalib
from tsmap.core.geometry import make_pose, rotation_from_axis_angle


class PlaneWorld:
    """Infinite planes n . p = c (unit n, world frame); the camera sees the nearest one.

    Used inside convex regions (a corridor, a wall in front of the camera), where the
    distance to the surface is min_i |n_i . p - c_i| exactly.
    """

    def __init__(self, planes):
        self.n = np.array([p[0] for p in planes], dtype=np.float64)
        self.n /= np.linalg.norm(self.n, axis=1, keepdims=True)
        self.c = np.array([p[1] for p in planes], dtype=np.float64)

    def depth(self, calib: StereoCalib, world_from_cam: np.ndarray) -> np.ndarray:
        """Exact depth (along the optical axis) of the nearest plane hit per pixel."""
        v, u = np.mgrid[0:calib.height, 0:calib.width].astype(np.float64)
        d = np.stack([(u - calib.cx) / calib.fx, (v - calib.cy) / calib.fy, np.ones_like(u)], -1)
        R, o = world_from_cam[:3, :3], world_from_cam[:3, 3]
        dw = d @ R.T  # ray with unit z in the camera: the ray parameter is the depth
        den = dw @ self.n.T  # H x W x P
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.c - self.n @ o) / den
        t = np.where((t > 1e-9) & np.isfinite(t), t, np.inf)
        z = t.min(axis=-1)
        return np.where(np.isfinite(z), z, 0.0).astype(np.float32)

    def distance(self, points: np.ndarray) -> np.ndarray:
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.abs(P @ self.n.T - self.c).min(axis=1)


def checker_color(depth: np.ndarray) -> np.ndarray:
    """A colour image that varies smoothly with the pixel (content is irrelevant to geometry)."""
    H, W = depth.shape
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 200
    img[..., 1] = (np.arange(W)[None, :] * 255 // max(W - 1, 1)).astype(np.uint8)
    img[..., 2] = (np.arange(H)[:, None] * 255 // max(H - 1, 1)).astype(np.uint8)
    return img


def orbit_poses(n: int, step: float = 0.15) -> list[np.ndarray]:
    """Camera poses that move sideways/forwards and turn a little, around the origin."""
    out = []
    for i in range(n):
        R = rotation_from_axis_angle([0.01 * i, 0.04 * (i - n / 2), 0.0])
        out.append(make_pose(R, [step * i - 0.3, 0.02 * i, 0.1 * i]))
    return out


def corridor_world(half_width: float = 2.05, half_height: float = 1.47,
                   length: float = 200.0) -> PlaneWorld:
    return PlaneWorld([((1, 0, 0), half_width), ((-1, 0, 0), half_width),
                       ((0, 1, 0), half_height), ((0, -1, 0), half_height),
                       ((0, 0, 1), length)])


def canonical_triangles(mesh) -> np.ndarray:
    """Triangles as sorted rows of their vertex coordinates (each triangle's rotation
    normalised): equal for equal meshes whatever the vertex numbering."""
    tv = mesh.vertices[mesh.triangles].reshape(-1, 3, 3).astype(np.float64)
    keyed = tv[:, :, 0] * 1e6 + tv[:, :, 1] * 1e3 + tv[:, :, 2]
    first = keyed.argmin(axis=1)
    roll = (np.arange(3)[None, :] + first[:, None]) % 3
    rows = np.take_along_axis(tv, roll[:, :, None], axis=1).reshape(-1, 9)
    return rows[np.lexsort(rows.T[::-1])]
