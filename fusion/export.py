"""Binary PLY (clouds and meshes) and PCD (clouds) writers, the streamed export of a whole map
(write_map_ply, with the clean-up of floaters), and a PLY reader.

The writers are plain numpy (structured arrays, binary_little_endian), so exporting needs no
Open3D; the files open in Open3D, MeshLab and CloudCompare. Every write goes to a temp file
next to the target and is renamed onto it, so an interrupted run never leaves half a file.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from tsmap.core import OutputError, TsmapError
from tsmap.core.geometry import voxel_keys
from tsmap.core.io import atomic_write

from .cleanup import PieceComponents, on_kept_voxels
from .types import MapPieces, Mesh, PointCloud, to_uint8

__all__ = ["PlyChunks", "read_ply", "write_map_ply", "write_pcd", "write_ply",
           "write_ply_stream"]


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


# The cloud's clean-up tests each point's voxel against the set of voxels of the kept mesh
# vertices; that set is split by a hash of the key into buckets of at most this many keys
# (16 MiB), each built from a file and held alone.
_KEYS_PER_BUCKET = 1 << 21


def write_map_ply(pieces: MapPieces, cloud_path, mesh_path, voxel_size: float,
                  min_component_triangles: int = 0) -> dict:
    """Write a map's cloud and mesh as PLY, one piece in memory at a time. With
    ``min_component_triangles`` > 1 the mesh's pieces of fewer triangles go, and the cloud
    points outside the voxels of the kept vertices with them: the same files
    remove_floaters and write_ply give for the whole map, written from the pieces with the
    bookkeeping in temporary files beside ``mesh_path`` (a keep flag per vertex and point,
    a label per triangle, the kept voxels). Returns the written sizes and what was removed."""
    if min_component_triangles > 1:
        folder = Path(mesh_path).parent
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".export-", dir=folder) as tmp:
            return _write_cleaned(pieces, cloud_path, mesh_path, float(voxel_size),
                                  int(min_component_triangles), Path(tmp))
    write_ply_stream(mesh_path, pieces.n_vertices,
                     lambda: ((m.vertices, m.colors, m.normals) for m in pieces.meshes(True)),
                     normals=pieces.vertex_normals, n_faces=pieces.n_triangles,
                     faces=lambda: (m.triangles for m in pieces.meshes(False)))
    write_ply_stream(cloud_path, pieces.n_points,
                     lambda: ((c.points, c.colors, c.normals) for c in pieces.clouds()),
                     normals=pieces.point_normals)
    return {"cloud_points": pieces.n_points, "mesh_vertices": pieces.n_vertices,
            "mesh_triangles": pieces.n_triangles,
            "min_component_triangles": int(min_component_triangles),
            "components_removed": 0, "triangles_removed": 0, "points_removed": 0}


def _read_flags(path: Path, start: int, count: int) -> np.ndarray:
    return np.fromfile(path, dtype=np.bool_, count=count, offset=start)


def _bucket(keys: np.ndarray, buckets: int) -> np.ndarray:
    # Fibonacci hashing: neighbouring voxels spread over the buckets.
    mixed = keys.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    return ((mixed >> np.uint64(40)) % np.uint64(buckets)).astype(np.int64)


def _write_cleaned(pieces: MapPieces, cloud_path, mesh_path, vs: float, min_tri: int,
                   tmp: Path) -> dict:
    # Each piece's vertex count and smallest vertex number; ``low[j]``, the smallest any
    # piece from j on names, bounds the window of vertices still open to later triangles.
    spans = []
    for m in pieces.meshes(True):
        lo = int(m.triangles.min()) if m.num_triangles else np.iinfo(np.int64).max
        spans.append((m.num_vertices, m.num_triangles, lo))
    n_vertices = np.array([s[0] for s in spans], np.int64)
    starts = np.concatenate([[0], np.cumsum(n_vertices)])
    low = np.minimum.accumulate(np.array([s[2] for s in spans] + [int(starts[-1])],
                                         np.int64)[::-1])[::-1]

    # Labels of every triangle, piece by piece, then each label's keep flag.
    components = PieceComponents(low[:-1])
    label_files = []
    for j, m in enumerate(pieces.meshes(False)):
        label_files.append(tmp / f"labels_{j:06d}.npy")
        np.save(label_files[-1], components.add(m.triangles, n_vertices[j]))
    keep_label, removed = components.resolve(min_tri)
    del components

    # A vertex is kept when a kept triangle uses it; its flag is final once no later piece
    # can name it, and goes to the flag file in vertex order.
    flag_path = tmp / "vertex_keep.bin"
    n_tri = 0
    with open(flag_path, "wb") as fh:
        base, window = 0, np.zeros(0, bool)
        for j, m in enumerate(pieces.meshes(False)):
            window = np.concatenate([window, np.zeros(int(n_vertices[j]), bool)])
            keep = keep_label[np.load(label_files[j])]
            n_tri += int(keep.sum())
            window[m.triangles[keep].reshape(-1) - base] = True
            nxt = min(int(low[j + 1]), int(starts[j + 1]))
            fh.write(window[:nxt - base].tobytes())
            window, base = window[nxt - base:], nxt
        fh.write(window.tobytes())
    n_vert = int(sum(int(_read_flags(flag_path, int(a), int(b - a)).sum())
                     for a, b in zip(starts[:-1], starts[1:], strict=True)))

    buckets = max(1, -(-n_vert // _KEYS_PER_BUCKET))
    key_files = [tmp / f"keys_{b:04d}.bin" for b in range(buckets)]
    for f in key_files:
        f.touch()

    def vertices():
        for j, m in enumerate(pieces.meshes(True)):
            k = _read_flags(flag_path, int(starts[j]), int(n_vertices[j]))
            keys = np.unique(voxel_keys(m.vertices[k], vs))
            which = _bucket(keys, buckets)
            for b in np.unique(which):
                with open(key_files[b], "ab") as fh:
                    fh.write(keys[which == b].tobytes())
            yield (m.vertices[k], m.colors[k], None if m.normals is None else m.normals[k])

    def faces():
        kept_before, at = 0, 0  # kept vertices numbered below ``at``
        for j, m in enumerate(pieces.meshes(False)):
            keep = keep_label[np.load(label_files[j])]
            if not keep.any():
                continue
            tris = m.triangles[keep]
            first = int(low[j])  # no smaller than any number this piece or a later one names
            kept_before += int(_read_flags(flag_path, at, first - at).sum())
            at = first
            flags = _read_flags(flag_path, first, int(tris.max()) + 1 - first)
            new_id = kept_before + np.cumsum(flags) - 1
            yield new_id[tris - first]

    write_ply_stream(mesh_path, n_vert, vertices, normals=pieces.vertex_normals,
                     n_faces=n_tri, faces=faces)

    # The cloud's keep flags, one bucket of kept voxels at a time (the PLY header states
    # the number of points, so they are all decided before the write).
    point_path = tmp / "point_keep.bin"
    point_path.write_bytes(b"")
    n_points = 0
    for b in range(buckets):
        kept = np.unique(np.fromfile(key_files[b], dtype=np.int64))
        key_files[b].unlink()
        with open(point_path, "r+b") as fh:
            for c in pieces.clouds():
                keys = voxel_keys(c.points, vs)
                mine = _bucket(keys, buckets) == b
                at = fh.tell()
                flags = (np.zeros(len(c), bool) if b == 0
                         else np.frombuffer(fh.read(len(c)), dtype=np.bool_).copy())
                flags[mine] = on_kept_voxels(c.points[mine], kept, vs)
                fh.seek(at)
                fh.write(flags.tobytes())
                if b == buckets - 1:
                    n_points += int(np.count_nonzero(flags))

    def points():
        at = 0
        for c in pieces.clouds():
            flags = _read_flags(point_path, at, len(c))
            at += len(c)
            c = c.select(flags)
            yield c.points, c.colors, c.normals

    write_ply_stream(cloud_path, n_points, points, normals=pieces.point_normals)
    return {"cloud_points": n_points, "mesh_vertices": n_vert, "mesh_triangles": n_tri,
            "min_component_triangles": int(min_tri), "components_removed": removed,
            "triangles_removed": int(pieces.n_triangles - n_tri),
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


class PlyChunks:
    """A binary little-endian PLY of coloured vertices and triangles (what write_ply and
    write_map_ply write) read a range at a time, never whole: for evaluating and rendering a
    map of any length. Other layouts are refused (read them with read_ply)."""

    _TYPES = {"float": "<f4", "uchar": "u1"}

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise TsmapError(f"{self.path}: no such PLY file")
        with open(self.path, "rb") as fh:
            head = fh.read(65536)
        end = head.find(b"end_header\n")
        lines = head[:max(end, 0)].decode("ascii", "replace").splitlines()
        if not head.startswith(b"ply") or end < 0 or "format binary_little_endian 1.0" not in lines:
            raise TsmapError(f"{self.path}: not a binary little-endian PLY")
        fields, element = [], None
        self.n_vertices = self.n_faces = 0
        for line in lines:
            parts = line.split()
            if parts[:1] == ["element"]:
                element = parts[1]
                if element == "vertex":
                    self.n_vertices = int(parts[2])
                elif element == "face":
                    self.n_faces = int(parts[2])
                else:
                    raise TsmapError(f"{self.path}: element {element!r}; expected vertex, face")
            elif parts[:1] == ["property"] and element == "vertex":
                if parts[1] not in self._TYPES:
                    raise TsmapError(f"{self.path}: vertex property of type {parts[1]!r}")
                fields.append((parts[2], self._TYPES[parts[1]]))
            elif parts[:1] == ["property"] and element == "face":
                if parts[1:] != ["list", "uchar", "int", "vertex_indices"]:
                    raise TsmapError(f"{self.path}: face property {' '.join(parts[1:])!r}; "
                                     "expected 'list uchar int vertex_indices'")
        names = [f[0] for f in fields]
        if names[:3] != ["x", "y", "z"] or not {"red", "green", "blue"} <= set(names):
            raise TsmapError(f"{self.path}: vertices without x y z and red green blue")
        self.vertex_dtype = np.dtype(fields)
        self.has_normals = "nx" in names
        self._vertex_at = end + len("end_header\n")
        self._face_at = self._vertex_at + self.n_vertices * self.vertex_dtype.itemsize
        self._face_dtype = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
        want = self._face_at + self.n_faces * self._face_dtype.itemsize
        if self.path.stat().st_size != want:
            raise TsmapError(f"{self.path}: {self.path.stat().st_size} bytes, expected {want} "
                             f"for {self.n_vertices} vertices and {self.n_faces} triangles")

    def vertex_records(self, start: int, count: int) -> np.ndarray:
        """Vertices ``start`` to ``start + count`` as records of the file's properties."""
        count = max(0, min(int(count), self.n_vertices - int(start)))
        return np.fromfile(self.path, dtype=self.vertex_dtype, count=count,
                           offset=self._vertex_at + int(start) * self.vertex_dtype.itemsize)

    def points(self, start: int, count: int) -> np.ndarray:
        """Positions of vertices ``start`` to ``start + count``, Nx3 float32."""
        rec = self.vertex_records(start, count)
        return np.stack([rec["x"], rec["y"], rec["z"]], 1)

    def colors(self, rec: np.ndarray) -> np.ndarray:
        return np.stack([rec["red"], rec["green"], rec["blue"]], 1)

    def triangles(self, start: int, count: int) -> np.ndarray:
        """Triangles ``start`` to ``start + count``, Mx3 int64 vertex numbers."""
        count = max(0, min(int(count), self.n_faces - int(start)))
        rec = np.fromfile(self.path, dtype=self._face_dtype, count=count,
                          offset=self._face_at + int(start) * self._face_dtype.itemsize)
        if len(rec) and (rec["n"] != 3).any():
            raise TsmapError(f"{self.path}: a face that is not a triangle")
        return rec["idx"].astype(np.int64)

    def vertex_chunks(self, size: int = 1 << 20):
        """(first vertex number, positions) for consecutive runs of ``size`` vertices."""
        for start in range(0, self.n_vertices, size):
            yield start, self.points(start, size)

    def triangle_chunks(self, size: int = 1 << 20):
        """(triangles in vertex numbers, the first vertex they name, the positions of the
        vertices from there to the last they name) for runs of ``size`` triangles: a map's
        triangles name nearby vertex numbers, so each run reads a window of vertices."""
        for start in range(0, self.n_faces, size):
            tris = self.triangles(start, size)
            if not len(tris):
                continue
            lo, hi = int(tris.min()), int(tris.max())
            if lo < 0 or hi >= self.n_vertices:
                raise TsmapError(f"{self.path}: triangle indices outside [0, {self.n_vertices})")
            yield tris, lo, self.vertex_records(lo, hi + 1 - lo)
