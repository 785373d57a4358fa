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
    """A configuration value or file that is invalid.

    A config dataclass that rejects one of its own fields raises :meth:`field` with the
    field's name; whoever built it inside a larger tree (the YAML loader, ``--set``) re-raises
    it :meth:`under` the section's path, so the message names the whole key path:
    ``pose.kiss.stride=0: expected an integer >= 1``.
    """

    def __init__(self, message: str, *, key: str | None = None, value: object = None,
                 expected: str | None = None) -> None:
        super().__init__(message)
        self.key = key
        self.value = value
        self.expected = expected

    @classmethod
    def field(cls, key: str, value: object, expected: str) -> ConfigError:
        """``key=value: expected ...`` for one field (``key`` relative to its config)."""
        return cls(f"{key}={value!r}: expected {expected}", key=key, value=value,
                   expected=expected)

    def under(self, prefix: str) -> ConfigError:
        """The same error with its key below ``prefix`` (a field error; others as they are)."""
        if self.key is None or self.expected is None or not prefix:
            return self
        return ConfigError.field(f"{prefix}.{self.key}", self.value, self.expected)


class WeightsError(TsmapError):
    """A weights/checkpoint file that is missing, unreadable or of the wrong architecture."""


class OutputError(TsmapError):
    """An output location that cannot be used (exists and is not a run, not writable, ...)."""


class ViewerError(TsmapError):
    """A viewer that cannot be started or reached."""
