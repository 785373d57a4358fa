"""The depth room's contract: what the pipeline calls on a depth estimator.

An estimator turns a rectified StereoFrame into a DepthFrame (or None: no depth for this
frame). A temporal estimator (TemporalStereo) carries state from frame to frame, built in
the camera the pose prior implied; when the pose source refines that pose after depth, the
pipeline hands the correction to :meth:`reanchor`. Light on purpose: numpy and core only.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from tsmap.core.types import DepthFrame, StereoFrame


@runtime_checkable
class DepthEstimator(Protocol):
    """Everything the pipeline uses of a depth estimator."""

    name: str
    """Short name for logs and the run's manifest: ``sgbm``, ``temporalstereo``, ``gt``."""
    stateful: bool
    """Carries temporal state between frames (a resume warms it up on the last saved frame)."""
    precision: str
    """The precision the network runs at (``fp32``, ``bf16``), or "" for a classical one."""
    backend: str
    """The runtime the network's inference runs on, or "" where that is the estimator's own
    library (OpenCV, torch): tsmap bench names it then."""
    weights: str
    """The weights file it runs, or "" where there is none."""
    adapter: object | None
    """The OnlineAdapter learning from the frames (``--adapt``), or None."""
    last_adapt: object | None
    """The adaptation record of the last call when it adapted, else None."""
    last_adapt_ms: float
    """Milliseconds the last call spent adapting (reported as its own stage)."""

    def __call__(self, frame: StereoFrame,
                 cur_from_prev: np.ndarray | None = None) -> DepthFrame | None:
        """Depth of ``frame``; ``cur_from_prev`` is the camera motion since the last frame."""
        ...

    def reset(self) -> None:
        """Forget any temporal state; the next frame runs as a single pair."""
        ...

    def reanchor(self, correction: np.ndarray) -> None:
        """Move the state built for the frame just processed into its refined camera
        (``correction`` = cam_refined_from_cam_used, 4x4)."""
        ...


class DepthEstimatorBase:
    """Defaults of the optional parts of :class:`DepthEstimator`: a stateless, classical
    estimator that never adapts."""

    name: str = "depth"
    stateful: bool = False
    precision: str = ""
    backend: str = ""
    weights: str = ""
    adapter: object | None = None
    last_adapt: object | None = None
    last_adapt_ms: float = 0.0

    def reset(self) -> None:
        """Nothing is carried between frames."""

    def reanchor(self, correction: np.ndarray) -> None:
        """Nothing is carried between frames, so nothing moves."""
