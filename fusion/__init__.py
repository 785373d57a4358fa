"""tsmap.fusion: TSDF fusion (Open3D VoxelBlockGrid), export, map accuracy, mesh rendering.

Names resolve lazily so that ``import tsmap.fusion`` stays cheap; Open3D itself is only
imported by the functions that need it.
"""

from __future__ import annotations

from tsmap.core.lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
