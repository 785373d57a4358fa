"""``tsmap eval RUN_DIR``: a run's metrics against its source's ground truth.

Trajectory (ATE, drift, RPE, KITTI segments when long enough) from poses_kitti.txt and the
source's ground-truth poses; disparity (EPE, D1; ALL/NOC/OCC where occlusion is known)
pooled from the per-frame metrics the pipeline recorded; map accuracy/completeness against
the synthetic world's exact surfaces. Writes metrics.json, report.md and PNG plots.

Both trajectories start at identity on the run's first frame (no alignment for drift; ATE
is after rigid Umeyama alignment). The map is compared in the run's world, which for the
synthetic world is its first frame's camera.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
from tsmap.core import OutputError, TsmapError
from tsmap.core.geometry import invert

from .io import atomic_path, write_json, write_text
from .lidar import has_lidar
from .report import report_text
from .runfolder import RunManifest, is_run_dir


def _clean(obj):
    """NaN/inf become null so metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _read_frames(run_dir: Path) -> list[dict]:
    path = run_dir / "frames.csv"
    if not path.is_file():
        raise OutputError(f"{run_dir}: frames.csv missing; the run recorded no frames")
    return list(csv.DictReader(path.open()))


def _open_run_source(run_dir: Path, data_roots, overrides=None):
    from .config import AppConfig, apply_overrides, from_dict, load_yaml
    from .sources import open_source

    cfg = apply_overrides(from_dict(AppConfig, load_yaml(run_dir / "config.yaml")), overrides)
    if data_roots:
        cfg.source.data_roots = [str(p) for p in data_roots] + cfg.source.data_roots
    return cfg, open_source(cfg)


def _scene_of(sequence):
    """The exact scene: the synthetic world's own, or one ``tsmap synth`` wrote beside a
    drive (``gt/scene.json``); None elsewhere."""
    if sequence.scene is not None:
        return sequence.scene
    drive = sequence.path
    if drive is not None and (Path(drive) / "gt" / "scene.json").is_file():
        from .datasets.synth_writer import load_scene_from_gt

        return load_scene_from_gt(Path(drive) / "gt")
    return None


def evaluate_run(run_dir: Path, sequence=None, data_roots=None, quiet: bool = False,
                 as_dict: bool = False, overrides: list[str] | None = None):
    """Compute and write the metrics of ``run_dir``; returns the report text (or the dict).
    ``overrides``: ``--set section.key=value`` items over the run's config.yaml."""
    from tsmap.pose.trajectory import read_kitti

    run_dir = Path(run_dir)
    if not is_run_dir(run_dir):
        raise OutputError(f"{run_dir}: not a tsmap run folder (no run.json)")
    manifest = RunManifest.load(run_dir)
    rows = _read_frames(run_dir)
    if not rows:
        raise OutputError(f"{run_dir}: the run has no mapped frames to evaluate")
    cfg = None
    if sequence is None:
        cfg, sequence = _open_run_source(run_dir, data_roots, overrides)
    positions = [int(r["position"]) for r in rows]
    est = read_kitti(run_dir / "poses_kitti.txt")
    if len(est) != len(rows):
        raise OutputError(f"{run_dir}: poses_kitti.txt has {len(est)} poses but frames.csv "
                          f"{len(rows)} frames")
    valid = np.array([bool(int(r["pose_valid"])) for r in rows])
    metrics: dict = {"run": str(run_dir), "source": manifest.source, "status": manifest.status,
                     "frames": len(rows), "invalid_pose_frames": int((~valid).sum()),
                     "skipped_frames": len(manifest.skipped)}
    if rows[0].get("pose_source"):
        # Which source gave each frame's pose (vo+kiss: vo, fused, kiss or prior).
        per_frame = [r["pose_source"] for r in rows]
        counts = {k: per_frame.count(k) for k in sorted(set(per_frame))}
        metrics["pose_sources"] = {"counts": counts, "per_frame": per_frame}

    gt_all = sequence.gt_poses()
    gt = None
    if gt_all is not None:
        from tsmap.pose.metrics import trajectory_metrics

        origin = gt_all[manifest.frames_planned[0]]
        gt = np.stack([invert(origin) @ gt_all[p] for p in positions])
        tm = trajectory_metrics(est, gt, valid=None)
        tm_valid = trajectory_metrics(est, gt, valid=valid) if (~valid).any() else None
        metrics["trajectory"] = _flat_trajectory(tm)
        metrics["trajectory_detail"] = tm
        if tm_valid is not None:
            metrics["trajectory_valid_only"] = _flat_trajectory(tm_valid)
        odometry_path = run_dir / "poses_odometry_kitti.txt"
        if odometry_path.is_file():
            odo = read_kitti(odometry_path)
            if len(odo) >= len(est):
                # The pose source's own trajectory: the error before loop closure.
                metrics["trajectory_odometry"] = _flat_trajectory(
                    trajectory_metrics(odo[:len(est)], gt, valid=None))
    loop_path = run_dir / "loop.json"
    if loop_path.is_file():
        metrics["loop"] = json.loads(loop_path.read_text())

    dpath = run_dir / "disparity_metrics.json"
    if dpath.is_file():
        from tsmap.depth.metrics import aggregate

        per_frame = json.loads(dpath.read_text())
        if per_frame:
            parts = [{k: v for k, v in m.items() if k != "index"} for m in per_frame]
            for p in parts:
                for region in p.values():
                    for k, v in region.items():
                        if v is None:
                            region[k] = math.nan
            metrics["disparity"] = aggregate(parts)
            metrics["disparity"]["frames"] = len(parts)

    if rows[0].get("disparity_offset_px") not in (None, ""):
        offsets = [float(r["disparity_offset_px"]) for r in rows]
        if any(offsets):
            metrics["disparity_offset_px"] = {"last": offsets[-1],
                                              "mean": float(np.mean(offsets)),
                                              "per_frame": offsets}

    adapt_path = run_dir / "adapt.json"
    if adapt_path.is_file():
        metrics["adapt"] = _adapt_metrics(run_dir, adapt_path, metrics.get("disparity"))

    cfg = _run_config(run_dir, cfg, overrides)
    scene = _scene_of(sequence)
    mesh_path = run_dir / "mesh.ply"
    if scene is not None and mesh_path.is_file():
        metrics["map"] = _map_metrics(run_dir, sequence, scene, positions, mesh_path,
                                      manifest.frames_planned[0], cfg)
        if (metrics.get("loop") or {}).get("loops_accepted"):
            metrics["map_odometry"] = _odometry_map_metrics(
                run_dir, rows, sequence, scene, positions, manifest.frames_planned[0], cfg)

    lidar_plots: list[str] = []
    cloud_path = run_dir / "cloud.ply"
    if cfg.eval.lidar.enabled and has_lidar(sequence) and cloud_path.is_file():
        lidar_plots = _lidar_metrics(run_dir, sequence, positions, est, gt, cfg, metrics)

    metrics = _clean(metrics)
    write_json(run_dir / "metrics.json", metrics)
    plots = _plots(run_dir, est, gt, positions)
    if "adapt" in metrics:
        plots += _adapt_plot(run_dir, metrics["adapt"])
    if mesh_path.is_file():
        plots += _mesh_views(mesh_path, run_dir)
    plots += lidar_plots
    report = report_text(metrics, plots)
    write_text(run_dir / "report.md", report)
    if as_dict:
        return metrics
    return report


def _adapt_metrics(run_dir: Path, adapt_path: Path, after: dict | None) -> dict:
    """``--adapt``: what the adapter did (adapt.json), its cost per frame from timings.csv,
    and, where the run compared, the disparity error of the initial weights (before) and
    of the adapting network (after), pooled and frame by frame."""
    from tsmap.depth.metrics import aggregate

    out = json.loads(adapt_path.read_text())
    per_step = out.pop("per_frame", [])
    out["photometric_per_frame"] = [[r["index"], r["photometric"]] for r in per_step]
    tpath = run_dir / "timings.csv"
    if tpath.is_file():
        rows = list(csv.DictReader(tpath.open()))
        if rows and "adapt" in rows[0]:
            adapt = np.array([float(r["adapt"]) for r in rows])
            total = np.array([float(r["total"]) for r in rows])
            out["adapt_ms_per_frame_mean"] = float(adapt.mean())
            out["total_ms_per_frame_mean"] = float(total.mean())
            rest = total - adapt
            out["extra_time_pct"] = float(100 * adapt.sum() / max(rest.sum(), 1e-9))
    bpath = run_dir / "disparity_metrics_before.json"
    dpath = run_dir / "disparity_metrics.json"
    if bpath.is_file() and dpath.is_file():
        before = {m.pop("index"): m for m in json.loads(bpath.read_text())}
        now = {m.pop("index"): m for m in json.loads(dpath.read_text())}
        common = sorted(set(before) & set(now))
        if common:
            out["disparity_before"] = aggregate([before[i] for i in common])
            out["disparity_after"] = aggregate([now[i] for i in common])
            out["d1_missing_as_error_per_frame"] = [
                [i, before[i]["all"]["d1_missing_as_error"], now[i]["all"]["d1_missing_as_error"]]
                for i in common]
    return out


def _adapt_plot(run_dir: Path, a: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = a.get("d1_missing_as_error_per_frame") or []
    photo = a.get("photometric_per_frame") or []
    if not per and not photo:
        return []
    fig, axes = plt.subplots(2 if per else 1, 1, figsize=(8, 5.5 if per else 3), sharex=True,
                             squeeze=False)
    row = 0
    if per:
        ax = axes[0, 0]
        idx = [p[0] for p in per]
        ax.plot(idx, [p[1] for p in per], "o-", color="tab:grey", label="initial weights")
        ax.plot(idx, [p[2] for p in per], "o-", color="tab:blue", label="adapting (--adapt)")
        ax.set_ylabel("D1 %, missing = error")
        ax.set_title("disparity error per frame with ground truth, before and after adaptation")
        ax.grid(True, alpha=0.3)
        ax.legend()
        row = 1
    ax = axes[row, 0]
    ax.plot([p[0] for p in photo], [p[1] for p in photo], ".-", color="tab:orange")
    for fb in a.get("fallbacks") or []:
        ax.axvspan(fb["frames"][0], fb["frames"][1], color="tab:red", alpha=0.2)
    ax.set_ylabel("photometric loss")
    ax.set_xlabel("frame")
    ax.grid(True, alpha=0.3)
    ax.set_title("adaptation loss per step (red: restored after a rise)")
    _savefig(fig, run_dir / "plot_adapt.png")
    plt.close(fig)
    return ["plot_adapt.png"]


def _flat_trajectory(tm: dict) -> dict:
    """The headline numbers of pose.metrics.trajectory_metrics."""
    out = {"frames": tm.get("frames"), "path_length_m": tm.get("path_length_m")}
    if "ate" in tm:
        out["ate_rmse_m"] = tm["ate"]["rmse"] if isinstance(tm["ate"], dict) else tm["ate"]
    if "ate_sim3" in tm:
        a = tm["ate_sim3"]
        out["ate_sim3_rmse_m"] = a["rmse"] if isinstance(a, dict) else a
    drift = tm.get("drift") or {}
    out["endpoint_drift_m"] = drift.get("endpoint_m")
    out["endpoint_drift_pct"] = drift.get("percent")
    rpe = tm.get("rpe") or {}
    if rpe:
        out["rpe_translation_rmse_m"] = rpe["translation_m"]["rmse"]
        out["rpe_rotation_rmse_deg"] = rpe["rotation_deg"]["rmse"]
    kitti = tm.get("kitti") or {}
    out["kitti_t_rel_pct"] = kitti.get("translation_pct")
    out["kitti_r_rel_deg_per_100m"] = kitti.get("rotation_deg_per_100m")
    if kitti.get("reason"):
        out["kitti_note"] = kitti["reason"]
    return out


_SAMPLE_FRAMES = 20
"""Frames whose visible surface the map is compared with at a time."""


def _map_metrics(run_dir, sequence, scene, positions, mesh_path, first_position, cfg) -> dict:
    from tsmap.fusion.evaluate import map_accuracy_streamed
    from tsmap.fusion.export import PlyChunks

    # The mesh is read a run of the file at a time and the visible surface a few frames at a
    # time, so the scoring holds no more of a long drive than its export did.
    mesh = PlyChunks(mesh_path)
    gt_all = sequence.gt_poses()
    # The run's world is its first frame; the scene's is the sequence's first frame.
    T = gt_all[first_position] if gt_all is not None else None
    voxel = _voxel_size(run_dir, cfg)
    max_depth = _max_depth(run_dir, cfg)
    if not mesh.n_vertices:
        return {"accuracy_mean_m": None, "completeness": 0.0, "vertices": 0,
                "voxel_size_m": voxel}
    groups = (_visible_surface_samples(sequence, positions[i:i + _SAMPLE_FRAMES], stride=4,
                                       max_depth=max_depth)
              for i in range(0, len(positions), _SAMPLE_FRAMES))
    out = map_accuracy_streamed(mesh, scene.surface_distance, groups, voxel, world_from_map=T)
    out["voxel_size_m"] = voxel
    return out


def _odometry_map_metrics(run_dir, rows, sequence, scene, positions, first_position,
                          cfg) -> dict:
    """The map before loop closure, scored as the run's: fused again from the run's frame
    store at the odometry poses into a scratch folder in the run (removed after)."""
    import tempfile

    from tsmap.fusion.tsdf import TsdfMap
    from tsmap.pose.trajectory import read_kitti

    odometry = read_kitti(run_dir / "poses_odometry_kitti.txt")
    poses = {int(r["frame"]): T for r, T in zip(rows, odometry, strict=False)}
    with tempfile.TemporaryDirectory(dir=run_dir, prefix=".odometry-map-") as tmp:
        tmp = Path(tmp)
        before = TsdfMap.from_frames(run_dir / "tsdf.npz", poses, parts_dir=tmp / "parts")
        before.write_map(tmp / "cloud.ply", tmp / "mesh.ply",
                         before.config.min_component_triangles)
        return _map_metrics(run_dir, sequence, scene, positions, tmp / "mesh.ply",
                            first_position, cfg)


def _visible_surface_samples(sequence, positions, stride: int, max_depth: float) -> np.ndarray:
    """Points on the static surfaces the left camera saw, in the sequence's world.

    The in-memory synthetic world renders them exactly; a synthetic drive read from disk gives
    them from its dense ground-truth disparity (``gt/disparity``, dynamic pixels left out) and
    ground-truth poses, which is the same up to the PNGs' 1/256 px quantisation.
    """
    from tsmap.core.geometry import backproject, disparity_to_depth, transform_points

    own = sequence.visible_surface_samples(frames=positions, stride=stride,
                                           max_depth=max_depth)
    if own is not None:
        return own
    poses = sequence.gt_poses()
    if poses is None:
        raise OutputError("map accuracy needs ground-truth poses to place the visible surface")
    out = []
    for p in positions:
        frame = sequence[p]
        if frame.gt_disparity is None:
            continue
        c = frame.calib
        depth = disparity_to_depth(frame.gt_disparity, c.fx, c.baseline_m)
        static = None if frame.gt_dynamic is None else ~frame.gt_dynamic
        pts, _ = backproject(depth, c.K, valid=static, max_depth=max_depth, stride=stride)
        out.append(transform_points(poses[p], pts))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _lidar_metrics(run_dir: Path, sequence, positions, est, gt, cfg, metrics: dict
                   ) -> list[str]:
    """``map_lidar`` and ``trajectory_lidar`` into ``metrics``; returns the pictures written."""
    from tsmap.fusion.export import read_ply

    from .lidar import build_lidar_reference, score_map, trajectory_against_lidar

    lcfg = cfg.eval.lidar
    reference = build_lidar_reference(sequence, positions, est, lcfg)
    if reference is None:
        return []
    cloud = read_ply(run_dir / "cloud.ply")
    score = score_map(np.asarray(cloud.points), reference, sequence.calib, lcfg)
    metrics["map_lidar"] = score.metrics
    traj = trajectory_against_lidar(reference, positions, est, gt)
    if traj is not None:
        metrics["trajectory_lidar"] = traj
    from .lidar_plots import lidar_pictures

    return lidar_pictures(run_dir, score, reference, lcfg)


def _run_config(run_dir: Path, cfg, overrides=None):
    if cfg is not None:
        return cfg
    from .config import AppConfig, apply_overrides, from_dict, load_yaml

    return apply_overrides(from_dict(AppConfig, load_yaml(run_dir / "config.yaml")), overrides)


def _voxel_size(run_dir: Path, cfg) -> float:
    return float(_run_config(run_dir, cfg).tsdf.voxel_size)


def _max_depth(run_dir: Path, cfg) -> float:
    return float(_run_config(run_dir, cfg).tsdf.depth_max)


# ------------------------------------------------------------------------------- plots


def _savefig(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")


def _odometry_and_loops(run_dir: Path, est: np.ndarray):
    """With loop closure: the odometry's camera path (N x 3) and each accepted loop as the
    corrected positions of its two frames; None without (or before any loop)."""
    from tsmap.pose.trajectory import read_kitti

    odo_path, loop_path = run_dir / "poses_odometry_kitti.txt", run_dir / "loop.json"
    if not (odo_path.is_file() and loop_path.is_file()):
        return None
    loops = json.loads(loop_path.read_text()).get("loops") or []
    if not loops:
        return None
    odo = read_kitti(odo_path)[:len(est), :3, 3]
    row = {int(r["frame"]): i for i, r in enumerate(_read_frames(run_dir))}
    segments = [(est[row[x["match_frame"]], :3, 3], est[row[x["frame"]], :3, 3])
                for x in loops if x["frame"] in row and x["match_frame"] in row]
    return odo, segments


def _plots(run_dir: Path, est: np.ndarray, gt: np.ndarray | None, positions) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, ax = plt.subplots(figsize=(6, 6))
    odo = _odometry_and_loops(run_dir, est)
    label = "estimated" if odo is None else "estimated, loops closed"
    ax.plot(est[:, 0, 3], est[:, 2, 3], "-", color="tab:blue", label=label)
    if odo is not None:
        path, segments = odo
        ax.plot(path[:, 0], path[:, 2], "-", color="tab:orange", lw=0.8, label="odometry")
        for k, (a, b) in enumerate(segments):
            ax.plot([a[0], b[0]], [a[2], b[2]], "-", color="tab:pink", lw=0.8,
                    label="loop closures" if k == 0 else None)
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], "--", color="tab:green", label="ground truth")
    ax.plot([0], [0], "ko", ms=4)
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title("trajectory, top view")
    _savefig(fig, run_dir / "plot_trajectory.png")
    plt.close(fig)
    written.append("plot_trajectory.png")

    if gt is not None:
        err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
        rot = [np.degrees(np.arccos(np.clip((np.trace(invert(g) @ e) - 2.0) / 2.0, -1, 1)))
               for e, g in zip(est, gt, strict=True)]
        fig, ax1 = plt.subplots(figsize=(7, 3.5))
        ax1.plot(positions, err, color="tab:red", label="translation error (m)")
        ax1.set_xlabel("frame")
        ax1.set_ylabel("m")
        ax2 = ax1.twinx()
        ax2.plot(positions, rot, color="tab:purple", alpha=0.7, label="rotation error (deg)")
        ax2.set_ylabel("deg")
        ax1.grid(True, alpha=0.3)
        ax1.set_title("pose error per frame (no alignment, both start at identity)")
        fig.legend(loc="upper left")
        _savefig(fig, run_dir / "plot_pose_error.png")
        plt.close(fig)
        written.append("plot_pose_error.png")

    spath = run_dir / "eval_samples.npz"
    if spath.is_file():
        with np.load(spath) as z:
            idx = sorted({int(k.split("_")[1]) for k in z.files})
            if idx:
                fig, axes = plt.subplots(len(idx), 3, figsize=(15, 2.2 * len(idx)),
                                         squeeze=False)
                for row, i in enumerate(idx):
                    left, pred, gtd = z[f"left_{i}"], z[f"pred_{i}"], z[f"gt_{i}"]
                    vmax = float(np.percentile(gtd[gtd > 0], 99)) if (gtd > 0).any() else 64
                    has = (gtd > 0) & (pred > 0)
                    err = np.where(has, np.abs(pred - gtd), 0.0).astype(np.float32)
                    if has.mean() < 0.2:  # sparse (LiDAR) ground truth: grow dots to be seen
                        import cv2

                        kernel = np.ones((3, 3), np.uint8)
                        err = cv2.dilate(err, kernel)
                        has = cv2.dilate(has.astype(np.uint8), kernel).astype(bool)
                    grey = left.mean(axis=2) / 255.0 * 0.5
                    axes[row, 0].imshow(left)
                    axes[row, 0].set_title(f"frame {i}")
                    axes[row, 1].imshow(np.where(pred > 0, pred, np.nan), cmap="turbo", vmin=0,
                                        vmax=vmax)
                    axes[row, 1].set_title("predicted disparity")
                    axes[row, 2].imshow(grey, cmap="gray", vmin=0, vmax=1)
                    im = axes[row, 2].imshow(np.where(has, err, np.nan), cmap="RdYlGn_r",
                                             vmin=0, vmax=5)
                    axes[row, 2].set_title("|error| px where gt exists (0 green, 5+ red)")
                    fig.colorbar(im, ax=axes[row, 2], fraction=0.02)
                    for a in axes[row]:
                        a.axis("off")
                _savefig(fig, run_dir / "plot_disparity.png")
                plt.close(fig)
                written.append("plot_disparity.png")
    return written


def _mesh_views(mesh_path: Path, run_dir: Path) -> list[str]:
    """Offscreen renders of the mesh (software rasteriser: no GPU or display needed)."""
    from tsmap.fusion.export import PlyChunks
    from tsmap.fusion.render import render_mesh_png

    mesh = PlyChunks(mesh_path)  # drawn a run of triangles at a time
    if not mesh.n_faces:
        return []
    written = []
    for view in ("perspective", "top"):
        render_mesh_png(mesh, run_dir / f"mesh_{view}.png", view=view)
        written.append(f"mesh_{view}.png")
    return written


__all__ = ["evaluate_run", "TsmapError"]
