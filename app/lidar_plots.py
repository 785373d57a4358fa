"""Pictures of a map against its LiDAR reference (``tsmap eval`` / the end of ``tsmap run``).

- ``map_lidar_error.png``: the mesh coloured by each vertex's distance to the LiDAR (green
  0 m, yellow at the middle tolerance, red at the largest and beyond; grey outside the
  scored region), seen in perspective and from the top.
- ``map_lidar_top.png``: a top view of the map's points in the region over the LiDAR's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_path

_OUTSIDE = np.array([200, 200, 200], np.uint8)
_MAX_SCATTER = 250_000


def _error_colours(err: np.ndarray, vmax: float) -> np.ndarray:
    from matplotlib import colormaps

    rgb = (colormaps["RdYlGn_r"](np.clip(err / vmax, 0, 1))[:, :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(err)] = _OUTSIDE
    return rgb


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")


def lidar_pictures(run_dir: Path, score, reference, cfg) -> list[str]:
    """Write the two pictures into ``run_dir``; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from tsmap.fusion.evaluate import lidar_region, nearest_distance
    from tsmap.fusion.export import read_ply
    from tsmap.fusion.render import render_mesh
    from tsmap.fusion.tsdf import Mesh

    run_dir = Path(run_dir)
    written: list[str] = []
    vmax = float(max(cfg.tolerances_m))
    mid = float(sorted(cfg.tolerances_m)[len(cfg.tolerances_m) // 2])
    ref = score.reference_all
    m = score.metrics
    at = m["at"].get(f"{mid:g}") or next(iter(m["at"].values()))
    title = (f"map vs LiDAR ({m['reference']['scans']} scans): at {at['tolerance_m']:g} m "
             f"precision {100 * at['precision']:.0f} %, recall {100 * at['recall']:.0f} %, "
             f"median error {m['error_median_m'] or float('nan'):.3f} m")

    mesh_path = run_dir / "mesh.ply"
    mesh = read_ply(mesh_path) if mesh_path.is_file() else None
    if isinstance(mesh, Mesh) and mesh.num_triangles and len(ref):
        V = np.asarray(mesh.vertices, dtype=np.float64)
        inside = lidar_region(V, reference.world_from_lidar, reference.world_from_cam,
                              score.calib.K, score.calib.width, score.calib.height,
                              (cfg.range_min_m, cfg.range_max_m), reference.elevation_deg)
        err = np.full(len(V), np.inf)
        if inside.any():
            err[inside] = nearest_distance(V[inside], ref)
        coloured = Mesh(mesh.vertices, mesh.triangles, _error_colours(err, vmax), mesh.normals)
        views = [render_mesh(coloured, 960, 600, view) for view in ("perspective", "top")]
        fig, axes = plt.subplots(1, 2, figsize=(15, 5.2), gridspec_kw={"wspace": 0.02})
        for ax, img, name in zip(axes, views, ("perspective", "top"), strict=True):
            ax.imshow(img)
            ax.set_title(name, fontsize=9)
            ax.axis("off")
        sm = ScalarMappable(norm=Normalize(0, vmax), cmap="RdYlGn_r")
        fig.colorbar(sm, ax=axes, fraction=0.015, pad=0.01,
                     label="distance to the LiDAR (m); grey: outside the scored region")
        fig.suptitle(title, fontsize=10)
        _save(fig, run_dir / "map_lidar_error.png")
        plt.close(fig)
        written.append("map_lidar_error.png")

    rng = np.random.default_rng(0)
    P = score.map_points[score.map_in_region]

    def thin(X):
        return X if len(X) <= _MAX_SCATTER else X[rng.choice(len(X), _MAX_SCATTER, replace=False)]

    fig, ax = plt.subplots(figsize=(7, 9))
    R = thin(score.reference_in_region)
    ax.scatter(R[:, 0], R[:, 2], s=0.3, c="black", alpha=0.5, linewidths=0, label="LiDAR")
    Pm = thin(P)
    ax.scatter(Pm[:, 0], Pm[:, 2], s=0.3, c="tab:orange", alpha=0.35, linewidths=0,
               label="map")
    cams = reference.world_from_cam[:, :3, 3]
    ax.plot(cams[:, 0], cams[:, 2], "b^-", ms=4, lw=1, label="LiDAR scan frames")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="", marker="o", ms=4, color="black", label="LiDAR"),
               Line2D([], [], ls="", marker="o", ms=4, color="tab:orange", label="map"),
               Line2D([], [], marker="^", ms=4, color="b", lw=1, label="LiDAR scan frames")]
    ax.legend(handles=handles, loc="upper right", fontsize=8)
    ax.set_title(title, fontsize=8)
    ax.grid(True, alpha=0.3)
    _save(fig, run_dir / "map_lidar_top.png")
    plt.close(fig)
    written.append("map_lidar_top.png")
    return written
