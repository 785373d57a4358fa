"""What a run remembers of each frame, and the tables it keeps of them in the run folder:
``timings.csv``, ``frames.csv`` and ``disparity_metrics.json`` (and, with ``--adapt``,
``disparity_metrics_before.json``). A resume reads them back."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import OutputError

from ..io import write_json, write_text

STAGES = ("load", "pose", "depth", "adapt", "loop", "fusion", "viewer", "write")
"""The per-frame stages, in order: the columns of timings.csv (then ``total``)."""


@dataclass
class FrameRecord:
    """What the run remembers of one processed frame (frames.csv, poses, metrics)."""

    index: int
    """The frame's own index (its file number)."""
    position: int
    """Position in the sequence (what --start/--frames address)."""
    timestamp_s: float
    world_from_cam: np.ndarray
    pose_valid: bool
    fused: bool
    timings_ms: dict[str, float]
    disparity_metrics: dict | None = None
    gt_world_from_cam: np.ndarray | None = None
    rss_mib: float = 0.0
    """Resident memory after the frame (frames.csv): long runs must stay flat."""
    pose_source: str = ""
    """What gave the frame's pose (frames.csv, metrics.json): the source's name, or for
    ``vo+kiss`` the frame's winner (``vo``, ``fused``, ``kiss``, ``prior``)."""
    adapt_loss: float | None = None
    """``--adapt``: the photometric loss of the frame's adaptation step (None: no step)."""
    metrics_before: dict | None = None
    """``--adapt``: the disparity metrics of the initial weights on the frame (where it has
    ground truth and the run compares)."""
    disparity_offset_px: float = 0.0
    """The pair's disparity offset added to the frame's estimated disparities (frames.csv)."""
    map_offset_px: float | None = None
    """The offset its depth had when it was fused (frames.csv): the estimate of
    ``pipeline.fuse_delay_frames`` frames later, or of the last checkpoint before that."""
    odometry_world_from_cam: np.ndarray | None = None
    """The pose source's pose (``poses_odometry_kitti.txt``); ``world_from_cam`` is it
    corrected by loop closure (the same pose where no loop was closed)."""

    def __post_init__(self) -> None:
        if self.odometry_world_from_cam is None:
            self.odometry_world_from_cam = self.world_from_cam


_FRAME_COLUMNS = ("frame", "position", "timestamp_s", "pose_valid", "fused", "epe", "d1",
                  "density", "rss_mib", "pose_source", "adapt_loss", "epe_before",
                  "d1_before", "disparity_offset_px", "map_offset_px")


def _fmt(v) -> str:
    return "" if v is None else f"{float(v):.4f}"


def write_tables(run_dir: Path, records: list[FrameRecord]) -> None:
    """timings.csv, frames.csv and disparity_metrics.json of ``records``."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["frame", *STAGES, "total"])
    for r in records:
        w.writerow([r.index, *[f"{r.timings_ms[s]:.2f}" for s in STAGES],
                    f"{r.timings_ms['total']:.2f}"])
    write_text(run_dir / "timings.csv", out.getvalue())
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(_FRAME_COLUMNS)
    for r in records:
        m = (r.disparity_metrics or {}).get("all", {})
        b = (r.metrics_before or {}).get("all", {})
        w.writerow([r.index, r.position, f"{r.timestamp_s:.6f}", int(r.pose_valid),
                    int(r.fused), _fmt(m.get("epe")), _fmt(m.get("d1")),
                    _fmt(m.get("density")), f"{r.rss_mib:.1f}", r.pose_source,
                    _fmt(r.adapt_loss), _fmt(b.get("epe")), _fmt(b.get("d1")),
                    f"{r.disparity_offset_px:.4f}",
                    "" if r.map_offset_px is None else f"{r.map_offset_px:.4f}"])
    write_text(run_dir / "frames.csv", out.getvalue())
    write_json(run_dir / "disparity_metrics.json",
               [{"index": r.index, **r.disparity_metrics} for r in records
                if r.disparity_metrics])


def write_metrics_before(run_dir: Path, records: list[FrameRecord]) -> None:
    """``--adapt``: the initial weights' disparity metrics, frame by frame."""
    write_json(run_dir / "disparity_metrics_before.json",
               [{"index": r.index, **r.metrics_before} for r in records if r.metrics_before])


def _metrics_by_index(path: Path) -> dict[int, dict]:
    if not path.is_file():
        return {}
    return {m.pop("index"): m for m in json.loads(path.read_text())}


def read_records(run_dir: Path, at_least: int | None = None) -> list[FrameRecord]:
    """The records a partial run saved (poses_kitti.txt, frames.csv, timings.csv, metrics).

    ``at_least``: the frames the manifest says are saved. A run killed in the middle of a
    checkpoint has written some files of it and not others (poses_kitti.txt comes first,
    frames.csv after it, run.json last): the frames both hold are returned, provided there
    are that many. Without it the two files must agree.
    """
    from tsmap.pose.trajectory import read_kitti

    d = Path(run_dir)
    poses = read_kitti(d / "poses_kitti.txt")
    odometry = (read_kitti(d / "poses_odometry_kitti.txt")
                if (d / "poses_odometry_kitti.txt").is_file() else poses)
    rows = list(csv.DictReader((d / "frames.csv").open()))
    trows = {int(t["frame"]): t for t in csv.DictReader((d / "timings.csv").open())}
    metrics = _metrics_by_index(d / "disparity_metrics.json")
    before = _metrics_by_index(d / "disparity_metrics_before.json")
    if at_least is None and len(rows) != len(poses):
        raise OutputError(f"{d}: frames.csv and poses_kitti.txt disagree "
                          f"({len(rows)} vs {len(poses)} frames); cannot resume")
    if at_least is not None and min(len(rows), len(poses)) < at_least:
        raise OutputError(f"{d}: frames.csv and poses_kitti.txt hold {len(rows)} and "
                          f"{len(poses)} frames, run.json says {at_least} are saved; "
                          "cannot resume")
    rows, poses = rows[:len(poses)], poses[:len(rows)]
    if len(odometry) < len(poses):
        raise OutputError(f"{d}: poses_odometry_kitti.txt holds {len(odometry)} frames, "
                          f"poses_kitti.txt {len(poses)}; cannot resume")
    records = []
    for row, T, T_odom in zip(rows, poses, odometry[:len(poses)], strict=True):
        idx = int(row["frame"])
        t = trows.get(idx, {})
        records.append(FrameRecord(
            index=idx, position=int(row["position"]), timestamp_s=float(row["timestamp_s"]),
            world_from_cam=T, odometry_world_from_cam=T_odom,
            pose_valid=bool(int(row["pose_valid"])), fused=bool(int(row["fused"])),
            timings_ms={s: float(t.get(s, 0.0)) for s in (*STAGES, "total")},
            disparity_metrics=metrics.get(idx), rss_mib=float(row.get("rss_mib") or 0),
            pose_source=row.get("pose_source") or "",
            adapt_loss=float(row["adapt_loss"]) if row.get("adapt_loss") else None,
            metrics_before=before.get(idx),
            disparity_offset_px=float(row.get("disparity_offset_px") or 0.0),
            map_offset_px=(float(row["map_offset_px"]) if row.get("map_offset_px")
                           else None)))
    return records
