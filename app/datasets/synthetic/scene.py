"""The static scene of a synthetic world as callers see it: exact distances to its surfaces,
its triangle mesh and its serialised form, all in the sequence world."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
from tsmap.core.geometry import invert, transform_points

from .primitives import (
    INNER_CYL,
    PLANE,
    Primitives,
    bounding_radius,
    chunk_distance,
    primitive_mesh,
)
from .road import BlockRoad, Road
from .textures import Materials, ground_colors


class SyntheticScene:
    """The static geometry of a synthetic world, in the sequence world frame for callers.

    ``surface_distance`` and ``mesh`` use the static primitives only (dynamic objects are not
    part of the map); the ground plane is infinite for ``surface_distance`` and a finite grid
    patch over the driven area in ``mesh``.
    """

    def __init__(self, name: str, statics: Primitives, materials: Materials,
                 seq_from_w: np.ndarray, road: Road | None = None,
                 extent: tuple[float, float, float, float] = (-50, 50, -50, 50)):
        self.name = name
        self.statics = statics
        self.materials = materials
        self.seq_from_w = np.asarray(seq_from_w, np.float64)
        self.w_from_seq = invert(self.seq_from_w)
        self.road = road
        self.extent = tuple(float(v) for v in extent)
        """(xmin, xmax, ymin, ymax) in W of the area the camera can see well (mesh ground)."""

    # ----------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        return {"name": self.name, "statics": self.statics.to_dict(),
                "materials": self.materials.to_dict(), "seq_from_w": self.seq_from_w.tolist(),
                "road": None if self.road is None else asdict(self.road),
                "extent": list(self.extent)}

    @staticmethod
    def from_dict(d: dict) -> SyntheticScene:
        road = None
        if d.get("road") is not None:
            r = dict(d["road"])
            if "corner" in r:  # the block's closed road
                road = BlockRoad(**r)
            else:
                for k in ("amps", "lengths", "phases"):
                    r[k] = tuple(r[k])
                road = Road(**r)
        return SyntheticScene(d["name"], Primitives.from_dict(d["statics"]),
                              Materials.from_dict(d["materials"]),
                              np.asarray(d["seq_from_w"], np.float64), road,
                              tuple(d["extent"]))

    # ----------------------------------------------------------------- distances
    def surface_distance(self, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Exact unsigned distance (m) from Nx3 sequence-world points to the nearest static
        surface (union of the static primitives, backdrop included, moving objects excluded)."""
        P = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.empty(len(P))
        if len(P) == 0:
            return out
        Pw = transform_points(self.w_from_seq, P)
        order = np.argsort(Pw[:, 1], kind="stable")  # spatially coherent chunks
        st = self.statics
        bound = bounding_radius(st)
        for a in range(0, len(P), chunk):
            idx = order[a:a + chunk]
            out[idx] = chunk_distance(Pw[idx], st, bound)
        return out

    # ----------------------------------------------------------------------- mesh
    def mesh(self, include_backdrop: bool = False, ground_cell: float = 2.0,
             segments: int = 24):
        """Triangle mesh of the static primitives in the sequence world.

        Returns ``(vertices Nx3 float64, triangles Mx3 int32, colors Nx3 uint8)``; colours are
        the unlit material base colours (asphalt, sidewalk or grass by region on the street
        ground), each face owning its vertices. Boxes are exact, cylinders and
        spheres tessellated with ``segments`` around, the ground a grid of ``ground_cell``
        metres over the scene extent. The far backdrop is left out unless asked for.
        """
        verts, tris, cols = [], [], []
        n0 = 0
        st, mats = self.statics, self.materials
        for i in range(len(st)):
            k = int(st.kind[i])
            if k == INNER_CYL and not include_backdrop:
                continue
            if k == PLANE:
                v, t, c = self._ground_mesh(i, ground_cell)
            else:
                v, t, fm = primitive_mesh(k, st.size[i], segments)
                v = v @ st.rot[i].T + st.center[i]
                c = mats.rgb[st.face_mat[i, fm]]  # faces own their vertices
            verts.append(v)
            tris.append(t + n0)
            cols.append(c)
            n0 += len(v)
        V = transform_points(self.seq_from_w, np.concatenate(verts))
        T = np.concatenate(tris).astype(np.int32)
        C = np.clip(np.concatenate(cols), 0, 255).astype(np.uint8)
        return V, T, C

    def _ground_mesh(self, i, cell):
        st = self.statics
        x0, x1, y0, y1 = self.extent
        nx = max(1, int(math.ceil((x1 - x0) / cell)))
        ny = max(1, int(math.ceil((y1 - y0) / cell)))
        xs = np.linspace(x0, x1, nx + 1)
        ys = np.linspace(y0, y1, ny + 1)
        X, Y = np.meshgrid(xs, ys, indexing="xy")
        local = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
        v = local @ st.rot[i].T + st.center[i]
        idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        t = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        mat = self.materials.rgb[st.face_mat[i, 0]]
        col = np.repeat(mat[None], len(v), 0)
        if self.road is not None:
            col = ground_colors(self.road, v[:, 0], v[:, 1])
        return v, t, col

