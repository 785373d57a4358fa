"""tsmap: dense 3D maps from stereo video."""

try:
    from importlib.metadata import version as _version

    __version__ = _version("tsmap")
except Exception:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
