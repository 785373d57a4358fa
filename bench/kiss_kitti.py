"""Pose sources on SGBM depth: KITTI raw against its Velodyne ICP chain, and held-out streets.

Usage: python bench/kiss_kitti.py [DRIVE_DIR] [--frames N] [--sources LIST] [--synthetic N]
                                  [--synthetic-frames N] [--disparity-offset PX]
                                  [--spread FIELD=V1,V2,...] [--draws N]
                                  [--draw-pixels P] [--bias] [--rooms SEEDS] [--json PATH]

SGBM depth (tsmap.depth.sgbm defaults) is computed once per sequence; then every pose source
in ``--sources`` (default ``vo,kiss,vo+kiss``; ``kiss[FIELD=VALUE;...]`` sets KissIcpConfig
fields, so settings compare side by side) runs over the same frames, interleaved: on each
frame every source takes its turn, so the machine's load falls on all of them alike.
Printed per source and sequence: endpoint drift (% of the path, both trajectories anchored at
the first frame, no alignment), ATE RMSE after rigid alignment, invalid frames, and the
median time per frame of the source's updates (wall and CPU; the first frame, which sets up
the map, left out), with the time relative to ``vo``'s.

KITTI: the reference is the chain of point-to-plane ICP between consecutive Velodyne scans
(every 5th frame, seeded by OXTS; bench/vo_kitti.py ``lidar_icp_trajectory``): OXTS's first
heading is off the drive's direction by about a degree, which alone is a drift of more than
a percent (``bench/vo_kitti.py`` prints it). Drift against OXTS is printed beside it, and
the endpoint error split into the chain's own axes: along its start-to-end direction,
lateral (level, to the left of it) and up. ``--synthetic N``: the first N held-out streets
of the trainer (tsmap.app.train.held_out_synthetic, full KITTI size), against their exact
poses.
``--rooms SEEDS`` (comma-separated): also the handheld rooms of those seeds (the synthetic
world's ``handheld`` scene, ``--synthetic-frames`` frames), against their exact poses.
``--disparity-offset PX`` gives ``kiss`` a known disparity offset (``vo+kiss`` takes VO's).

``--bias``: each ``kiss`` source's registration apart from its drift. Its map is built at
reference poses (VO's on KITTI, whose heading follows the Velodyne chain's closely; the
exact ones on the streets) and every frame is registered from its reference pose, the
offset fixed at the source's ``disparity_offset_px`` (``--disparity-offset``). An unbiased
registration stays there on average; the mean deviation per third of the sequence (yaw, +
to the right; lateral, + right; forward) is what each frame adds to the drift. It takes a
fraction of a tracking run and separates what a setting does to one registration from what
the chain does with it.

``--spread FIELD=V1,V2,...`` (KITTI): every ``kiss`` / ``vo+kiss`` source also runs once per
value of that KissIcpConfig field, and a table gives its drift at each, their mean, median
and range, the mean along / lateral error and the offset each run ended with. One drift
figure on one 55 m drive is one draw: settings a few percent apart (a max depth of 38 or
40 m instead of 39) move it by more than most changes do, and the spread says how much.

``--draws N``: every sequence is also run N - 1 more times on copies of its frames in which
``--draw-pixels`` pixels of each image (8 by default, of ~466k) are one grey level brighter
or darker (seeded by draw, frame and eye), SGBM recomputed on them. A change that small is
far below the sensor's own noise, yet it moves VO's drift on a held-out street by a tenth
of a point or so: which corner a bucket keeps, which match RANSAC draws. The table gives
each source's drift on the frames as they are and its mean, standard deviation, median and
range over the draws: what one figure can be trusted to.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


def make_source(spec: str, disparity_offset_px: float = 0.0):
    """A pose source by name; ``kiss[FIELD=VALUE,...]`` (or ``vo+kiss[...]``) sets
    KissIcpConfig fields, so variants run side by side on the same depth."""
    import dataclasses

    from tsmap.pose import KissIcpConfig, PoseConfig, make_pose_source

    if spec.endswith("]") and "[" in spec:
        base, body = spec[:-1].split("[", 1)
        fields = {f.name: f for f in dataclasses.fields(KissIcpConfig)}
        overrides = {}
        for item in filter(None, body.split(";")):
            key, value = item.split("=", 1)
            if key not in fields:
                raise SystemExit(f"{spec}: KissIcpConfig has no field {key!r}")
            default = getattr(KissIcpConfig(), key)
            if value == "none":
                overrides[key] = None
            elif isinstance(default, bool):
                overrides[key] = value.lower() in ("1", "true", "yes", "on")
            else:
                overrides[key] = type(default if default is not None else 1.0)(value)
        # A field given in the brackets wins over --disparity-offset.
        kiss = KissIcpConfig(**{"disparity_offset_px": disparity_offset_px if base == "kiss"
                                else 0.0, **overrides})
        return make_pose_source(base, config=PoseConfig(kiss=kiss))

    if spec == "kiss":
        return make_pose_source("kiss", config=PoseConfig(kiss=KissIcpConfig(
            disparity_offset_px=disparity_offset_px)))
    return make_pose_source(spec)


def run_interleaved(specs: list[str], frames, depths, disparity_offset_px: float = 0.0):
    """{spec: (poses N x 4 x 4, valid N, wall ms N, cpu ms N, winners N, offset px N)}: the
    offset is the disparity offset the source held after each frame (nan: none); the poses
    are the last each source gave a frame (kiss revises its first frames')."""
    from tsmap.pose import update_with_depth

    sources = {s: make_source(s, disparity_offset_px) for s in specs}
    n = len(frames)
    est = {s: [] for s in specs}
    valid = {s: [] for s in specs}
    wall = {s: np.zeros(n) for s in specs}
    cpu = {s: np.zeros(n) for s in specs}
    winners = {s: [] for s in specs}
    offsets = {s: np.full(n, np.nan) for s in specs}
    position = {}  # frame index -> position in the sequence
    for i, (f, d) in enumerate(zip(frames, depths, strict=True)):
        position[int(f.index)] = i
        for s, src in sources.items():
            t0, c0 = time.perf_counter(), time.process_time()
            e = update_with_depth(src, f, d)
            wall[s][i] = 1000.0 * (time.perf_counter() - t0)
            cpu[s][i] = 1000.0 * (time.process_time() - c0)
            est[s].append(e.world_from_cam)
            # Poses the source revised for earlier frames replace theirs, as in a run.
            for index, pose in src.take_revised_poses().items():
                est[s][position[index]] = pose
            valid[s].append(e.valid)
            winners[s].append(src.frame_label(e))
            if src.disparity_offset_px is not None:
                offsets[s][i] = float(src.disparity_offset_px)
    return {s: (np.stack(est[s]), np.array(valid[s]), wall[s], cpu[s], winners[s], offsets[s])
            for s in specs}


def perturbed(frames, draw: int, pixels: int) -> list:
    """Copies of ``frames`` with ``pixels`` pixels of each image moved by one grey level (all
    three channels, up or down, clipped), seeded by (draw, frame, eye)."""
    import dataclasses

    out = []
    for i, f in enumerate(frames):
        eyes = []
        for e, img in enumerate((f.left, f.right)):
            rng = np.random.default_rng([draw, i, e, 7])
            flat = img.reshape(-1, img.shape[-1]).astype(np.int16)
            at = rng.choice(len(flat), pixels, replace=False)
            flat[at] += rng.choice(np.array([-1, 1], np.int16), pixels)[:, None]
            eyes.append(np.clip(flat, 0, 255).astype(np.uint8).reshape(img.shape))
        out.append(dataclasses.replace(f, left=eyes[0], right=eyes[1]))
    return out


def run_draws(args, specs, frames, sgbm, score) -> dict:
    """{spec: [score of draw 1, ...]}: ``score(poses)`` of each source on the perturbed
    copies of ``frames``, depth from ``sgbm`` (draw 0, the frames as they are, is the
    caller's)."""
    out: dict = {s: [] for s in specs}
    for k in range(1, args.draws):
        pf = perturbed(frames, k, args.draw_pixels)
        res = run_interleaved(specs, pf, [sgbm(f) for f in pf], args.disparity_offset)
        for s in specs:
            out[s].append(score(res[s][0]))
    return out


def draw_table(first: dict, draws: dict, pixels: int) -> dict:
    """Print and return, per source, drift on the frames as they are and over all draws."""
    n = 1 + len(next(iter(draws.values())))
    print(f"\ndrift % over {n} draws ({pixels} pixels of each image moved by one grey level "
          "in every draw after the first):")
    print(f"{'source':14s} {'as is':>6s} {'mean':>6s} {'sd':>6s} {'median':>6s}  range")
    out = {}
    for s, rest in draws.items():
        d = np.array([first[s], *rest])
        print(f"{s:14s} {d[0]:6.3f} {d.mean():6.3f} {d.std(ddof=1):6.3f} {np.median(d):6.3f}  "
              f"{d.min():.3f}-{d.max():.3f}")
        out[s] = {"drift_pct": d.tolist(), "mean": float(d.mean()), "sd": float(d.std(ddof=1)),
                  "median": float(np.median(d))}
    return out


def registration_bias(spec: str, frames, depths, reference: np.ndarray,
                      disparity_offset_px: float = 0.0, parts: int = 3) -> dict:
    """A kiss source's per-frame registration bias against ``reference`` (world_from_cam per
    frame): the map is built at the reference poses, every frame after the first registered
    from its own reference pose, the disparity offset fixed. Returns the per-frame deviations
    (yaw deg, + to the right; lateral and forward mm in the camera's axes) and their mean and
    standard deviation over ``parts`` consecutive parts of the sequence."""
    import dataclasses

    from tsmap.core.geometry import axis_angle_from_rotation, invert
    from tsmap.pose import KissIcpOdometry

    given = make_source(spec, disparity_offset_px)
    if not isinstance(given, KissIcpOdometry):
        raise SystemExit(f"--bias {spec}: expected a kiss source")
    src = KissIcpOdometry(dataclasses.replace(given.config, estimate_disparity_offset=False))
    rows = []
    for i, (f, d) in enumerate(zip(frames, depths, strict=True)):
        pts = src.points(f, d)
        if i:
            reg = src.align(pts, reference[i])
            dev = invert(reference[i]) @ reg.world_from_cam
            rows.append((i, float(np.degrees(axis_angle_from_rotation(dev[:3, :3]))[1]),
                         1000.0 * dev[0, 3], 1000.0 * dev[2, 3]))
        src.commit(pts, reference[i])
    r = np.array(rows)
    columns = ((1, "yaw_deg"), (2, "lateral_mm"), (3, "forward_mm"))
    summary = []
    for part in np.array_split(r, parts):
        summary.append({"frames": [int(part[0, 0]), int(part[-1, 0])],
                        **{f"{k}_mean": float(part[:, j].mean()) for j, k in columns},
                        **{f"{k}_sd": float(part[:, j].std()) for j, k in columns}})
    return {"source": spec, "offset_px": float(src.disparity_offset_px), "parts": summary,
            "frames": [{"frame": int(a), "yaw_deg": b, "lateral_mm": c, "forward_mm": e}
                       for a, b, c, e in rows]}


def bias_table(title: str, biases: list[dict]) -> None:
    print(f"\nregistration bias, {title} (map at the reference poses, each frame registered "
          "from its own; mean ± sd per part):")
    print(f"{'source':40s} {'frames':>7s} {'yaw deg':>16s} {'lateral mm':>14s} "
          f"{'forward mm':>14s}")
    for b in biases:
        for p in b["parts"]:
            print(f"{b['source']:40s} {p['frames'][0]:3d}-{p['frames'][1]:<3d} "
                  f"{p['yaw_deg_mean']:+7.3f} ± {p['yaw_deg_sd']:.3f} "
                  f"{p['lateral_mm_mean']:+6.1f} ± {p['lateral_mm_sd']:4.1f} "
                  f"{p['forward_mm_mean']:+6.1f} ± {p['forward_mm_sd']:4.1f}")


def bias_specs(specs: list[str]) -> list[str]:
    return [s for s in specs if s.startswith("kiss")]


def endpoint_pct(est_end: np.ndarray, ref_end: np.ndarray, length_m: float) -> float:
    return float(100.0 * np.linalg.norm(est_end[:3, 3] - ref_end[:3, 3]) / length_m)


def endpoint_axes(est_end: np.ndarray, ref_start: np.ndarray, ref_end: np.ndarray
                  ) -> tuple[float, float, float]:
    """(along, lateral, up) m: the endpoint error in the reference's start-to-end direction,
    the level direction to its left and camera up (-y of the first camera)."""
    err = est_end[:3, 3] - ref_end[:3, 3]
    up = np.array([0.0, -1.0, 0.0])
    along = ref_end[:3, 3] - ref_start[:3, 3]
    along = along - (along @ up) * up
    along /= np.linalg.norm(along)
    left = np.cross(up, along)
    return float(err @ along), float(err @ left), float(err @ up)


def spread_specs(specs: list[str], spread: str | None
                 ) -> tuple[str, dict[str, list[tuple[str, str]]]]:
    """(FIELD, {kiss source: [(value, its spec with FIELD=value)]}) for ``--spread
    FIELD=V1,V2``; ("", {}) without it."""
    if not spread:
        return "", {}
    if "=" not in spread:
        raise SystemExit(f"--spread {spread!r}: expected FIELD=V1,V2,...")
    field, values = spread.split("=", 1)
    out = {}
    for s in specs:
        if not (s.startswith("kiss") or s.startswith("vo+kiss")):
            continue
        variants = []
        for v in filter(None, (x.strip() for x in values.split(","))):
            item = f"{field}={v}"
            variants.append((v, f"{s[:-1]};{item}]" if s.endswith("]") else f"{s}[{item}]"))
        out[s] = variants
    return field, out


def report(title: str, results: dict, scores: dict) -> list[dict]:
    """Print one table; returns its rows."""
    rows = []
    base = results.get("vo")
    base_ms = float(np.median(base[3][1:])) if base is not None else None
    print(f"\n{title}")
    print(f"{'source':14s} {'drift %':>8s} {'ATE m':>7s} {'inv':>4s} {'wall ms':>8s} "
          f"{'cpu ms':>7s} {'x vo':>5s} {'offset':>7s}  winners")
    for s, (_, valid, wall, cpu, winners, offsets) in results.items():
        drift, ate = scores[s]
        cpu_ms = float(np.median(cpu[1:]))
        counts = {k: winners.count(k) for k in sorted(set(winners))}
        ratio = cpu_ms / base_ms if base_ms else float("nan")
        print(f"{s:14s} {drift:8.3f} {ate:7.3f} {int((~valid).sum()):4d} "
              f"{float(np.median(wall[1:])):8.1f} {cpu_ms:7.1f} {ratio:5.2f} "
              f"{offsets[-1]:7.3f}  {counts}")
        rows.append({"source": s, "drift_pct": drift, "ate_m": ate,
                     "invalid": int((~valid).sum()), "wall_ms_median": float(np.median(wall[1:])),
                     "cpu_ms_median": cpu_ms, "cpu_vs_vo": None if np.isnan(ratio) else ratio,
                     "winners": counts,
                     "disparity_offset_px": None if np.isnan(offsets[-1]) else offsets[-1],
                     "disparity_offset_by_frame": [None if np.isnan(v) else round(float(v), 4)
                                                   for v in offsets]})
    return rows


def kitti(args, specs) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.pose import ate, endpoint_drift
    from vo_kitti import lidar_icp_trajectory

    drive = Path(args.drive)
    seq = KittiRawSequence(drive)
    n = len(seq) if args.frames is None else min(args.frames, len(seq))
    gt = np.asarray(seq.gt_poses())[:n]
    frames = [seq[i] for i in range(n)]
    sgbm = SgbmEstimator()
    depths = [sgbm(f) for f in frames]
    scans = sorted(int(p.stem) for p in (drive / "velodyne_points" / "data").glob("*.bin"))
    scans = [i for i in scans if i < n]
    lidar = lidar_icp_trajectory(drive, gt, scans)
    length = endpoint_drift(gt, gt)["path_length_m"]
    field, variants = spread_specs(specs, args.spread)
    extra = [v for vs in variants.values() for _, v in vs if v not in specs]
    results = run_interleaved(specs + extra, frames, depths, args.disparity_offset)
    scores, oxts, axes = {}, {}, {}
    for s, (est, *_rest) in results.items():
        scores[s] = (endpoint_pct(est[scans[-1]], lidar[-1], length),
                     ate(est[scans], lidar)["rmse"])
        oxts[s] = endpoint_drift(est, gt)["percent"]
        axes[s] = endpoint_axes(est[scans[-1]], lidar[0], lidar[-1])
    rows = report(f"KITTI {drive.name}: {n} frames, {length:.1f} m; against the Velodyne ICP "
                  f"chain (frames {scans[0]}..{scans[-1]}, every 5th)",
                  {s: results[s] for s in specs}, scores)
    for r in rows:
        r["drift_vs_oxts_pct"] = oxts[r["source"]]
        r["along_m"], r["lateral_m"], r["up_m"] = axes[r["source"]]
    print("drift against OXTS: " + ", ".join(f"{s} {oxts[s]:.2f} %" for s in specs))
    print("endpoint error in the chain's axes (m), along / lateral / up: " + ", ".join(
        f"{s} {a:+.3f} / {b:+.3f} / {c:+.3f}" for s, (a, b, c) in
        ((s, axes[s]) for s in specs)))
    out = {"sequence": drive.name, "frames": n, "path_m": length, "rows": rows}
    if variants:
        print(f"\nspread over {field} (drift %, offset px at the end):")
        out["spread"] = {"field": field, "sources": {}}
        for s, vs in variants.items():
            drifts = np.array([scores[v][0] for _, v in vs])
            along = np.mean([axes[v][0] for _, v in vs])
            lateral = np.mean([axes[v][1] for _, v in vs])
            cells = " ".join(f"{val}: {scores[v][0]:.2f} ({results[v][5][-1]:.2f})"
                             for val, v in vs)
            print(f"{s:14s} {cells} | mean {drifts.mean():.3f}, median "
                  f"{np.median(drifts):.3f}, {drifts.min():.2f}-{drifts.max():.2f}; "
                  f"along {along:+.2f} m, lateral {lateral:+.2f} m")
            out["spread"]["sources"][s] = {
                "values": [val for val, _ in vs], "drift_pct": drifts.tolist(),
                "along_m": [axes[v][0] for _, v in vs],
                "lateral_m": [axes[v][1] for _, v in vs],
                "offset_px": [None if np.isnan(results[v][5][-1]) else float(results[v][5][-1])
                              for _, v in vs]}
    if args.bias:
        if "vo" not in results:
            raise SystemExit("--bias on KITTI: VO's poses are the reference; add vo to --sources")
        out["bias"] = [registration_bias(s, frames, depths, results["vo"][0],
                                         args.disparity_offset) for s in bias_specs(specs)]
        bias_table(f"KITTI {drive.name}, against VO's poses", out["bias"])
    if args.draws > 1:
        draws = run_draws(args, specs, frames, sgbm,
                          lambda est: endpoint_pct(est[scans[-1]], lidar[-1], length))
        out["draws"] = draw_table({s: scores[s][0] for s in specs}, draws, args.draw_pixels)
    return out


def synthetic(args, specs) -> list[dict]:
    from tsmap.app.train import held_out_synthetic
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.pose import ate, endpoint_drift

    sgbm = SgbmEstimator()
    out = []
    for k, seq in enumerate(held_out_synthetic(args.synthetic, args.synthetic_frames,
                                               (375, 1242))):
        frames = [seq[i] for i in range(len(seq))]
        depths = [sgbm(f) for f in frames]
        gt = np.asarray(seq.gt_poses())
        results = run_interleaved(specs, frames, depths, args.disparity_offset)
        scores = {s: (endpoint_drift(r[0], gt)["percent"], ate(r[0], gt)["rmse"])
                  for s, r in results.items()}
        length = endpoint_drift(gt, gt)["path_length_m"]
        rows = report(f"held-out street {k} (seed {90_000_000 + k}): {len(frames)} frames, "
                      f"{length:.1f} m; against the exact poses", results, scores)
        out.append({"sequence": f"street {90_000_000 + k}", "path_m": length, "rows": rows})
        if args.bias:
            out[-1]["bias"] = [registration_bias(s, frames, depths, gt, args.disparity_offset)
                               for s in bias_specs(specs)]
            bias_table(f"street {90_000_000 + k}, against the exact poses", out[-1]["bias"])
        if args.draws > 1:
            draws = run_draws(args, specs, frames, sgbm,
                              lambda est, gt=gt: endpoint_drift(est, gt)["percent"])
            out[-1]["draws"] = draw_table({s: scores[s][0] for s in specs}, draws,
                                          args.draw_pixels)
    return out


def rooms(args, specs) -> list[dict]:
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.pose import ate, endpoint_drift

    sgbm = SgbmEstimator()
    out = []
    for seed in args.rooms:
        seq = make_synthetic(SyntheticConfig(scene="handheld", frames=args.synthetic_frames,
                                             seed=seed))
        frames = [seq[i] for i in range(len(seq))]
        depths = [sgbm(f) for f in frames]
        gt = np.asarray(seq.gt_poses())
        results = run_interleaved(specs, frames, depths, args.disparity_offset)
        scores = {s: (endpoint_drift(r[0], gt)["percent"], ate(r[0], gt)["rmse"])
                  for s, r in results.items()}
        length = endpoint_drift(gt, gt)["path_length_m"]
        rows = report(f"handheld room (seed {seed}): {len(frames)} frames, {length:.2f} m; "
                      "against the exact poses", results, scores)
        out.append({"sequence": f"room {seed}", "path_m": length, "rows": rows})
    return out


def _seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integer seeds, "
                                         "e.g. 90000000,90000001") from None


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", default=str(DEFAULT_DRIVE))
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--sources", default="vo,kiss,vo+kiss")
    ap.add_argument("--synthetic", type=int, default=0,
                    help="also run the first N held-out synthetic streets")
    ap.add_argument("--synthetic-frames", type=int, default=40)
    ap.add_argument("--no-kitti", action="store_true")
    ap.add_argument("--disparity-offset", type=float, default=0.0,
                    help="disparity offset (px) given to kiss")
    ap.add_argument("--spread", default=None, metavar="FIELD=V1,V2,...",
                    help="KITTI: also run every kiss source once per value of a KissIcpConfig "
                         "field and report the spread of its drift")
    ap.add_argument("--bias", action="store_true",
                    help="also measure each kiss source's per-frame registration bias against "
                         "a map built at reference poses (VO's on KITTI, exact on the streets)")
    ap.add_argument("--draws", type=int, default=1,
                    help="run every sequence N times, all but the first on frames with "
                         "--draw-pixels pixels an image moved by one grey level")
    ap.add_argument("--draw-pixels", type=int, default=8)
    ap.add_argument("--rooms", type=_seeds, default=[],
                    help="also run the handheld rooms of these seeds (comma-separated)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.draws < 1 or args.draw_pixels < 1:
        raise SystemExit(f"--draws {args.draws} / --draw-pixels {args.draw_pixels}: expected "
                         "integers >= 1")
    specs = [s.strip() for s in args.sources.split(",") if s.strip()]  # "kiss[a=1;b=2]"
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; sources run "
          "interleaved frame by frame")
    results: dict = {"sources": specs}
    if not args.no_kitti:
        results["kitti"] = kitti(args, specs)
    if args.synthetic:
        results["synthetic"] = synthetic(args, specs)
    if args.rooms:
        results["rooms"] = rooms(args, specs)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, allow_nan=False))
    return results


if __name__ == "__main__":
    main()
