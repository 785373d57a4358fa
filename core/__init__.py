"""tsmap.core: the shared vocabulary of every room (types, errors, geometry)."""

from .errors import (
    CalibrationError,
    ConfigError,
    FrameError,
    OutputError,
    RangeError,
    SourceError,
    TsmapError,
    ViewerError,
    WeightsError,
)
from .types import DepthFrame, PoseEstimate, StereoCalib, StereoFrame

__all__ = [
    "CalibrationError",
    "ConfigError",
    "DepthFrame",
    "FrameError",
    "OutputError",
    "PoseEstimate",
    "RangeError",
    "SourceError",
    "StereoCalib",
    "StereoFrame",
    "TsmapError",
    "ViewerError",
    "WeightsError",
]
