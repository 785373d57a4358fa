"""``tsmap synth``: write a synthetic sequence to disk in KITTI raw layout, with ground truth."""

from __future__ import annotations

import re
from pathlib import Path

from tsmap.core import ConfigError, OutputError

LOOPS = ("block", "orbit")
"""Scenes whose length is set by their laps, not by --frames."""


def parse_size(size: str) -> tuple[int, int]:
    """'375x1242' -> (375, 1242) as (height, width)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", size)
    if not m:
        raise ConfigError(f"--size {size!r}: expected HxW, e.g. 375x1242")
    return int(m.group(1)), int(m.group(2))


def synth_command(out: Path, frames: int | None, scene: str, size: str | None, seed: int,
                  laps: int = 1, revisit: str = "same") -> Path:
    """Render and write the sequence; returns the drive folder. ``frames`` None: 30 (street,
    handheld); block and orbit take their length from ``laps`` and refuse ``frames``."""
    from .datasets.synthetic import SCENES

    if scene not in SCENES:
        raise ConfigError(f"--scene {scene!r}: expected one of {', '.join(SCENES)}")
    if scene in LOOPS:
        if frames is not None:
            raise ConfigError(f"--frames {frames}: the {scene} scene's length is set by --laps")
        frames = 1  # unused by the loop scenes
    elif laps != 1 or revisit != "same":
        raise ConfigError(f"--laps/--revisit: only the {' and '.join(LOOPS)} scenes take them, "
                          f"not {scene!r}")
    frames = 30 if frames is None else frames
    if laps <= 0:
        raise ConfigError(f"--laps {laps}: must be a positive number of laps")
    if frames <= 0:
        raise ConfigError(f"--frames {frames}: must be a positive number of frames")
    height = width = None
    if size is not None:
        height, width = parse_size(size)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    from .datasets.synth_writer import write_kitti_raw
    from .datasets.synthetic import SyntheticConfig, make_synthetic

    seq = make_synthetic(SyntheticConfig(scene=scene, frames=frames, height=height, width=width,
                                         seed=seed, laps=laps, revisit=revisit))
    return write_kitti_raw(seq, out)
