"""The pose room's contract: the PoseSource protocol, a constant-velocity prior, the factory.

Every pose source returns ``world_from_cam`` of the left camera with world = the first camera
of the run (so the first frame is identity). The pipeline (app/pipeline.py) calls, per frame:

1. ``prior(t)`` -> cur_from_prev predicted by constant velocity (identity at start), used by the
   depth network when the source cannot give a pose before depth;
2. ``update(frame, None)`` when ``before_depth`` (e.g. StereoVO tracks features on images);
3. ``update(frame, depth)`` when ``needs_depth`` (e.g. KISS-ICP registers the back-projected
   depth). A source with both flags (``vo+kiss``) sees both calls for the same frame.

A source that estimates the stereo pair's disparity offset (StereoVO's bundle adjustment,
and so ``vo+kiss``) exposes ``disparity_offset_px`` (float, its running estimate); the
pipeline adds it to every estimated disparity when ``depth.disparity_offset_px`` is null.

A source may also keep ``frame_info``, a dict about its last frame; its ``winner`` (for
``vo+kiss``: ``vo``, ``fused``, ``kiss`` or ``prior``) is what the pipeline records as the
frame's ``pose_source`` (frames.csv, metrics.json, the Rerun timeline); without it the
estimate's ``source`` is recorded.

A source that revises earlier frames' poses (KISS-ICP registers its first frames again once
it applies its estimated offset) exposes ``take_revised_poses()``: {frame index:
world_from_cam} since the last call. After each update the pipeline takes them into its
records, the depths still waiting to be fused and the viewer's path.

This module is light (numpy and tsmap.core only); the sources that need kiss_icp or cv2 are
imported inside :func:`make_pose_source`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert
from tsmap.core.types import DepthFrame, PoseEstimate, StereoFrame

if TYPE_CHECKING:
    from tsmap.pose.combined import VoKissConfig
    from tsmap.pose.kiss import KissIcpConfig

#: The pose specs :func:`make_pose_source` understands (``file:PATH`` takes a path).
POSE_SPECS = ("vo", "kiss", "vo+kiss", "gt", "identity", "file:PATH")


@runtime_checkable
class PoseSource(Protocol):
    """What the pipeline needs from a pose source."""

    name: str
    """Short name written to PoseEstimate.source and the run's metrics ("vo", "kiss", ...)."""
    before_depth: bool
    """The pipeline calls ``update(frame, None)`` before the depth network runs."""
    needs_depth: bool
    """The pipeline calls ``update(frame, depth)`` after the depth network runs."""
    stats: dict
    """Counters for the run's metrics: at least ``frames`` and ``invalid``."""

    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev for frame ``index`` by constant velocity (identity at start)."""
        ...

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        """world_from_cam of the left camera for ``frame`` (identity on the first frame)."""
        ...

    def reset(self) -> None:
        """Forget all state; the next frame becomes the new world origin."""
        ...


class ConstantVelocityPrior:
    """Constant-velocity motion model over a stream of world_from_cam poses.

    ``push`` each frame's final pose; ``predict`` gives the next frame's cur_from_prev as the
    last observed relative motion (identity until two poses are known), and
    ``predict_world_from_cam`` the next pose, ``last @ inv(cur_from_prev)``.
    """

    def __init__(self) -> None:
        self._last: np.ndarray | None = None
        self._cur_from_prev = np.eye(4)
        self._count = 0

    @property
    def last(self) -> np.ndarray | None:
        """The most recently pushed world_from_cam (None before the first push)."""
        return None if self._last is None else self._last.copy()

    @property
    def count(self) -> int:
        """How many poses have been pushed since the last reset."""
        return self._count

    def push(self, world_from_cam: np.ndarray) -> None:
        """Record the pose of the frame just processed."""
        T = np.asarray(world_from_cam, dtype=np.float64).reshape(4, 4)
        if self._last is not None:
            self._cur_from_prev = invert(T) @ self._last
        self._last = T.copy()
        self._count += 1

    def predict(self) -> np.ndarray:
        """cur_from_prev expected for the next frame: the last relative motion."""
        return self._cur_from_prev.copy()

    def predict_world_from_cam(self) -> np.ndarray:
        """world_from_cam expected for the next frame (identity before the first push)."""
        if self._last is None:
            return np.eye(4)
        return self._last @ invert(self._cur_from_prev)

    def reset(self) -> None:
        """Forget the motion history."""
        self._last = None
        self._cur_from_prev = np.eye(4)
        self._count = 0

    def snapshot(self) -> dict[str, np.ndarray]:
        """The model as plain arrays (for a run's resume file); ``restore`` reads them back."""
        return {"last": np.zeros((0, 4)) if self._last is None else self._last.copy(),
                "cur_from_prev": self._cur_from_prev.copy(), "count": np.array(self._count)}

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        last = np.asarray(arrays["last"], dtype=np.float64)
        self._last = last.reshape(4, 4).copy() if last.size else None
        self._cur_from_prev = np.asarray(arrays["cur_from_prev"], dtype=np.float64).copy()
        self._count = int(arrays["count"])


def update_with_depth(source: PoseSource, frame, depth):
    """One frame's pose when its depth is already known: ``update(frame, None)`` if the
    source answers before depth, then ``update(frame, depth)`` if it needs depth, the calls
    the pipeline makes around the depth stage (for offline drivers: benchmarks, tests)."""
    estimate = None
    if source.before_depth:
        estimate = source.update(frame, None)
    if source.needs_depth:
        estimate = source.update(frame, depth)
    return estimate


def new_stats() -> dict:
    """The counters every pose source keeps (sources may add their own keys)."""
    return {"frames": 0, "invalid": 0, "reinitialisations": 0}


@dataclass
class PoseConfig:
    """Configuration of the pose stage, one sub-config per source kind.

    ``None`` sub-configs mean that source's defaults.
    """

    vo: Any = None
    """StereoVOConfig for ``vo`` and the VO half of ``vo+kiss`` (None: its defaults)."""
    kiss: KissIcpConfig | None = None
    """KissIcpConfig for ``kiss`` and the ICP half of ``vo+kiss`` (None: its defaults)."""
    combined: VoKissConfig | None = None
    """VoKissConfig: how ``vo+kiss`` weighs and gates the two (None: its defaults)."""
    file_tolerance_s: float = 0.02
    """``file:PATH`` with TUM poses: the largest timestamp gap accepted when matching frames."""


def make_pose_source(spec: str, *, sequence=None, config: PoseConfig | None = None) -> PoseSource:
    """Build the pose source named by ``spec`` (the ``--pose`` flag).

    ``spec`` is one of ``vo``, ``kiss``, ``vo+kiss``, ``gt``, ``identity`` or ``file:PATH``.
    ``sequence`` (a StereoSequence) is needed by ``gt`` (its ground-truth poses) and lends
    timestamps to ``file:PATH`` with TUM files.
    """
    cfg = config or PoseConfig()
    text = str(spec).strip()
    key = text.lower()
    if key == "vo":
        from tsmap.pose.stereo_vo import StereoVO, StereoVOConfig

        return StereoVO(cfg.vo if cfg.vo is not None else StereoVOConfig())
    if key == "kiss":
        from tsmap.pose.kiss import KissIcpConfig, KissIcpOdometry

        return KissIcpOdometry(cfg.kiss if cfg.kiss is not None else KissIcpConfig())
    if key in ("vo+kiss", "kiss+vo"):
        from tsmap.pose.combined import VoKissOdometry

        return VoKissOdometry(cfg.combined, vo_config=cfg.vo, kiss_config=cfg.kiss)
    if key == "gt":
        from tsmap.pose.sources import GroundTruthPoses

        if sequence is None:
            raise ConfigError("--pose gt needs a sequence with ground-truth poses; none was given")
        return GroundTruthPoses(sequence)
    if key == "identity":
        from tsmap.pose.sources import IdentityPoses

        return IdentityPoses()
    if key.startswith("file:"):
        from tsmap.pose.sources import FilePoses

        path = text[len("file:"):].strip()
        if not path:
            raise ConfigError("--pose file:PATH needs a path after 'file:'")
        timestamps = None
        if sequence is not None and hasattr(sequence, "timestamps"):
            timestamps = np.asarray(sequence.timestamps(), dtype=np.float64)
        return FilePoses(path, timestamps=timestamps, tolerance_s=cfg.file_tolerance_s)
    raise ConfigError(f"unknown pose source {text!r}; expected one of {', '.join(POSE_SPECS)}")
