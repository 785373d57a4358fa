"""What synthetic sequence to generate, and the renderer constants its modules share."""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from typing import Literal

import numpy as np
from tsmap.core import ConfigError
from tsmap.core.config import check_literals

Scene = Literal["street", "handheld", "block", "orbit"]
"""A scene name: one world of :mod:`.worlds` each."""

Revisit = Literal["same", "other_lane", "reverse"]
"""How the block scene's later laps come back (see :attr:`SyntheticConfig.revisit`)."""

SCENES: tuple[str, ...] = typing.get_args(Scene)
"""Scene names :class:`SyntheticConfig` accepts."""

MIN_SIZE = 96
"""Smallest image height and width the renderer accepts."""

NEAR = 0.05
"""Nearest depth (m) a ray may hit; no primitive is ever closer to a camera."""

CHUNK = 32768
"""Pixels per block in the renderer's inner loops: small enough to stay in cache."""

SMALL = 2048
"""Primitives covering fewer pixels than this are hit-tested and shaded in batches (per kind)
rather than one by one."""


@dataclass
class SyntheticConfig:
    """What synthetic sequence to generate."""

    # --- user settings
    scene: Scene = "street"
    """``street`` (car on a road, KITTI geometry), ``handheld`` (6-DoF motion in a room),
    ``block`` (``laps`` laps round a city block, KITTI geometry) or ``orbit`` (``laps``
    circles in the handheld room); block and orbit end back at their start."""
    frames: int = 60
    """Number of stereo pairs (street, handheld; block and orbit: set by ``laps``)."""
    laps: int = 1
    """block, orbit: times round the loop; the sequence ends where it started (the block: a
    415 m lap at 8-10 m/s; the orbit: 12 s a circle)."""
    revisit: Revisit = "same"
    """block: how laps after the first come back: ``same`` (same lane and direction, each lap
    ends at the start pose), ``other_lane`` (the last 40 m of lap 1 cross 3.5 m left to the
    other lane, the later laps stay there) or ``reverse`` (a slow U-turn at the start, then
    the later laps the other way round)."""
    seed: int = 0
    """Seed of the world layout, the motion and the sensor noise (same seed -> same bytes)."""
    height: int | None = None
    """Image height in pixels; None -> the scene default (375 street, 480 handheld)."""
    width: int | None = None
    """Image width in pixels; None -> the scene default (1242 street, 640 handheld)."""

    # --- advanced
    noise_std: float = 2.0
    """Gaussian sensor noise, standard deviation in uint8 levels (independent per eye/frame)."""
    exposure_gain_right: float = 1.04
    """Brightness gain of the right eye relative to the left (exposure difference)."""
    dynamic: bool = True
    """Include independently moving objects (cars in street, a floating box in handheld)."""
    fps: float = 10.0
    """Frame rate (Hz); sets the timestamps and the distance moved between frames."""
    threads: int = 2
    """Render the two eyes in parallel threads when > 1 (the same bytes as one thread)."""

    def __post_init__(self) -> None:
        check_literals(self)
        if not _is_int(self.frames) or self.frames < 1:
            raise ConfigError.field("frames", self.frames, "an integer >= 1")
        for name, v in (("height", self.height), ("width", self.width)):
            if v is not None and (not _is_int(v) or v < MIN_SIZE):
                raise ConfigError.field(name, v, f"an integer >= {MIN_SIZE} (or None for the "
                                        "scene default)")
        for name, v in (("noise_std", self.noise_std),
                        ("exposure_gain_right", self.exposure_gain_right), ("fps", self.fps)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                raise ConfigError.field(name, v, "a number")
        if not (self.noise_std >= 0 and math.isfinite(self.noise_std)):
            raise ConfigError.field("noise_std", self.noise_std, "a finite value >= 0")
        if not (self.exposure_gain_right > 0 and math.isfinite(self.exposure_gain_right)):
            raise ConfigError.field("exposure_gain_right", self.exposure_gain_right,
                                    "a finite value > 0")
        if not _is_int(self.laps) or self.laps < 1:
            raise ConfigError.field("laps", self.laps, "an integer >= 1")
        if not _is_int(self.threads) or self.threads < 1:
            raise ConfigError.field("threads", self.threads, "an integer >= 1")
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise ConfigError.field("fps", self.fps, "a finite value > 0")


def _is_int(v) -> bool:
    """An integer value (int, numpy integer or integral float), not a bool."""
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, np.integer)):
        return True
    return isinstance(v, (float, np.floating)) and math.isfinite(v) and float(v).is_integer()
