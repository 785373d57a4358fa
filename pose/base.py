"""The pose room's contract: the PoseSource protocol, its defaults, a constant-velocity prior.

Every pose source returns ``world_from_cam`` of the left camera with world = the first camera
of the run (so the first frame is identity). The pipeline (app/pipeline.py) calls, per frame:

1. ``prior(t)`` -> cur_from_prev predicted by constant velocity (identity at start), used by the
   depth network when the source cannot give a pose before depth;
2. ``update(frame, None)`` when ``before_depth`` (e.g. StereoVO tracks features on images);
3. ``update(frame, depth)`` when ``needs_depth`` (e.g. KISS-ICP registers the back-projected
   depth). A source with both flags (``vo+kiss``) sees both calls for the same frame.

Around these it asks every source the same questions (:class:`PoseSource`), and
:class:`PoseSourceBase` answers those a source has nothing to say to: no offset estimate, no
revised poses, nothing to save for a resume.

This module is light (numpy and tsmap.core only) and imports no source; the factory that
builds them is :mod:`tsmap.pose.factory`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import numpy as np
from tsmap.core.geometry import invert
from tsmap.core.types import DepthFrame, PoseEstimate, StereoFrame


@runtime_checkable
class PoseSource(Protocol):
    """Everything the pipeline asks of a pose source."""

    name: str
    """Short name written to PoseEstimate.source and the run's metrics ("vo", "kiss", ...)."""
    before_depth: bool
    """The pipeline calls ``update(frame, None)`` before the depth network runs."""
    needs_depth: bool
    """The pipeline calls ``update(frame, depth)`` after the depth network runs."""
    stats: dict
    """Counters for the run's metrics: at least ``frames`` and ``invalid``."""
    disparity_offset_px: float | None
    """The source's running estimate of the stereo pair's disparity offset (px); None: it makes
    none. With ``depth.disparity_offset_px`` null the pipeline adds it to every estimated
    disparity."""
    offset_pending: bool
    """True while the source's offset estimate may still arrive: the pipeline then holds the
    depths back rather than fuse them with an offset about to change."""

    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev for frame ``index`` by constant velocity (identity at start)."""
        ...

    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        """world_from_cam of the left camera for ``frame`` (identity on the first frame)."""
        ...

    def reset(self) -> None:
        """Forget all state; the next frame becomes the new world origin."""
        ...

    def frame_label(self, estimate: PoseEstimate) -> str:
        """What frames.csv records as the frame's ``pose_source``: for ``vo+kiss`` which of
        the two carried it (``vo``, ``fused``, ``kiss`` or ``prior``), else
        ``estimate.source``."""
        ...

    def take_revised_poses(self) -> dict[int, np.ndarray]:
        """{frame index: world_from_cam} of earlier frames revised since the last call."""
        ...

    def continue_with_offset(self, offset_px: float) -> None:
        """A re-started source of a resumed run continues with the offset the run reached."""
        ...

    def continue_with_motion(self, cur_from_prev: np.ndarray) -> None:
        """A re-started source of a resumed run, after its first frame, continues with the
        motion between the run's last two saved frames instead of starting at rest."""
        ...

    def snapshot(self) -> dict[str, np.ndarray]:
        """The source's state as arrays for the run's resume file ({}: nothing to restore)."""
        ...

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from a :meth:`snapshot` of a source with the same config."""
        ...


class PoseSourceBase(ABC):
    """The defaults of :class:`PoseSource`'s optional capabilities; a source subclasses it
    and overrides what it does."""

    name: str = "base"
    before_depth: bool = False
    needs_depth: bool = False
    stats: dict
    disparity_offset_px: float | None = None
    offset_pending: bool = False

    @abstractmethod
    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev for frame ``index`` by constant velocity (identity at start)."""

    @abstractmethod
    def update(self, frame: StereoFrame, depth: DepthFrame | None) -> PoseEstimate:
        """world_from_cam of the left camera for ``frame`` (identity on the first frame)."""

    @abstractmethod
    def reset(self) -> None:
        """Forget all state; the next frame becomes the new world origin."""

    def frame_label(self, estimate: PoseEstimate) -> str:
        return estimate.source

    def take_revised_poses(self) -> dict[int, np.ndarray]:
        return {}

    def continue_with_offset(self, offset_px: float) -> None:  # noqa: B027 (a default)
        """Nothing to continue: the source makes no offset estimate of its own."""

    def continue_with_motion(self, cur_from_prev: np.ndarray) -> None:  # noqa: B027
        """Nothing to continue: the source finds the motion from the images alone."""

    def snapshot(self) -> dict[str, np.ndarray]:
        return {}

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        if arrays:
            raise ValueError(f"{type(self).__name__} keeps no state to restore; got arrays "
                             f"{', '.join(sorted(arrays))}")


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
