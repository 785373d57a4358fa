"""The synthetic worlds by scene name.

A new scene is a :class:`~.world.World` subclass in a module of its own, an entry in
:data:`WORLDS` and its name in :data:`.config.Scene` (tests check that the two agree).
"""

from __future__ import annotations

from tsmap.core import ConfigError, StereoCalib

from .block import BlockWorld
from .handheld import HandheldWorld, OrbitWorld
from .street import StreetWorld
from .world import World

WORLDS: dict[str, type[World]] = {"street": StreetWorld, "handheld": HandheldWorld,
                                  "block": BlockWorld, "orbit": OrbitWorld}
"""The world class of each scene name."""


def world_class(scene: str) -> type[World]:
    """The :class:`World` subclass of scene ``scene``."""
    try:
        return WORLDS[scene]
    except KeyError:
        raise ConfigError.field("scene", scene, "one of " + ", ".join(WORLDS)) from None


def default_calib(scene: str) -> StereoCalib:
    """The scene's native calibration (street, block: KITTI colour pair; handheld,
    orbit: 90 deg VGA)."""
    return world_class(scene).calib
