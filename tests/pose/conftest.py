"""Fixtures of the pose tests: a synthetic street drive with exact depth and poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from tsmap.core.geometry import disparity_to_depth
from tsmap.core.types import DepthFrame, StereoFrame


@dataclass
class SyntheticRun:
    frames: list[StereoFrame]
    depths: list[DepthFrame]
    poses: np.ndarray


def gt_depth(frame: StereoFrame) -> DepthFrame:
    """The DepthFrame of a frame's exact disparity."""
    d = frame.gt_disparity
    z = disparity_to_depth(d, frame.calib.fx, frame.calib.baseline_m)
    return DepthFrame(disparity=d, depth_m=z, valid=z > 0)


@pytest.fixture(scope="session")
def street_run() -> SyntheticRun:
    """30 frames (~33 m) of the synthetic street at 480x160, moving cars included."""
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic

    seq = make_synthetic(SyntheticConfig(scene="street", frames=30, height=160, width=480))
    frames = [seq[i] for i in range(len(seq))]
    return SyntheticRun(frames, [gt_depth(f) for f in frames], np.asarray(seq.gt_poses()))
