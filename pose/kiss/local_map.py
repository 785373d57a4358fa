"""The local map: the surfel maps on shifted grids and what the last registration saw of them."""

from __future__ import annotations

import numpy as np

from .registration import RegisteringPart
from .surfels import StereoSurfelMap, Surfels, shifted_grids


class LocalMap(RegisteringPart):
    """The frames committed so far, as surfel maps on ``grids`` shifted voxel grids.

    A voxel is used once it was seen in two frames (a car driving along leaves single-frame
    voxels behind it), and a point enters the map only when it agrees with the surface
    already there (``map_gate_sigmas``) or falls where there is none (SGBM's streaks and
    moving objects do not). Voxels farther than 1.2 times the range from the camera go.
    """

    def __post_init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        """Empty the map (the frames are to be added again)."""
        self.grids: list[StereoSurfelMap] = shifted_grids(self.voxel_size_m, self.config.grids)
        self.frames = 0  # frames committed
        self.surfels: list[Surfels] = []  # of the last registration; gate the next commit

    def take_surfels(self) -> list[Surfels]:
        """The usable surfels of every grid now; the next :meth:`add` is gated by them."""
        c = self.config
        self.surfels = [g.surfels(c.min_surfel_points, min(c.min_surfel_frames, self.frames),
                                  c.max_planarity) for g in self.grids]
        return self.surfels

    def add(self, points_cam: np.ndarray, world_from_cam: np.ndarray, *,
            with_offset_gradient: bool) -> int:
        """Add a frame's camera-frame points at ``world_from_cam``; ``with_offset_gradient``:
        each point keeps its derivative by the disparity offset (the map then follows the
        offset's estimate). Returns the points the gate kept out (over all grids)."""
        c = self.config
        # Every point enters the moments (not one per voxel): the surfels' statistics need them.
        pts = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
        world = pts @ R.T + t
        ray = pts @ R.T  # the viewing ray, |p| long, in world axes
        weights, noise6, along_per_m, lateral = self.noise.statistics(pts, R)
        grad = self.noise.offset_gradient(pts) @ R.T if with_offset_gradient else None
        gate = c.map_gate_sigmas > 0 and len(self.surfels) == len(self.grids)
        rejected = 0
        for k, grid in enumerate(self.grids):
            keep = np.ones(len(pts), dtype=bool)
            if gate and len(self.surfels[k]):
                ok, _, _, r, var = self.registration.residuals(self.surfels[k], world, ray,
                                                               along_per_m, lateral)
                keep[ok] = np.abs(r) <= c.map_gate_sigmas * np.sqrt(var)
                rejected += int((~keep).sum())
            grid.add(world[keep], weights[keep], noise6[keep],
                     None if grad is None else grad[keep])
            grid.remove_far(t, 1.2 * self.max_depth_m)
        self.frames += 1
        return rejected

    def shift(self, delta_px: float) -> None:
        """Move every grid as its points move when the disparity offset grows by ``delta_px``."""
        for grid in self.grids:
            grid.shift(delta_px)
