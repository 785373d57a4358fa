"""The pose source a ``--pose`` spec names, and the pose stage's config."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError
from tsmap.pose.base import PoseSource
from tsmap.pose.combined import VoKissConfig, VoKissOdometry
from tsmap.pose.kiss import KissIcpConfig, KissIcpOdometry
from tsmap.pose.sources import FilePoses, GroundTruthPoses, IdentityPoses
from tsmap.pose.stereo_vo import StereoVO
from tsmap.pose.vo_config import StereoVOConfig

#: The pose specs :func:`make_pose_source` understands (``file:PATH`` takes a path).
POSE_SPECS = ("vo", "kiss", "vo+kiss", "gt", "identity", "file:PATH")


@dataclass
class PoseConfig:
    """Configuration of the pose stage, one sub-config per source kind.

    ``None`` sub-configs mean that source's defaults.
    """

    # --- user settings
    vo: StereoVOConfig | None = None
    """StereoVOConfig for ``vo`` and the VO half of ``vo+kiss`` (None: its defaults)."""
    kiss: KissIcpConfig | None = None
    """KissIcpConfig for ``kiss`` and the ICP half of ``vo+kiss`` (None: its defaults)."""
    combined: VoKissConfig | None = None
    """VoKissConfig: how ``vo+kiss`` weighs and gates the two (None: its defaults)."""

    # --- advanced
    file_tolerance_s: float = 0.02
    """``file:PATH`` with TUM poses: the largest timestamp gap accepted when matching frames."""

    def __post_init__(self) -> None:
        check_literals(self)
        if not self.file_tolerance_s >= 0:
            raise ConfigError.field("file_tolerance_s", self.file_tolerance_s, "seconds >= 0")


def make_pose_source(spec: str, *, sequence=None, config: PoseConfig | None = None) -> PoseSource:
    """Build the pose source named by ``spec`` (the ``--pose`` flag).

    ``spec`` is one of ``vo``, ``kiss``, ``vo+kiss``, ``gt``, ``identity`` or ``file:PATH``.
    ``sequence`` (a StereoSequence) is needed by ``gt`` (its ground-truth poses) and lends
    its timestamps to ``file:PATH`` with TUM files.
    """
    cfg = config or PoseConfig()
    text = str(spec).strip()
    key = text.lower()
    if key == "vo":
        return StereoVO(cfg.vo if cfg.vo is not None else StereoVOConfig())
    if key == "kiss":
        return KissIcpOdometry(cfg.kiss if cfg.kiss is not None else KissIcpConfig())
    if key in ("vo+kiss", "kiss+vo"):
        return VoKissOdometry(cfg.combined, vo_config=cfg.vo, kiss_config=cfg.kiss)
    if key == "gt":
        if sequence is None:
            raise ConfigError("--pose gt needs a sequence with ground-truth poses; none was given")
        return GroundTruthPoses(sequence)
    if key == "identity":
        return IdentityPoses()
    if key.startswith("file:"):
        path = text[len("file:"):].strip()
        if not path:
            raise ConfigError("--pose file:PATH needs a path after 'file:'")
        timestamps = None
        if sequence is not None:
            timestamps = np.asarray(sequence.timestamps(), dtype=np.float64)
        return FilePoses(path, timestamps=timestamps, tolerance_s=cfg.file_tolerance_s)
    raise ConfigError(f"unknown pose source {text!r}; expected one of {', '.join(POSE_SPECS)}")
