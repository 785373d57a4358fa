"""report.md: a run's metrics (metrics.json) as a readable page."""

from __future__ import annotations

import numpy as np


def _f(v, fmt: str = ".3f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _loop_report(m: dict) -> list[str]:
    """The report's loop-closure section: loops accepted (where, inliers), candidates
    rejected by test, the trajectory error before and after, the cost."""
    lp = m.get("loop")
    if not lp:
        return []
    per_kf, per_fix = lp.get("ms_per_keyframe") or {}, lp.get("ms_per_correction") or {}
    rejected = ", ".join(f"{n} by {test}" for test, n in
                         (lp.get("candidates_rejected") or {}).items()) or "none"
    lines = ["## Loop closure", "",
             f"- {lp.get('keyframes', 0)} keyframes, {lp.get('loops_accepted', 0)} loops "
             f"accepted; candidates rejected: {rejected}",
             f"- cost: recognition {_f(per_kf.get('recognition'), '.1f')} ms a keyframe, "
             f"graph {_f(per_fix.get('graph'), '.1f')} ms a correction"]
    before, after = m.get("trajectory_odometry"), m.get("trajectory")
    if before and after:
        lines.append(f"- ATE RMSE {_f(before.get('ate_rmse_m'))} m before, "
                     f"{_f(after.get('ate_rmse_m'))} m after; endpoint drift "
                     f"{_f(before.get('endpoint_drift_m'))} -> "
                     f"{_f(after.get('endpoint_drift_m'))} m")
    before, after = m.get("map_odometry"), m.get("map")
    if before and after:
        lines.append(f"- map accuracy {_f(before.get('accuracy_mean_m'))} m before, "
                     f"{_f(after.get('accuracy_mean_m'))} m after; mesh within 2 voxels of the "
                     f"true surface {_f(100 * (before.get('accuracy_within_2vox') or 0), '.1f')}"
                     f" -> {_f(100 * (after.get('accuracy_within_2vox') or 0), '.1f')} %")
    loops = lp.get("loops") or []
    if loops:
        lines += ["", "| frame | with frame | inliers | where (m) |", "|---|---|---|---|"]
        for x in loops[:50]:
            lines.append(f"| {x['frame']} | {x['match_frame']} | {x['inliers']} | "
                         f"{', '.join(f'{v:.1f}' for v in x['position_m'])} |")
        if len(loops) > 50:
            lines.append(f"| ... {len(loops) - 50} more in metrics.json | | | |")
    corr = lp.get("corrections") or []
    rebuilt = [c for c in corr if c.get("map_frames")]
    if corr:
        lines.append("")
        lines.append(f"{len(corr)} corrections; the map was rebuilt {len(rebuilt)} times"
                     + (f" ({_f(np.mean([c['map_ms'] for c in rebuilt]), '.0f')} ms each on "
                        "average)" if rebuilt else ""))
    lines.append("")
    return lines


def report_text(m: dict, plots: list[str]) -> str:
    """report.md of a run's metrics and the plots drawn for it."""
    lines = [f"# tsmap evaluation: {m['run']}", "",
             f"source `{m['source']}`, {m['frames']} frames, status {m['status']}, "
             f"{m['invalid_pose_frames']} frames with an invalid pose, "
             f"{m['skipped_frames']} skipped", ""]
    t = m.get("trajectory")
    if t:
        lines += ["## Trajectory", "",
                  f"- path length {_f(t.get('path_length_m'), '.1f')} m",
                  f"- ATE RMSE (rigid) {_f(t.get('ate_rmse_m'))} m, "
                  f"(Sim3) {_f(t.get('ate_sim3_rmse_m'))} m",
                  f"- endpoint drift {_f(t.get('endpoint_drift_m'))} m = "
                  f"{_f(t.get('endpoint_drift_pct'), '.2f')} % of the path",
                  f"- RPE per frame: {_f(t.get('rpe_translation_rmse_m'), '.4f')} m, "
                  f"{_f(t.get('rpe_rotation_rmse_deg'), '.4f')} deg (RMSE)"]
        if t.get("kitti_t_rel_pct") is not None:
            lines.append(f"- KITTI t_rel {_f(t['kitti_t_rel_pct'], '.2f')} %, r_rel "
                         f"{_f(t['kitti_r_rel_deg_per_100m'], '.3f')} deg/100 m")
        elif t.get("kitti_note"):
            lines.append(f"- KITTI segments: {t['kitti_note']}")
        lines.append("")
    lines += _loop_report(m)
    d = m.get("disparity")
    if d:
        lines += ["## Disparity", "", "| region | EPE px | >1 px % | >3 px % | D1 % | density % "
                  "| D1 missing-as-error % | pixels |", "|---|---|---|---|---|---|---|---|"]
        for region in ("all", "noc", "occ"):
            r = d.get(region)
            if r:
                lines.append(f"| {region} | {_f(r.get('epe'))} | {_f(r.get('bad1'), '.2f')} | "
                             f"{_f(r.get('bad3'), '.2f')} | {_f(r.get('d1'), '.2f')} | "
                             f"{_f(r.get('density'), '.1f')} | "
                             f"{_f(r.get('d1_missing_as_error'), '.2f')} | {r.get('n', 0)} |")
        lines += ["", f"over {d.get('frames', 0)} frames with ground truth", ""]
    off = m.get("disparity_offset_px")
    if off:
        lines += [f"Every estimated disparity had the pair's disparity offset added "
                  f"(docs/commands.md, *The pair's disparity offset*): "
                  f"{_f(off['last'], '+.3f')} px at the last frame, "
                  f"{_f(off['mean'], '+.3f')} px on average.", ""]
    ad = m.get("adapt")
    if ad:
        lines += ["## Online adaptation (--adapt)", "",
                  f"- {ad.get('frames_adapted')} steps (every {ad['config']['every']} frames, "
                  f"{ad['config']['warmup']} warm-up steps on the first), "
                  f"{ad.get('parameters_trained', 0):,} parameters trained, lr "
                  f"{ad['config']['lr']:g}",
                  f"- cost: {_f(ad.get('adapt_ms_per_frame_mean'), '.0f')} ms a frame on "
                  f"average, {_f(ad.get('extra_time_pct'), '.0f')} % over the rest of the frame",
                  f"- photometric loss: first window {_f(ad.get('photometric_first_window'))}, "
                  f"last window {_f(ad.get('photometric_last_window'))}; "
                  f"{len(ad.get('fallbacks') or [])} fall-backs to earlier weights"]
        for fb in ad.get("fallbacks") or []:
            lines.append(f"  - {fb['message']}")
        b, after = ad.get("disparity_before"), ad.get("disparity_after")
        if b and after:
            ba, aa = b["all"], after["all"]
            lines.append(f"- against the ground truth: EPE {_f(ba['epe'])} -> {_f(aa['epe'])} "
                         f"px, D1 (missing = error) {_f(ba['d1_missing_as_error'], '.2f')} -> "
                         f"{_f(aa['d1_missing_as_error'], '.2f')} % (initial weights -> "
                         "adapting, same frames)")
        lines.append("")
    mp = m.get("map")
    if mp:
        lines += ["## Map", "",
                  f"- accuracy (mean distance of mesh vertices to the true surface) "
                  f"{_f(mp.get('accuracy_mean_m'))} m "
                  f"({_f((mp.get('accuracy_mean_m') or 0) / mp['voxel_size_m'], '.2f')} voxel)",
                  f"- completeness (true surface within 2 voxels of the mesh) "
                  f"{_f(100 * (mp.get('completeness') or 0), '.1f')} %", ""]
    ml = m.get("map_lidar")
    if ml:
        reg = ml.get("region") or {}
        ref = ml.get("reference") or {}
        rng = reg.get("range_m") or [None, None]
        el = reg.get("elevation_deg") or [None, None]
        lines += ["## Map against the LiDAR", "",
                  f"{ref.get('scans')} scans ({ref.get('method')}"
                  f"{', motion compensated' if ref.get('motion_compensated') else ''}); region "
                  f"{rng[0]:g}-{rng[1]:g} m from a scan's sensor, elevation {el[0]:g} to "
                  f"{el[1]:g} deg, inside that frame's left image; {reg.get('voxel_m', 0):g} m "
                  f"voxels; {ml.get('map_points', 0):,} map voxels judged "
                  f"({100 * (ml.get('map_share_in_region') or 0):.0f} % of the map), "
                  f"{ml.get('reference_points', 0):,} LiDAR voxels to recall", "",
                  "| tolerance m | precision % | recall % | F-score % |", "|---|---|---|---|"]
        for key, at in (ml.get("at") or {}).items():
            lines.append(f"| {key} | {_f(100 * at['precision'], '.1f')} | "
                         f"{_f(100 * at['recall'], '.1f')} | {_f(100 * at['fscore'], '.1f')} |")
        lines += ["", f"map error (distance of a map point to the LiDAR): median "
                      f"{_f(ml.get('error_median_m'))} m, mean {_f(ml.get('error_mean_m'))} m, "
                      f"p90 {_f(ml.get('error_p90_m'))} m", ""]
    tl = m.get("trajectory_lidar")
    if tl:
        lines += ["## Trajectory against the LiDAR chain", "",
                  f"at the {len(tl.get('frames') or [])} scan frames, both anchored at the "
                  "first one", "", "| trajectory | endpoint drift m | % of path | ATE m |",
                  "|---|---|---|---|"]
        for name, label in (("estimated", "this run"), ("ground_truth", "source ground truth")):
            t = tl.get(name)
            if t:
                lines.append(f"| {label} | {_f(t.get('endpoint_drift_m'))} | "
                             f"{_f(t.get('endpoint_drift_pct'), '.2f')} | "
                             f"{_f(t.get('ate_rmse_m'))} |")
        lines.append("")
    if plots:
        lines += ["## Plots", ""] + [f"- {p}" for p in plots] + [""]
    return "\n".join(lines)
