"""Binary PLY (clouds and meshes) and PCD (clouds) writers, the streamed export of a whole map
(write_map_ply, with the clean-up of floaters), and a PLY reader.

The writers are plain numpy (structured arrays, binary_little_endian), so exporting needs no
Open3D; the files open in Open3D, MeshLab and CloudCompare. Every write goes to a temp file
next to the target and is renamed onto it, so an interrupted run never leaves half a file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tsmap.core import OutputError, TsmapError
from tsmap.core.geometry import voxel_keys
from tsmap.core.io import atomic_write

from .cleanup import on_kept_voxels, small_components
from .types import MapPieces, Mesh, PointCloud, to_uint8

__all__ = ["read_ply", "write_map_ply", "write_pcd", "write_ply", "write_ply_stream"]


def _check_vertices(points, colors, normals, what: str):
    P = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    C = np.asarray(colors)
    if C.shape != P.shape:
        raise OutputError(f"{what}: colours of shape {C.shape}, expected {P.shape}")
    if C.dtype != np.uint8:
        C = to_uint8(C) if np.issubdtype(C.dtype, np.floating) else C.astype(np.uint8)
    N = None
    if normals is not None:
        N = np.asarray(normals, dtype=np.float32)
        if N.shape != P.shape:
            raise OutputError(f"{what}: normals of shape {N.shape}, expected {P.shape}")
    return P, C, N


def _vertex_names(normals: bool) -> tuple[list[str], list[str]]:
    """(float properties, uchar properties) of a vertex, in file order."""
    return ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else []), ["red", "green", "blue"]


def _vertex_record(P, C, N) -> np.ndarray:
    floats, uchars = _vertex_names(N is not None)
    rec = np.empty(len(P), dtype=[(n, "<f4") for n in floats] + [(n, "u1") for n in uchars])
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    if N is not None:
        rec["nx"], rec["ny"], rec["nz"] = N[:, 0], N[:, 1], N[:, 2]
    rec["red"], rec["green"], rec["blue"] = C[:, 0], C[:, 1], C[:, 2]
    return rec


def _ply_header(n_vertices: int, normals: bool, n_faces: int | None) -> bytes:
    """The header of a binary PLY of ``n_vertices`` coloured vertices and, unless
    ``n_faces`` is None, that many triangles."""
    floats, uchars = _vertex_names(normals)
    lines = ["ply", "format binary_little_endian 1.0", "comment written by tsmap",
             f"element vertex {int(n_vertices)}"]
    lines += [f"property float {n}" for n in floats]
    lines += [f"property uchar {n}" for n in uchars]
    if n_faces is not None:
        lines += [f"element face {int(n_faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path, geometry: PointCloud | Mesh) -> Path:
    """Write a coloured cloud or mesh as binary little-endian PLY; returns the path."""
    path = Path(path)
    if isinstance(geometry, Mesh):
        P, C, N = _check_vertices(geometry.vertices, geometry.colors, geometry.normals, str(path))
        F = np.asarray(geometry.triangles).reshape(-1, 3)
        faces, n_faces = (lambda: (F,)), len(F)
    elif isinstance(geometry, PointCloud):
        P, C, N = _check_vertices(geometry.points, geometry.colors, geometry.normals, str(path))
        faces, n_faces = None, None
    else:
        raise OutputError(f"{path}: cannot write a {type(geometry).__name__} as PLY; expected "
                          "PointCloud or Mesh")
    return write_ply_stream(path, len(P), lambda: ((P, C, N),), normals=N is not None,
                            n_faces=n_faces, faces=faces)


def write_ply_stream(path, n_vertices: int, vertices, normals: bool, n_faces: int | None = None,
                     faces=None) -> Path:
    """Write a PLY whose vertices (and triangles) arrive in chunks, never all in memory.

    ``vertices()`` yields (points, colours, normals-or-None) chunks, ``faces()`` triangle
    index chunks (global vertex numbers); both are called once and must yield exactly
    ``n_vertices`` / ``n_faces`` rows. With ``normals`` every chunk must carry them.
    """
    path = Path(path)
    head = _ply_header(n_vertices, normals, n_faces if faces is not None else None)

    def write(fh) -> None:
        fh.write(head)
        written = 0
        for P, C, N in vertices():
            if not len(P):
                continue
            P, C, N = _check_vertices(P, C, N if normals else None, str(path))
            if normals and N is None:
                raise OutputError(f"{path}: a vertex chunk without normals")
            fh.write(_vertex_record(P, C, N).tobytes())
            written += len(P)
        if written != n_vertices:
            raise OutputError(f"{path}: {written} vertices written, {n_vertices} announced")
        if faces is None:
            return
        written = 0
        for F in faces():
            F = np.asarray(F).reshape(-1, 3)
            if not len(F):
                continue
            if F.min() < 0 or F.max() >= n_vertices:
                raise OutputError(f"{path}: triangle indices outside [0, {n_vertices})")
            rec = np.empty(len(F), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
            rec["n"] = 3
            rec["idx"] = F
            fh.write(rec.tobytes())
            written += len(F)
        if written != n_faces:
            raise OutputError(f"{path}: {written} triangles written, {n_faces} announced")

    atomic_write(path, write)
    return path


def write_map_ply(pieces: MapPieces, cloud_path, mesh_path, voxel_size: float,
                  min_component_triangles: int = 0) -> dict:
    """Write a map's cloud and mesh as PLY, one piece in memory at a time. With
    ``min_component_triangles`` > 1 the mesh's pieces of fewer triangles go, and the cloud
    points outside the voxels of the kept vertices with them; only the triangle indices of
    the whole map (and a mask per vertex and point) are held at once. Returns the written
    sizes and what was removed."""
    nv, nt = pieces.n_vertices, pieces.n_triangles
    clean = min_component_triangles > 1
    if clean:
        tris = np.concatenate([m.triangles.astype(np.int32 if nv < 2 ** 31 else np.int64)
                               for m in pieces.meshes(False)])
        keep_tri, keep_vert, removed = small_components(tris, nv, min_component_triangles)
        del tris
        new_id = np.cumsum(keep_vert) - 1
    else:
        keep_tri, keep_vert, removed = np.ones(nt, bool), np.ones(nv, bool), 0
    vs = float(voxel_size)
    kept_keys = []

    def vertices():
        start = 0
        for m in pieces.meshes(True):
            k = keep_vert[start:start + m.num_vertices]
            start += m.num_vertices
            if clean:
                kept_keys.append(np.unique(voxel_keys(m.vertices[k], vs)))
            yield (m.vertices[k], m.colors[k], None if m.normals is None else m.normals[k])

    def faces():
        start = 0
        for m in pieces.meshes(False):
            k = keep_tri[start:start + m.num_triangles]
            start += m.num_triangles
            yield new_id[m.triangles[k]] if clean else m.triangles

    n_vert, n_tri = int(keep_vert.sum()), int(keep_tri.sum())
    write_ply_stream(mesh_path, n_vert, vertices, normals=pieces.vertex_normals, n_faces=n_tri,
                     faces=faces)

    if clean:
        keys = np.unique(np.concatenate(kept_keys)) if kept_keys else np.zeros(0, np.int64)
        del kept_keys
        # The PLY header states the number of points: the masks first, kept for the write.
        masks = [on_kept_voxels(c.points, keys, vs) for c in pieces.clouds()]
        n_points = int(sum(int(m.sum()) for m in masks))
    else:
        n_points = pieces.n_points

    def points():
        for i, c in enumerate(pieces.clouds()):
            if clean:
                c = c.select(masks[i])
            yield c.points, c.colors, c.normals

    write_ply_stream(cloud_path, n_points, points, normals=pieces.point_normals)
    return {"cloud_points": n_points, "mesh_vertices": n_vert, "mesh_triangles": n_tri,
            "min_component_triangles": int(min_component_triangles),
            "components_removed": removed,
            "triangles_removed": int(nt - n_tri),
            "points_removed": int(pieces.n_points - n_points)}


def write_pcd(path, cloud: PointCloud) -> Path:
    """Write a coloured cloud as binary PCD v0.7 (PCL's packed-float ``rgb`` field)."""
    path = Path(path)
    if not isinstance(cloud, PointCloud):
        raise OutputError(f"{path}: PCD holds point clouds; got {type(cloud).__name__}")
    P, C, N = _check_vertices(cloud.points, cloud.colors, cloud.normals, str(path))
    names = ["x", "y", "z"] + (["normal_x", "normal_y", "normal_z"] if N is not None else [])
    rec = np.empty(len(P), dtype=[(n, "<f4") for n in names] + [("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    if N is not None:
        rec["normal_x"], rec["normal_y"], rec["normal_z"] = N[:, 0], N[:, 1], N[:, 2]
    rec["rgb"] = (C[:, 0].astype(np.uint32) << 16) | (C[:, 1].astype(np.uint32) << 8) | C[:, 2]
    allnames = names + ["rgb"]
    head = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(allnames),
        "SIZE " + " ".join("4" for _ in allnames),
        # rgb is 4 bytes read as a float whose bits are 0x00RRGGBB (the PCL convention).
        "TYPE " + " ".join("F" for _ in allnames),
        "COUNT " + " ".join("1" for _ in allnames),
        f"WIDTH {len(P)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(P)}",
        "DATA binary",
    ]) + "\n"

    def write(fh) -> None:
        fh.write(head.encode("ascii"))
        fh.write(rec.tobytes())

    atomic_write(path, write)
    return path


def _ply_has_faces(path: Path) -> bool:
    """Whether a PLY header declares a non-empty face element (True when unsure)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return True  # let Open3D decide and report
    for line in head[:end].decode("ascii", "replace").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[:2] == ["element", "face"]:
            return parts[2] != "0"
    return False


def read_ply(path) -> PointCloud | Mesh:
    """Read a PLY (any flavour Open3D reads): a Mesh when it has faces, else a PointCloud."""
    import open3d as o3d  # heavy: only readers need it

    path = Path(path)
    if not path.is_file():
        raise TsmapError(f"{path}: no such PLY file")
    # Open3D's mesh reader warns on a file without faces: the header says which reader fits.
    mesh = o3d.io.read_triangle_mesh(str(path)) if _ply_has_faces(path) else None
    if mesh is not None and len(mesh.triangles):
        V = np.asarray(mesh.vertices, dtype=np.float32)
        C = (to_uint8(np.asarray(mesh.vertex_colors)) if mesh.has_vertex_colors()
             else np.zeros_like(V, dtype=np.uint8))
        N = np.asarray(mesh.vertex_normals, dtype=np.float32) if mesh.has_vertex_normals() else None
        return Mesh(V, np.asarray(mesh.triangles, dtype=np.int32), C, N)
    pcd = o3d.io.read_point_cloud(str(path))
    P = np.asarray(pcd.points, dtype=np.float32)
    if len(P) == 0 and path.stat().st_size > 200:
        with open(path, "rb") as fh:
            if fh.read(3) != b"ply":
                raise TsmapError(f"{path}: not a PLY file (no 'ply' magic)")
    C = (to_uint8(np.asarray(pcd.colors)) if pcd.has_colors()
         else np.zeros_like(P, dtype=np.uint8))
    N = np.asarray(pcd.normals, dtype=np.float32) if pcd.has_normals() else None
    return PointCloud(P, C, N)
