"""Offscreen screenshots of a coloured mesh: a small numpy software rasteriser.

No GPU, display, EGL or OSMesa needed (Open3D's OffscreenRenderer wants one of those), so it
works on headless machines and in CI. Triangles are projected by an orthographic ("top") or
pinhole ("perspective" / ``camera_pose``) camera, rasterised with barycentric coverage tests
in vectorised batches, resolved with a z-buffer, coloured by interpolated vertex colours and
shaded Lambertian from the face normals.

World convention: the map's world frame is a camera frame (x right, y down, z forward), so
"up" is -y; "top" looks down along +y with forward (+z) pointing up in the image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tsmap.core import OutputError
from tsmap.core.io import write_bytes

from .types import Mesh

__all__ = ["render_mesh", "render_mesh_png", "render_ply"]

_BACKGROUND = np.array([245, 245, 245], np.uint8)
_MAX_FRAGMENTS = 1_000_000  # candidate pixels per batch (bounds memory: ~80 B each)


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_from_cam of a camera (x right, y down, z forward) at eye looking at target."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _camera(lo: np.ndarray, hi: np.ndarray, width: int, height: int, view: str,
            camera_pose: np.ndarray | None):
    """The camera a view of the box [lo, hi] takes: ("ortho", centre, span) looking down, or
    ("pinhole", cam_from_world, eye)."""
    centre = 0.5 * (lo + hi)
    if camera_pose is None and view == "top":
        # Orthographic down the +y axis: image right = +x, image up = +z.
        span = max((hi[0] - lo[0]) / width, (hi[2] - lo[2]) / height) * 1.05 + 1e-9
        return "ortho", centre, span
    if camera_pose is None:
        if view != "perspective":
            raise OutputError(f"render view={view!r}: expected 'top' or 'perspective'")
        extent = float(np.linalg.norm(hi - lo))
        eye = centre + np.array([0.0, -0.45, -0.75]) * extent
        camera_pose = _look_at(eye, centre, np.array([0.0, -1.0, 0.0]))
    T = np.asarray(camera_pose, dtype=np.float64)
    return "pinhole", np.linalg.inv(T), T[:3, 3]


def _project(V: np.ndarray, width: int, height: int, camera):
    """Pixel coordinates (N x 2), depth (N; larger = farther) and the eye (None = ortho)."""
    if camera[0] == "ortho":
        _, centre, span = camera
        u = (V[:, 0] - centre[0]) / span + width / 2.0
        v = -(V[:, 2] - centre[2]) / span + height / 2.0
        return np.stack([u, v], 1), V[:, 1].copy(), None
    _, cam_from_world, eye = camera
    Pc = V @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    f = 0.9 * width
    z = Pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = f * Pc[:, 0] / z + width / 2.0
        v = f * Pc[:, 1] / z + height / 2.0
    return np.stack([u, v], 1), z, eye


class _Raster:
    """A z-buffer that takes a mesh's triangles a run at a time (the nearest fragment of a
    pixel wins; of equally near ones, the first drawn)."""

    def __init__(self, width: int, height: int, camera):
        self.width, self.height, self.camera = width, height, camera
        self.zbuf = np.full(height * width, np.inf)
        self.cbuf = np.zeros((height * width, 3), np.float32)

    def draw(self, V: np.ndarray, F: np.ndarray, C: np.ndarray) -> None:
        """Draw triangles ``F`` (indices into ``V``, vertex colours ``C``)."""
        width, height = self.width, self.height
        V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
        F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
        if len(V) == 0 or len(F) == 0:
            return
        C = np.asarray(C, dtype=np.float32).reshape(-1, 3)
        uv, depth, eye = _project(V, width, height, self.camera)
        zbuf, cbuf = self.zbuf, self.cbuf

        # Face normals for shading (independent of the winding: |n . l|).
        n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        light = np.array([0.3, -1.0, -0.4])
        light /= np.linalg.norm(light)
        shade = (0.35 + 0.65 * np.abs(n @ light)).astype(np.float32)

        tri_uv = uv[F]  # M x 3 x 2
        tri_z = depth[F]
        ok = np.all(np.isfinite(tri_uv), axis=(1, 2))
        if eye is not None:  # pinhole: only triangles wholly in front of the camera
            ok &= np.all(tri_z > 1e-6, axis=1)
        bmin = np.floor(tri_uv.min(axis=1))
        bmax = np.ceil(tri_uv.max(axis=1))
        ok &= ((bmax[:, 0] >= 0) & (bmin[:, 0] < width) & (bmax[:, 1] >= 0)
               & (bmin[:, 1] < height))
        bmin = np.maximum(bmin, 0)
        bmax = np.minimum(bmax, [width - 1, height - 1])
        size = np.maximum(bmax - bmin + 1, 1).max(axis=1)
        ok &= size <= max(width, height)

        idx_all = np.nonzero(ok)[0]
        k_of = np.maximum(1, 2 ** np.ceil(np.log2(np.maximum(size[idx_all], 1)))).astype(
            np.int64)
        for k in np.unique(k_of):
            sel = idx_all[k_of == k]
            per = max(1, _MAX_FRAGMENTS // int(k * k))
            off = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="xy"),
                           -1).reshape(-1, 2)
            for s in range(0, len(sel), per):
                t = sel[s:s + per]
                px = bmin[t][:, None, :] + off[None]  # T x k^2 x 2 pixel coords
                inb = (px[..., 0] <= bmax[t][:, None, 0]) & (px[..., 1] <= bmax[t][:, None, 1])
                q = px  # pixel (u, v) is the centre of its square, as in core/geometry
                a, b, c = tri_uv[t][:, 0], tri_uv[t][:, 1], tri_uv[t][:, 2]
                den = ((b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0])
                       + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1]))
                good = np.abs(den) > 1e-12
                den = np.where(good, den, 1.0)[:, None]
                w0 = ((b[:, None, 1] - c[:, None, 1]) * (q[..., 0] - c[:, None, 0])
                      + (c[:, None, 0] - b[:, None, 0]) * (q[..., 1] - c[:, None, 1])) / den
                w1 = ((c[:, None, 1] - a[:, None, 1]) * (q[..., 0] - c[:, None, 0])
                      + (a[:, None, 0] - c[:, None, 0]) * (q[..., 1] - c[:, None, 1])) / den
                w2 = 1.0 - w0 - w1
                eps = -1e-6
                cover = inb & good[:, None] & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
                if not cover.any():
                    continue
                ti, fi = np.nonzero(cover)
                tri = t[ti]
                W0, W1, W2 = w0[ti, fi], w1[ti, fi], w2[ti, fi]
                z = W0 * tri_z[tri, 0] + W1 * tri_z[tri, 1] + W2 * tri_z[tri, 2]
                pix = (px[ti, fi, 1].astype(np.int64) * width + px[ti, fi, 0].astype(np.int64))
                # Nearest fragment per pixel within the batch, then against the z-buffer.
                order = np.lexsort((z, pix))
                pix, z = pix[order], z[order]
                first = np.ones(len(pix), bool)
                first[1:] = pix[1:] != pix[:-1]
                pix, z, order = pix[first], z[first], order[first]
                win = z < zbuf[pix]
                if not win.any():
                    continue
                pix, z, o = pix[win], z[win], order[win]
                tri = tri[o]
                bc = np.stack([W0[o], W1[o], W2[o]], 1).astype(np.float32)
                col = np.einsum("nk,nkc->nc", bc, C[F[tri]])
                zbuf[pix] = z
                cbuf[pix] = col * shade[tri][:, None]

    def image(self) -> np.ndarray:
        img = np.empty((self.height, self.width, 3), np.uint8)
        img[:] = _BACKGROUND
        hit = np.isfinite(self.zbuf)
        flat = img.reshape(-1, 3)
        flat[hit] = np.clip(np.rint(self.cbuf[hit]), 0, 255).astype(np.uint8)
        return img


def render_mesh(mesh: Mesh, width: int = 1280, height: int = 720, view: str = "top",
                camera_pose: np.ndarray | None = None) -> np.ndarray:
    """Render to an HxWx3 uint8 RGB image (see the module docstring for the cameras)."""
    V = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
    if len(V) == 0 or len(F) == 0:
        img = np.empty((height, width, 3), np.uint8)
        img[:] = _BACKGROUND
        return img
    raster = _Raster(width, height,
                     _camera(V.min(axis=0), V.max(axis=0), width, height, view, camera_pose))
    raster.draw(V, F, mesh.colors)
    return raster.image()


def render_ply(ply, width: int = 1280, height: int = 720, view: str = "top",
               camera_pose: np.ndarray | None = None, run: int = 1 << 16) -> np.ndarray:
    """render_mesh of a mesh PLY (an export.PlyChunks) read ``run`` triangles at a time,
    never whole: the same picture, but where two fragments of a pixel are equally near the
    first run's wins (the whole mesh drawn at once orders them by size class first)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for _, P in ply.vertex_chunks():
        if len(P):
            lo, hi = np.minimum(lo, P.min(axis=0)), np.maximum(hi, P.max(axis=0))
    if ply.n_faces == 0 or not np.all(np.isfinite(lo)):
        img = np.empty((height, width, 3), np.uint8)
        img[:] = _BACKGROUND
        return img
    raster = _Raster(width, height, _camera(lo.astype(np.float64), hi.astype(np.float64),
                                            width, height, view, camera_pose))
    for tris, first, rec in ply.triangle_chunks(run):
        V = np.stack([rec["x"], rec["y"], rec["z"]], 1)
        raster.draw(V, tris - first, ply.colors(rec))
    return raster.image()


def render_mesh_png(mesh, path, width: int = 1280, height: int = 720, view: str = "top",
                    camera_pose: np.ndarray | None = None) -> Path:
    """Render ``mesh`` (a Mesh, or an export.PlyChunks of a mesh PLY) offscreen and write a
    PNG atomically; returns the path.

    ``camera_pose`` (world_from_cam, camera convention, focal 0.9*width) overrides ``view``.
    """
    import cv2  # only for PNG encoding

    if view not in ("top", "perspective"):
        raise OutputError(f"render view={view!r}: expected 'top' or 'perspective'")
    # A mesh PLY is read in runs (a map too large to hold), a Mesh drawn at once.
    img = (render_mesh(mesh, width, height, view, camera_pose) if isinstance(mesh, Mesh)
           else render_ply(mesh, width, height, view, camera_pose))
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if not ok:
        raise OutputError(f"{path}: PNG encoding failed")
    path = Path(path)
    write_bytes(path, buf.tobytes())
    return path
