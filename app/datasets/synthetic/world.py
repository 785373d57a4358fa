"""What every synthetic world is: static primitives and materials, a light, a camera path and
independently moving objects, all in the internal world W (x east, y north, z up).

A scene is one subclass of :class:`World` (see :mod:`.worlds` for the table of them). It
names its native calibration and map range, builds its content in :meth:`World._build` from
the world's random stream, and moves the left camera in :meth:`World.w_from_cam`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tsmap.core import StereoCalib

from .primitives import Builder, Primitives
from .road import Road
from .shading import Light
from .textures import MaterialTable

CAM_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""W_from_cam of a level camera looking along +y (cam x = east, cam y = down, cam z = north)."""


@dataclass
class DynamicObject:
    """Rigid parts (in the object's frame) moved by ``pose(t) -> W_from_object``."""

    parts: Primitives
    pose: Callable[[float], np.ndarray]  # t -> 4x4


class World(abc.ABC):
    """A generated scene plus its camera trajectory and moving objects (internal frame W).

    A subclass sets the class attributes ``calib`` and ``max_depth``; its :meth:`_build`
    adds primitives to ``self.b``, materials to ``self.mt`` and moving objects to
    ``self.dyn``, and sets ``self.light`` and ``self.extent`` (and ``self.road`` when the
    ground follows one). A scene that comes back to its start (block, orbit) sets
    ``self.frames`` from ``self.laps`` (and ``self.revisit``). Everything random is drawn from
    ``self.rng`` or from streams seeded
    by ``self.seed``, so the same seed builds the same world.
    """

    calib: StereoCalib
    """Native calibration of the scene's stereo rig."""
    max_depth: float
    """Default range (m) of the map truth (``visible_surface_samples``)."""

    def __init__(self, seed: int, frames: int, fps: float, dynamic: bool, laps: int = 1,
                 revisit: str = "same"):
        self.seed = seed
        self.laps, self.revisit = laps, revisit
        self.rng = np.random.default_rng([seed, 1])
        self.frames, self.fps = frames, fps
        self.duration = max(frames - 1, 0) / fps
        self.mt = MaterialTable()
        self.b = Builder()
        self.dyn: list[DynamicObject] = []
        self.road: Road | None = None
        self.light: Light
        self.extent: tuple[float, float, float, float]
        """(xmin, xmax, ymin, ymax) in W of the area the camera can see well (mesh ground)."""
        self._build(dynamic)  # a scene whose length is set by its laps resets self.frames
        self.statics = self.b.build()
        self.materials = self.mt.build()

    @abc.abstractmethod
    def _build(self, dynamic: bool) -> None:
        """Add the scene's primitives, materials, light and extent (and, when ``dynamic``, its
        moving objects)."""

    @abc.abstractmethod
    def w_from_cam(self, t: float) -> np.ndarray:
        """4x4 W_from_cam of the left camera at time ``t`` (s)."""

    def prims_at(self, t: float) -> tuple[Primitives, int]:
        """All primitives at time t (statics first) and the number of statics."""
        parts = [self.statics]
        for obj in self.dyn:
            T = obj.pose(t)
            q = obj.parts
            parts.append(Primitives(q.kind.copy(), q.center @ T[:3, :3].T + T[:3, 3],
                                    np.einsum("ij,njk->nik", T[:3, :3], q.rot), q.size.copy(),
                                    q.face_mat.copy(), q.dynamic.copy()))
        return Primitives.concat(parts), len(self.statics)
