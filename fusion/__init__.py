"""tsmap.fusion: TSDF fusion (Open3D VoxelBlockGrid), export, map accuracy, mesh rendering.

Names resolve lazily so that ``import tsmap.fusion`` stays cheap; Open3D itself is only
imported by the functions that need it.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "TsdfConfig": "tsdf",
    "TsdfMap": "tsdf",
    "PointCloud": "types",
    "Mesh": "types",
    "write_ply": "export",
    "write_pcd": "export",
    "read_ply": "export",
    "map_accuracy": "evaluate",
    "cloud_to_reference": "evaluate",
    "render_mesh_png": "render",
    "remove_floaters": "cleanup",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'tsmap.fusion' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
