"""Keyframe selection by motion since the last keyframe (for keyframe-based TSDF fusion)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert, rotation_angle, translation_norm


@dataclass
class KeyframeConfig:
    """When a frame becomes a keyframe."""

    translation_m: float = 0.1
    """Camera travel since the last keyframe that makes a new one (m); 0 and 0: every frame."""
    rotation_deg: float = 15.0
    """Camera rotation since the last keyframe that makes a new one (degrees)."""


class KeyframeSelector:
    """A frame is a keyframe when it is the first one, or when the camera has moved at least
    ``translation_m`` or turned at least ``rotation_deg`` since the last keyframe.

    A threshold of 0 means "any motion"; both 0 make every frame a keyframe.
    """

    def __init__(self, translation_m: float = 0.1, rotation_deg: float = 15.0) -> None:
        if translation_m < 0 or rotation_deg < 0:
            raise ConfigError(
                f"keyframe thresholds must be >= 0, got translation {translation_m} m, "
                f"rotation {rotation_deg} deg"
            )
        self.translation_m = float(translation_m)
        self.rotation_deg = float(rotation_deg)
        self._last: np.ndarray | None = None
        self.count = 0

    @classmethod
    def from_config(cls, config: KeyframeConfig) -> KeyframeSelector:
        return cls(config.translation_m, config.rotation_deg)

    def is_keyframe(self, world_from_cam: np.ndarray) -> bool:
        """Decide for the next frame's pose; a keyframe becomes the new reference."""
        T = np.asarray(world_from_cam, dtype=np.float64)
        if self._last is None or (self.translation_m == 0 and self.rotation_deg == 0):
            take = True
        else:
            rel = invert(self._last) @ T
            take = (translation_norm(rel) >= self.translation_m
                    or np.degrees(rotation_angle(rel)) >= self.rotation_deg)
        if take:
            self._last = T.copy()
            self.count += 1
        return take

    def reset(self) -> None:
        """Forget the last keyframe: the next frame is a keyframe."""
        self._last = None
        self.count = 0
