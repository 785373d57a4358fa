"""What a batch says of itself: ``batch.csv`` and ``batch.md`` (a row per drive, rewritten
atomically whenever a drive ends) and ``batch.json`` (what a later batch needs: per drive its
status, reason, wall time, attempts and the node that ran it)."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from .sources import Drive

STATE_FILE = "batch.json"
LOG_DIR = "logs"
COLUMNS = ("drive", "status", "reason", "frames", "frames_planned", "wall_s", "fps",
           "path_m", "ate_m", "drift_pct", "loops", "cloud_points", "mesh_triangles", "lidar_f_0.2",
           "attempts", "node_ip", "node_id", "source", "run_dir")


def _ply_count(path: Path, element: str) -> int | None:
    """The count of ``element`` in a PLY header (without reading the body)."""
    try:
        with open(path, "rb") as fh:
            for _ in range(64):
                line = fh.readline().decode("ascii", "replace").strip()
                if line.startswith(f"element {element} "):
                    return int(line.split()[2])
                if line == "end_header" or not line:
                    break
    except (OSError, ValueError, IndexError):
        pass
    return None


def drive_summary(run_dir: Path) -> dict:
    """What batch.csv shows of a run folder: status, frames, path, errors, map size."""
    run_dir = Path(run_dir)
    out: dict = {}
    try:
        manifest = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return out
    out["run_status"] = manifest.get("status", "")
    out["frames"] = int(manifest.get("frames_done", 0))
    out["frames_planned"] = len(manifest.get("frames_planned") or [])
    try:
        import numpy as np
        from tsmap.core.geometry import path_length

        rows = np.loadtxt(run_dir / "poses_kitti.txt", ndmin=2)
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :4] = rows.reshape(-1, 3, 4)
        out["path_m"] = path_length(poses)
    except (OSError, ValueError):
        pass
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = {}
    traj = metrics.get("trajectory") or {}
    out["ate_m"] = traj.get("ate_rmse_m")
    out["drift_pct"] = traj.get("endpoint_drift_pct")
    loop = metrics.get("loop")
    if loop is not None:
        out["loops"] = loop.get("loops_accepted")
    at = ((metrics.get("map_lidar") or {}).get("at") or {}).get("0.2") or {}
    out["lidar_f_0.2"] = at.get("fscore")
    if out["run_status"] == "complete":
        out["cloud_points"] = _ply_count(run_dir / "cloud.ply", "vertex")
        out["mesh_triangles"] = _ply_count(run_dir / "mesh.ply", "face")
    return out


def load_state(out: Path) -> dict:
    """The per-drive records a previous batch in ``out`` left (empty when none)."""
    try:
        data = json.loads((out / STATE_FILE).read_text())
        return data.get("drives", {}) if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _fmt(value, digits: int) -> str:
    if value is None or value == "":
        return ""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isnan(v):
        return ""
    return f"{v:.{digits}f}"


def _row(rec: dict) -> dict:
    wall = rec.get("wall_s") or 0.0
    frames = rec.get("frames")
    fps = (frames / wall) if frames and wall else None
    return {
        "drive": rec.get("drive", ""), "status": rec.get("status", ""),
        "reason": rec.get("reason", ""),
        "frames": "" if frames is None else frames,
        "frames_planned": rec.get("frames_planned", ""),
        "wall_s": _fmt(wall if wall else None, 1), "fps": _fmt(fps, 2),
        "path_m": _fmt(rec.get("path_m"), 2), "ate_m": _fmt(rec.get("ate_m"), 3),
        "drift_pct": _fmt(rec.get("drift_pct"), 2),
        "loops": "" if rec.get("loops") is None else rec["loops"],
        "cloud_points": "" if rec.get("cloud_points") is None else rec["cloud_points"],
        "mesh_triangles": "" if rec.get("mesh_triangles") is None else rec["mesh_triangles"],
        "lidar_f_0.2": _fmt(rec.get("lidar_f_0.2"), 3),
        "attempts": rec.get("attempts", 0),
        "node_ip": rec.get("node_ip", ""), "node_id": rec.get("node_id", ""),
        "source": rec.get("source", ""), "run_dir": rec.get("run_dir", ""),
    }


def write_reports(out: Path, drives: list[Drive], records: dict, header: dict) -> None:
    """batch.csv, batch.md and batch.json, each written atomically."""
    from ..io import write_json, write_text

    rows = [_row(records[d.name]) for d in drives]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text(out / "batch.csv", buf.getvalue())
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines = ["# tsmap batch", "",
             f"- command: `{header.get('command', '')}`",
             f"- cluster: {header.get('cluster', '')}",
             f"- workers: {header.get('workers', '')} concurrent drives, "
             f"{header.get('cpus_per_run', '')} CPU / {header.get('gpus_per_run', '')} GPU "
             "per drive",
             f"- wall time of this batch: {header.get('wall_s', 0.0):.1f} s",
             "- drives: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())), ""]
    shown = [c for c in COLUMNS if c not in ("source", "run_dir", "node_id")]
    lines.append("| " + " | ".join(shown) + " |")
    lines.append("|" + "---|" * len(shown))
    for r in rows:
        cells = [str(r[c]).replace("|", "\\|") for c in shown]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Wall time and frames/s are per drive (its `tsmap run` processes, every "
              "attempt); ATE and drift where the source has ground-truth poses (after loop "
              "closure); loops: the loop closures accepted; F at 0.2 m "
              "against the LiDAR where it has one. Logs: `logs/<drive>.log`.", ""]
    write_text(out / "batch.md", "\n".join(lines))
    write_json(out / STATE_FILE, {"header": header, "drives": records})


def describe(rec: dict) -> str:
    """The line the console shows when a drive ends."""
    name, status = rec["drive"], rec["status"]
    where = f" on {rec.get('node_ip', '')}" if rec.get("node_ip") else ""
    if status == "complete":
        if rec.get("skipped"):
            return f"{name}: already complete, skipped"
        return (f"{name}: complete, {rec.get('frames', 0)} frames in "
                f"{rec.get('wall_s', 0.0):.1f} s{where}")
    return f"{name}: {status}{where}: {rec.get('reason', '')}"

