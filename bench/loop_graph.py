"""The pose graph (pose/loop/graph.py) on the 2-lap block, without running the pipeline.

Usage: python bench/loop_graph.py [DRIVE] [--fit | --timing] [--kernel dcs|gnc|cauchy|none]
                                  [--seeds N] [--false N] [--false-kind far|near]
                                  [--odometry POSES_KITTI] [--every K] [--optimize-loops I,J,..]
                                  [--json PATH]

The trajectory is the drive's ground truth (KITTI raw layout, 2 laps of the synthetic block,
frame 425 at the start pose again). Keyframes every 1.5 m or 10 degrees of odometry, as the
closer takes them. Odometry: the true motion of each frame composed with noise drawn from the
odometry model (`odometry_information`'s random walk, its constants from --sim-* or the
GraphConfig defaults), seeded; or, with --odometry, a real run's poses_kitti.txt. Loop edges:
every --every-th keyframe of the second lap against the first lap's keyframe nearest it (the
true relative pose with 2 cm / 0.1 deg noise); --false N adds wrong loops (an aliased place
claimed to be the same place). The graph is optimised at each loop, as the closer does.

--fit prints the odometry model's drift (no graph): RMS relative error over 2-200 m segments,
the gap, ATE and KITTI t_rel / r_rel of one lap, the gap and ATE of both, over --seeds draws;
with --odometry the same of that real run beside it, to fit the model's constants to the VO.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = Path("/work/data/block2/2011_01_01/2011_01_01_drive_0001_sync")
LAP_FRAMES = 425  # frames per lap of the block at seed 0 (frame 425 is the start pose again)


def load_gt(drive: Path) -> np.ndarray:
    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    return KittiRawSequence(drive).gt_poses()


def exp6(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of a [rotation vector, translation] 6-vector (the graph's error form)."""
    from tsmap.core.geometry import make_pose, rotation_from_axis_angle

    return make_pose(rotation_from_axis_angle(xi[:3]), xi[3:])


def simulate_odometry(gt: np.ndarray, cfg, seed: int) -> np.ndarray:
    """Each frame's true motion with noise from the odometry model of ``cfg``."""
    from tsmap.core.geometry import relative_pose
    from tsmap.pose.loop.graph import odometry_information

    rng = np.random.default_rng(seed)
    odo = [gt[0].copy()]
    for k in range(1, len(gt)):
        rel = relative_pose(gt[k - 1], gt[k])
        sigma = 1.0 / np.sqrt(np.diag(odometry_information(rel, cfg)))
        odo.append(odo[-1] @ rel @ exp6(rng.normal(0.0, sigma)))
    return np.stack(odo)


def keyframes(odo: np.ndarray, translation_m: float = 1.5, rotation_deg: float = 10.0
              ) -> np.ndarray:
    from tsmap.pose.keyframes import KeyframeSelector

    sel = KeyframeSelector(translation_m, rotation_deg)
    return np.array([k for k in range(len(odo)) if sel.is_keyframe(odo[k])])


def true_loops(gt: np.ndarray, kf: np.ndarray, every: int) -> list[tuple[int, int]]:
    """(match keyframe, query keyframe): each --every-th second-lap keyframe, and the last (back
    at the start), with the first-lap keyframe nearest it (within 2 m)."""
    first = np.flatnonzero(kf < LAP_FRAMES)
    second = np.flatnonzero(kf >= LAP_FRAMES)
    out = []
    for n, q in enumerate(second):
        if n % every and n != len(second) - 1:
            continue
        d = np.linalg.norm(gt[kf[first], :3, 3] - gt[kf[q], :3, 3], axis=1)
        m = int(first[np.argmin(d)])
        if d.min() < 2.0:
            out.append((m, int(q)))
    return out


def false_loops(gt: np.ndarray, kf: np.ndarray, count: int, kind: str = "far"
                ) -> list[tuple[int, int]]:
    """Aliased places, at positions fixed on the lap so every run sees the same ones.
    ``far``: a keyframe matched to one 30-60 m of path before it (the first in the first lap,
    before any true loop can contradict it); ``near``: a second-lap keyframe matched to the
    first-lap keyframe 4-6 m before its true place (a repeated facade), which the odometry
    alone cannot tell from a true loop."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0),
                                                          axis=1))])
    lap = cum[LAP_FRAMES]
    # (query at this share of the path, match this many metres of path before it)
    if kind == "far":
        plan = [(0.70, 40.0), (1.30, 30.0), (1.75, 60.0)][:count]
    else:
        plan = [(1.02, lap + 5.0), (1.40, lap + 4.0), (1.80, lap + 6.0)][:count]
    out = []
    s_kf = cum[kf]
    for share, back in plan:
        q = int(np.argmin(np.abs(s_kf - share * lap)))
        m = int(np.argmin(np.abs(s_kf - (s_kf[q] - back))))
        out.append((m, q))
    return out


def run_graph(gt, odo, kf, loops, wrong, cfg, seed, optimize_at=None):
    """Feed the keyframes in order, add each loop at its query keyframe and optimise, as the
    closer does. Returns the final keyframe poses and per-optimisation records."""
    from tsmap.core.geometry import relative_pose
    from tsmap.pose.loop.graph import PoseGraph, loop_information, odometry_information

    rng = np.random.default_rng(seed + 1000)
    g = PoseGraph(cfg)
    by_query: dict[int, list] = {}
    for m, q in loops:
        noise = np.concatenate([rng.normal(0, np.radians(0.1), 3), rng.normal(0, 0.02, 3)])
        by_query.setdefault(q, []).append((m, relative_pose(gt[kf[m]], gt[kf[q]])
                                           @ exp6(noise), False))
    for m, q in wrong:
        # The aliased place is claimed to be the same place, 1 m ahead.
        claim = exp6(np.array([0, 0, 0, 0.0, 0.0, 1.0]))
        by_query.setdefault(q, []).append((m, claim, True))
    info = loop_information(dataclasses.replace(cfg, loop_translation_sigma_m=0.02,
                                                loop_rotation_sigma_deg=0.1))
    records = []
    n_loops = 0
    for n, f in enumerate(kf):
        g.add_node(n, odo[f])
        if n:
            rel = relative_pose(odo[kf[n - 1]], odo[f])
            g.add_odometry(n - 1, n, rel, odometry_information(rel, cfg))
        if n not in by_query:
            continue
        for m, claim, _ in by_query[n]:
            g.add_loop(m, n, claim, info)
            n_loops += 1
        if optimize_at is not None and n not in optimize_at:
            continue
        res = g.optimize()
        records.append({"nodes": n + 1, "loops": n_loops, "ms": res.ms,
                        "kept": len(res.loops_kept), "rejected": len(res.loops_rejected),
                        "solves": res.solves})
    if not records or optimize_at is not None:
        res = g.optimize()
    wrong_set = {(m, q) for m, q in wrong}
    order = [(m, q) for q in sorted(by_query) for m, _, _ in by_query[q]]
    gate_true = [g_ for e, g_ in zip(order, res.loop_gate, strict=True) if e not in wrong_set]
    gate_false = [g_ for e, g_ in zip(order, res.loop_gate, strict=True) if e in wrong_set]
    kept_wrong = [e for e in res.loops_kept if e in wrong_set]
    rejected_true = [e for e in res.loops_rejected if e not in wrong_set]
    est = g.poses()
    poses = np.stack([est[k] for k in range(len(kf))])
    return poses, records, {"wrong_kept": len(kept_wrong), "true_rejected": len(rejected_true),
                            "loops": len(res.loops_kept) + len(res.loops_rejected),
                            "gate_true_max": max(gate_true, default=None),
                            "gate_true_first": gate_true[0] if gate_true else None,
                            "gate_false_min": min(gate_false, default=None)}


def trajectory_figures(est: np.ndarray, gt: np.ndarray) -> dict:
    from tsmap.pose.metrics import ate

    return {"ate_m": ate(est, gt)["rmse"],
            "gap_m": float(np.linalg.norm(est[-1, :3, 3] - est[0, :3, 3])),
            "gap_true_m": float(np.linalg.norm(gt[-1, :3, 3] - gt[0, :3, 3]))}


def timing(gt: np.ndarray, cfg, sizes=(300, 450, 600), repeat: int = 3) -> list[dict]:
    """ms of one optimisation at N keyframes (spread evenly over the 2 laps, seed 0 noise,
    true loops as in the runs): with every loop new (from the odometry), and with one loop
    new after the others were optimised (what the closer does at each loop). The minimum
    over ``repeat`` runs, which filters out the other processes of a shared machine."""
    from tsmap.core.geometry import relative_pose
    from tsmap.pose.loop.graph import PoseGraph, loop_information, odometry_information

    odo = simulate_odometry(gt, cfg, 0)
    info = loop_information(dataclasses.replace(cfg, loop_translation_sigma_m=0.02,
                                                loop_rotation_sigma_deg=0.1))
    out = []
    for n in sizes:
        kf = np.unique(np.round(np.linspace(0, len(gt) - 1, n)).astype(int))
        loops = true_loops(gt, kf, 5)
        cold, warm = [], []
        for _ in range(repeat):
            g = PoseGraph(cfg)
            for k, f in enumerate(kf):
                g.add_node(k, odo[f])
                if k:
                    rel = relative_pose(odo[kf[k - 1]], odo[f])
                    g.add_odometry(k - 1, k, rel, odometry_information(rel, cfg))
            for m, q in loops[:-1]:
                g.add_loop(m, q, relative_pose(gt[kf[m]], gt[kf[q]]), info)
            cold.append(g.optimize().ms)
            m, q = loops[-1]
            g.add_loop(m, q, relative_pose(gt[kf[m]], gt[kf[q]]), info)
            warm.append(g.optimize().ms)
        row = {"nodes": len(kf), "loops": len(loops), "all_new_ms": min(cold),
               "one_new_ms": min(warm)}
        print(f"{cfg.loop_kernel}: {row['nodes']} nodes, {row['loops']} loops: "
              f"all loops new {row['all_new_ms']:.0f} ms, one new {row['one_new_ms']:.0f} ms")
        out.append(row)
    return out


SEGMENTS_M = (2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0)


def drift_figures(est: np.ndarray, gt: np.ndarray) -> dict:
    """RMS relative error (translation m, rotation deg) over segments of each length of
    SEGMENTS_M, and the gap and ATE after one lap and after the whole drive."""
    from tsmap.pose.metrics import (
        _cumulative_distance,
        _pairs_at_distance,
        _relative_errors,
        ate,
        endpoint_drift,
        kitti_segment_errors,
    )

    dist = _cumulative_distance(gt)
    out = {}
    for length in SEGMENTS_M:
        i, j = _pairs_at_distance(dist, length)
        t, r = _relative_errors(est, gt, i, j)
        out[f"{length:g}m"] = (float(np.sqrt(np.mean(t ** 2))), float(np.sqrt(np.mean(r ** 2))))
    lap = slice(0, LAP_FRAMES + 1)
    k = kitti_segment_errors(est[lap], gt[lap])
    out["lap"] = (endpoint_drift(est[lap], gt[lap])["endpoint_m"], ate(est[lap], gt[lap])["rmse"],
                  k["translation_pct"], k["rotation_deg_per_100m"])
    out["drive"] = (endpoint_drift(est, gt)["endpoint_m"], ate(est, gt)["rmse"])
    return out


def fit(gt: np.ndarray, cfg, seeds: int, odometry: np.ndarray | None) -> None:
    """The odometry model's drift (RMS over ``seeds`` draws) beside a real run's."""
    rows = [("model", [drift_figures(simulate_odometry(gt, cfg, s), gt) for s in range(seeds)])]
    if odometry is not None:
        rows.insert(0, ("real run", [drift_figures(odometry, gt)]))
    print("segment RMS error, translation m / rotation deg; lap: gap m, ATE m, t_rel %, "
          "r_rel deg/100m; drive: gap m, ATE m")
    for name, figs in rows:
        cells = []
        for length in SEGMENTS_M:
            v = np.array([f[f"{length:g}m"] for f in figs])
            t, r = np.sqrt(np.mean(v ** 2, axis=0))
            cells.append(f"{length:g}m {t:.3f}/{r:.3f}")
        lap = np.mean([f["lap"] for f in figs], axis=0)
        drive = np.mean([f["drive"] for f in figs], axis=0)
        print(f"{name:>9}: " + "  ".join(cells)
              + "  | lap " + " ".join(f"{x:.3f}" for x in lap)
              + "  | drive " + " ".join(f"{x:.3f}" for x in drive))


def main() -> None:
    from tsmap.core.geometry import relative_pose  # noqa: F401  (import check before timing)
    from tsmap.pose.loop.graph import GraphConfig, correct_frames
    from tsmap.pose.trajectory import read_kitti

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--fit", action="store_true")
    ap.add_argument("--timing", action="store_true",
                    help="ms of one optimisation at 300, 450 and 600 keyframes")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--kernel", default=None)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--false", type=int, default=0, dest="n_false")
    ap.add_argument("--false-kind", choices=("far", "near"), default="far")
    ap.add_argument("--kf-translation", type=float, default=1.5,
                    help="keyframe travel (m); below a frame's travel every frame is one")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--optimize-loops", type=str, default=None,
                    help="optimise only at these loop numbers (comma-separated, 1-based) and "
                         "at the end")
    ap.add_argument("--odometry", type=Path, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a GraphConfig field (of the graph and of the simulated noise)")
    ap.add_argument("--sim", action="append", default=[], metavar="FIELD=VALUE",
                    help="a GraphConfig odometry field for the simulated noise only")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    def parse(pairs):
        return {k: (int(v) if v.isdigit() else float(v) if v[0].isdigit() or v[0] == "." else v)
                for k, v in (p.split("=", 1) for p in pairs)}

    over = parse(args.set)
    if args.kernel:
        over["loop_kernel"] = args.kernel
    cfg = GraphConfig(**over)
    import gtsam  # noqa: F401  (imported before the first optimisation is timed)
    sim_cfg = dataclasses.replace(cfg, **parse(args.sim))
    gt = load_gt(args.drive)
    if args.fit:
        real = None
        if args.odometry:
            real = read_kitti(args.odometry)
            real = gt[0] @ np.linalg.inv(real[0]) @ real
        fit(gt, sim_cfg, args.seeds, real)
        return
    if args.timing:
        rows = timing(gt, cfg, repeat=args.repeat)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return
    out = []
    seeds = [0] if args.odometry else range(args.seeds)
    for seed in seeds:
        odo = read_kitti(args.odometry) if args.odometry else simulate_odometry(gt, sim_cfg, seed)
        if len(odo) != len(gt):
            raise SystemExit(f"{args.odometry}: {len(odo)} poses, the drive has {len(gt)}")
        odo = gt[0] @ np.linalg.inv(odo[0]) @ odo
        kf = keyframes(odo, args.kf_translation)
        loops = true_loops(gt, kf, args.every)
        wrong = false_loops(gt, kf, args.n_false, args.false_kind)
        at = None
        if args.optimize_loops:
            order = sorted({q for _, q in loops + wrong})
            at = {order[int(i) - 1] for i in args.optimize_loops.split(",")}
        t0 = time.perf_counter()
        kf_poses, records, verdict = run_graph(gt, odo, kf, loops, wrong, cfg, seed, at)
        wall = time.perf_counter() - t0
        row = {"seed": seed, "keyframes": len(kf), "true_loops": len(loops),
               "false_loops": len(wrong), **verdict, "wall_s": wall,
               "odometry": trajectory_figures(odo, gt),
               "keyframes_after": trajectory_figures(kf_poses, gt[kf]),
               "records": records}
        for mode in ("anchor", "interpolate"):
            row[mode] = trajectory_figures(correct_frames(odo, kf, kf_poses, mode), gt)
        out.append(row)
        ms = [r["ms"] for r in records]
        big = [r["ms"] for r in records if 300 <= r["nodes"] <= 600]
        print(f"seed {seed}: {len(kf)} kf, loops {len(loops)}+{len(wrong)} false "
              f"(false kept {verdict['wrong_kept']}, true rejected {verdict['true_rejected']}); "
              f"ATE {row['odometry']['ate_m']:.3f} -> anchor {row['anchor']['ate_m']:.4f} / "
              f"interp {row['interpolate']['ate_m']:.4f} m; gap "
              f"{row['odometry']['gap_m']:.3f} -> {row['anchor']['gap_m']:.3f} m; "
              f"{len(ms)} optimisations, ms median {np.median(ms):.1f} max {max(ms):.1f}"
              + (f", at 300-600 nodes median {np.median(big):.1f}" if big else "")
              + f"; gate true first {verdict['gate_true_first']:.1f} max "
              f"{verdict['gate_true_max']:.1f}"
              + (f", false min {verdict['gate_false_min']:.0f}" if wrong else ""))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
