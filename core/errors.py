"""Errors a user can cause. The CLI prints ``str(err)`` on one line and exits with code 2."""

from __future__ import annotations


class TsmapError(Exception):
    """Base of every error caused by input, configuration or environment (not by a bug)."""

    exit_code = 2


class SourceError(TsmapError):
    """A dataset path or name that matches no known layout, or a sequence that cannot be read."""


class CalibrationError(TsmapError):
    """A calibration file or key that is missing or malformed."""


class FrameError(TsmapError):
    """A frame that cannot be read, is truncated, or disagrees in size with its pair."""


class RangeError(TsmapError):
    """A frame range (``--start``/``--frames``) outside the sequence."""


class ConfigError(TsmapError):
    """A configuration value or file that is invalid."""


class WeightsError(TsmapError):
    """A weights/checkpoint file that is missing, unreadable or of the wrong architecture."""


class OutputError(TsmapError):
    """An output location that cannot be used (exists and is not a run, not writable, ...)."""


class ViewerError(TsmapError):
    """A viewer that cannot be started or reached."""
