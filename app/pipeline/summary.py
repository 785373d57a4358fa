"""The end of a run: its evaluation and the summary table the CLI prints."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tsmap.core import TsmapError
from tsmap.core.geometry import path_length

from .records import STAGES
from .step import MappingRun


@dataclass
class RunSummary:
    """The end of a run, as the CLI reports it."""

    run_dir: Path
    status: str
    """complete | interrupted | failed"""
    frames: int
    files: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)


def final_eval(run: MappingRun, console) -> dict:
    from ..evaluate import evaluate_run

    try:
        return evaluate_run(run.run_dir, sequence=run.sequence, quiet=True, as_dict=True)
    except TsmapError as exc:
        console.print(f"[yellow]evaluation skipped: {exc}[/yellow]")
        return {}


def _number(value, spec: str, scale: float = 1.0) -> str:
    """A metric for the summary, '-' where there is none (e.g. a trajectory of one frame)."""
    if value is None or not math.isfinite(float(value)):
        return "-"
    return format(scale * float(value), spec)


def print_summary(run: MappingRun, summary: RunSummary, wall_s: float, console,
                  mapping: tuple[float, int] | None = None) -> None:
    """The run's summary table; ``mapping``: (seconds, frames) of the frame loop, the rate
    a user waits at (a resumed run's frames are not all its own: None)."""
    from rich.table import Table

    recs = run.records
    title = {"complete": "run complete", "interrupted": "run PARTIAL (interrupted)",
             "failed": "run PARTIAL (failed)"}[summary.status]
    t = Table(title=f"tsmap: {title}", show_header=False, box=None)
    depth_txt = run.depth_method + (f", {run.manifest.precision}" if run.manifest.precision
                                    else "")
    if recs and any(r.disparity_offset_px for r in recs):
        how = ("fixed" if run.cfg.depth.disparity_offset_px is not None
               else "KISS-ICP's estimate" if run.cfg.pose.source == "kiss" else "VO's estimate")
        depth_txt += f"; disparity offset {recs[-1].disparity_offset_px:+.2f} px ({how})"
    t.add_row("depth", depth_txt)
    t.add_row("frames", f"{len(recs)} mapped, {sum(r.fused for r in recs)} fused, "
              f"{len(run.manifest.skipped)} skipped, "
              f"{sum(not r.pose_valid for r in recs)} with an invalid pose")
    if recs:
        med = {s: float(np.median([r.timings_ms[s] for r in recs])) for s in (*STAGES, "total")}
        hidden = {"adapt": run.adapter is None, "loop": run.loop is None}
        shown = [s for s in STAGES if not hidden.get(s)]
        stage_txt = ", ".join(f"{s} {med[s]:.0f}" for s in shown)
        t.add_row("median ms/frame", f"{stage_txt} | total {med['total']:.0f} "
                  f"({1000.0 / max(med['total'], 1e-6):.2f} fr/s)")
        rate = ""
        if mapping and mapping[0] > 0 and mapping[1] > 0:
            rate = f"; mapping {mapping[0]:.1f} s, {mapping[1] / mapping[0]:.2f} fr/s"
        t.add_row("wall time", f"{wall_s:.1f} s{rate}")
        poses = np.stack([r.world_from_cam for r in recs])
        t.add_row("trajectory", f"{path_length(poses):.1f} m")
    sizes = run.map_sizes
    if sizes:
        t.add_row("map", f"{sizes['cloud_points']:,} points, {sizes['mesh_vertices']:,} "
                  f"vertices, {sizes['mesh_triangles']:,} triangles, "
                  f"{run.tsdf.num_blocks:,} voxel blocks")
    m = summary.metrics or {}
    traj = m.get("trajectory") or {}
    if traj and traj.get("ate_rmse_m") is None and traj.get("endpoint_drift_pct") is None:
        t.add_row("trajectory error", "- (a path of one frame)")
    elif traj:
        t.add_row("trajectory error", f"ATE {_number(traj.get('ate_rmse_m'), '.3f')} m, "
                  f"drift {_number(traj.get('endpoint_drift_pct'), '.2f')} % of path")
    disp = (m.get("disparity") or {}).get("all") or {}
    if disp:
        t.add_row("disparity error", f"EPE {_number(disp.get('epe'), '.2f')} px, "
                  f"D1 {_number(disp.get('d1'), '.1f')} % ({disp.get('n') or 0:,} gt px)")
    mp = m.get("map") or {}
    if mp:
        t.add_row("map error", f"accuracy {_number(mp.get('accuracy_mean_m'), '.3f')} m, "
                  f"completeness {_number(mp.get('completeness'), '.1f', 100)} %")
    ml = m.get("map_lidar") or {}
    at = (ml.get("at") or {}).get("0.2")
    if at:
        t.add_row("map vs LiDAR", f"at 0.2 m precision {100 * at['precision']:.1f} %, recall "
                  f"{100 * at['recall']:.1f} %, F {100 * at['fscore']:.1f} %; median error "
                  f"{ml.get('error_median_m') or float('nan'):.3f} m "
                  f"({ml.get('reference', {}).get('scans', 0)} scans)")
    tl = (m.get("trajectory_lidar") or {})
    if tl.get("estimated"):
        gt_txt = ""
        if tl.get("ground_truth"):
            gt_txt = (f"; ground truth {tl['ground_truth'].get('endpoint_drift_pct') or 0:.2f} "
                      "% off it")
        t.add_row("drift vs LiDAR", f"{tl['estimated'].get('endpoint_drift_pct') or 0:.2f} % "
                  f"of path against the LiDAR chain{gt_txt}")
    t.add_row("run folder", str(run.run_dir))
    t.add_row("files", ", ".join(summary.files + (["metrics.json", "report.md"]
                                                   if summary.metrics else [])))
    if summary.status != "complete":
        t.add_row("resume with", f"tsmap run --resume {run.run_dir}")
    else:
        look = [f"{run.run_dir / 'report.md'}"]
        if (run.run_dir / "mesh_perspective.png").is_file():
            look.append(f"{run.run_dir / 'mesh_perspective.png'}")
        if (run.run_dir / "recording.rrd").is_file():
            look.append(f"rerun {run.run_dir / 'recording.rrd'}")
        t.add_row("look at", "\n".join(look))
    console.print(t)
