"""Keyframe selection by motion since the last keyframe (keyframe-based TSDF fusion, and the
keyframes a loop closure searches)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import relative_pose, rotation_angle


def _check_thresholds(translation_m: float, rotation_deg: float) -> None:
    if not translation_m >= 0:
        raise ConfigError.field("translation_m", translation_m, "metres >= 0")
    if not rotation_deg >= 0:
        raise ConfigError.field("rotation_deg", rotation_deg, "degrees >= 0")


@dataclass
class KeyframeConfig:
    """When a frame becomes a keyframe."""

    # --- user settings
    translation_m: float = 0.1
    """Camera travel since the last keyframe that makes a new one (m); 0 and 0: every frame."""
    rotation_deg: float = 15.0
    """Camera rotation since the last keyframe that makes a new one (degrees)."""

    def __post_init__(self) -> None:
        check_literals(self)
        _check_thresholds(self.translation_m, self.rotation_deg)


class KeyframeSelector:
    """A frame is a keyframe when it is the first one, or when the camera has moved at least
    ``translation_m`` or turned at least ``rotation_deg`` since the last keyframe.

    A threshold of 0 means "any motion"; both 0 make every frame a keyframe.
    """

    def __init__(self, translation_m: float = 0.1, rotation_deg: float = 15.0) -> None:
        _check_thresholds(translation_m, rotation_deg)
        self.translation_m = float(translation_m)
        self.rotation_deg = float(rotation_deg)
        self._rotation_rad = np.radians(rotation_deg)
        self._last: np.ndarray | None = None
        self.count = 0

    @classmethod
    def from_config(cls, config: KeyframeConfig) -> KeyframeSelector:
        return cls(config.translation_m, config.rotation_deg)

    @property
    def last(self) -> np.ndarray | None:
        """world_from_cam of the last keyframe (None before the first)."""
        return None if self._last is None else self._last.copy()

    def is_keyframe(self, world_from_cam: np.ndarray) -> bool:
        """Decide for the next frame's pose; a keyframe becomes the new reference."""
        T = np.asarray(world_from_cam, dtype=np.float64)
        take = self._last is None
        if not take:
            rel = relative_pose(self._last, T)
            take = bool(np.linalg.norm(rel[:3, 3]) >= self.translation_m
                        or rotation_angle(rel) >= self._rotation_rad)
        if take:
            self._last = T.copy()
            self.count += 1
        return take

    def reset(self) -> None:
        """Forget the last keyframe: the next frame is a keyframe."""
        self._last = None
        self.count = 0

    def snapshot(self) -> np.ndarray:
        """The last keyframe's 4 x 4 world_from_cam, or a (0, 4) array when there is none
        (for a run's resume file); :meth:`restore` reads it back."""
        return np.zeros((0, 4)) if self._last is None else self._last.copy()

    def restore(self, array: np.ndarray) -> None:
        """Continue after the keyframe a :meth:`snapshot` recorded."""
        last = np.asarray(array, dtype=np.float64)
        self._last = last.reshape(4, 4).copy() if last.size else None
