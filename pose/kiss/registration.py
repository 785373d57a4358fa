"""Point-to-plane Gauss-Newton of a frame's points against the surfels, under stereo noise.

The ``kiss_icp`` package's registration is point-to-point with one isotropic kernel: nearest
neighbours inside clouds that are thick along the rays hold the estimate near its start, and
the forward motion along a street, which only a few surfaces facing the camera constrain,
comes out short. Here each residual is weighed by its own variance (the point's stereo
covariance projected on the surfel's normal plus the surfel's thickness, see
:meth:`Surfels.residuals`) under a Cauchy kernel, and every grid of the map gives each point
one residual.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tsmap.core.geometry import (
    axis_angle_from_rotation,
    invert,
    make_pose,
    orthonormalize,
    rotation_angle,
    rotation_from_axis_angle,
    translation_norm,
)

from .config import KissIcpConfig
from .stereo import StereoNoise
from .surfels import Surfels


@dataclass
class Registration:
    """The outcome of one registration (see :meth:`PointToPlane.register`)."""

    world_from_cam: np.ndarray
    """The registered pose."""
    inliers: int
    """Registration points with a surfel whose residual is inside 2 sigma."""
    points: int
    """Registration points used."""
    information: np.ndarray
    """6 x 6 Gauss-Newton information of the map residuals in the final iteration, over the
    left perturbation (translation, rotation) of world_from_cam (excluding any prior)."""
    iterations: int
    forward_inliers: int = 0
    """Inliers whose surfel faces along the camera's viewing axis (normal within 60 deg of
    it): the residuals that observe forward motion, which a street's road and walls do not."""


def downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per voxel by KISS-ICP's voxel filter (the first it meets, in the points'
    order). Empty input stays empty."""
    if len(points) == 0:
        return points
    from kiss_icp.voxelization import voxel_down_sample

    return np.asarray(voxel_down_sample(points, voxel), dtype=np.float64).reshape(-1, 3)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class PointToPlane:
    """The registration of one frame's points against the surfels of every grid."""

    def __init__(self, config: KissIcpConfig, noise: StereoNoise, voxel_size_m: float) -> None:
        self.config = config
        self.noise = noise
        self.max_distance_m = config.max_correspondence_voxels * voxel_size_m

    def residuals(self, surf: Surfels, world: np.ndarray, ray: np.ndarray,
                  along_per_m: np.ndarray, lateral: np.ndarray):
        """:meth:`Surfels.residuals` within this registration's correspondence distance."""
        return surf.residuals(world, ray, along_per_m, lateral, self.max_distance_m,
                              self.config.min_sigma_m)

    def register(self, surfels: list[Surfels], source: np.ndarray, guess: np.ndarray, *,
                 bootstrap: bool = False, prior_information: np.ndarray | None = None,
                 data_weight: float = 1.0) -> Registration:
        """Register camera-frame points ``source`` from ``guess``; ``bootstrap``: first try
        the forward starts of ``bootstrap_forward_m`` (no prior) and continue the best."""
        if not bootstrap:
            return self.gauss_newton(surfels, source, guess, prior_information, data_weight)
        c = self.config
        best, best_key = None, None
        for dz in c.bootstrap_forward_m:
            start = guess @ make_pose(translation=[0.0, 0.0, float(dz)])
            reg = self.gauss_newton(surfels, source, start, None, data_weight)
            # Along a street every start fits the road and the walls about equally well
            # (noisy depth: the start at rest often has the most inliers); the surfaces
            # facing the camera are the ones that tell how far it moved.
            key = (reg.forward_inliers, reg.inliers)
            if best_key is None or key > best_key:
                best, best_key = reg, key
        if c.bootstrap_iterations:
            best = self.gauss_newton(surfels, source, best.world_from_cam, None, data_weight,
                                     max_iterations=c.bootstrap_iterations)
        return best

    def gauss_newton(self, surfels: list[Surfels], source: np.ndarray, guess: np.ndarray,
                     prior_information: np.ndarray | None = None, data_weight: float = 1.0,
                     max_iterations: int | None = None) -> Registration:
        """Gauss-Newton over the left perturbation of world_from_cam from ``guess``.

        ``prior_information`` (6 x 6, over the camera position and rotation in world axes)
        adds a Gaussian prior around ``guess``; ``data_weight`` scales the information of the
        map residuals against it.
        """
        c = self.config
        along_per_m, lateral = self.noise.sigmas(source)
        share = data_weight / len(surfels)  # every grid gives each point one residual
        T = guess.copy()
        info = np.zeros((6, 6))
        inliers = forward_inliers = 0
        it = 0
        for it in range(1, (max_iterations or c.max_iterations) + 1):  # noqa: B007
            R, t = T[:3, :3], T[:3, 3]
            world = source @ R.T + t
            ray = source @ R.T
            H, g = np.zeros((6, 6)), np.zeros(6)
            close = np.zeros(len(source))
            facing = np.zeros(len(source))
            forward = R[:, 2]
            for surf in surfels:
                ok, _, n, r, var = self.residuals(surf, world, ray, along_per_m, lateral)
                z = r / np.sqrt(var)
                w = share / (var * (1.0 + (z / c.robust_sigmas) ** 2))
                J = np.concatenate([n, np.cross(world[ok], n)], axis=1)  # d r / d(t, rotation)
                Jw = J * w[:, None]
                H += Jw.T @ J
                g += Jw.T @ r
                inside = np.abs(z) < 2.0
                close[ok] += inside / len(surfels)
                facing[ok] += (inside & (np.abs(n @ forward) > 0.5)) / len(surfels)
            info = H.copy()
            inliers = int(np.sum(close >= 0.5))
            forward_inliers = int(np.sum(facing >= 0.5))
            if inliers < 6:
                break
            if prior_information is not None:
                # Prior on the camera position and rotation around the guess (world axes).
                Jp = np.zeros((6, 6))
                Jp[:3, :3] = np.eye(3)
                Jp[:3, 3:] = -_skew(t)
                Jp[3:, 3:] = np.eye(3)
                e = np.r_[t - guess[:3, 3], axis_angle_from_rotation(R @ guess[:3, :3].T)]
                H += Jp.T @ prior_information @ Jp
                g += Jp.T @ prior_information @ e
            try:
                step = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                break
            T = make_pose(rotation_from_axis_angle(step[3:]), step[:3]) @ T
            T[:3, :3] = orthonormalize(T[:3, :3])
            if np.linalg.norm(step) < c.convergence:
                break
        return Registration(world_from_cam=T, inliers=inliers, points=int(len(source)),
                            information=info, iterations=it, forward_inliers=forward_inliers)

    def failure(self, reg: Registration, guess: np.ndarray) -> str:
        """Why a registration is not usable ('' when it is): ``too_few_points``,
        ``too_few_inliers`` or ``diverged`` (farther from the guess than the bounds)."""
        c = self.config
        if reg.points < c.min_points:
            return "too_few_points"
        if reg.inliers < c.min_inlier_fraction * reg.points:
            return "too_few_inliers"
        deviation = invert(guess) @ reg.world_from_cam
        if (not np.all(np.isfinite(reg.world_from_cam))
                or translation_norm(deviation) > c.max_deviation_m
                or math.degrees(rotation_angle(deviation)) > c.max_deviation_deg):
            return "diverged"
        return ""


@dataclass(eq=False)
class RegisteringPart:
    """What the parts that register against surfels (the local map, the pair fit) share:
    the settings, and what the first frame's calibration fixed (the noise model, the
    registration, the voxel size and the range)."""

    config: KissIcpConfig
    noise: StereoNoise
    registration: PointToPlane
    voxel_size_m: float
    max_depth_m: float

    def __post_init__(self) -> None:
        """Each part sets up its own state here."""
