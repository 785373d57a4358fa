"""tsmap.viewers: the Viewer protocol, NullViewer and the Rerun viewer.

``base`` and ``paths`` are light and re-exported directly; the Rerun viewer is re-exported
lazily so importing this package never imports rerun or cv2.
"""

from . import paths
from .base import DEFAULT_CONNECT_URL, RERUN_MODES, NullViewer, RerunConfig, Viewer, ViewerBase

_LAZY = {"RerunViewer", "open_viewer", "build_blueprint", "APPLICATION_ID"}

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_CONNECT_URL",
    "NullViewer",
    "RERUN_MODES",
    "RerunConfig",
    "RerunViewer",
    "Viewer",
    "ViewerBase",
    "build_blueprint",
    "open_viewer",
    "paths",
]


def __getattr__(name: str):
    if name in _LAZY:
        from . import rerun_viewer

        return getattr(rerun_viewer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
