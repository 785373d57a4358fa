"""Place recognition (tsmap.pose.loop.places) on whole drives: loops accepted and rejected,
each checked against the ground-truth poses, and the time of every stage.

Usage:
  python bench/places.py run SOURCE [--depth gt|sgbm] [--set KEY=VALUE ...] [--json OUT]
  python bench/places.py retrieval SOURCE [--json OUT]

SOURCE is a drive folder (opened by tsmap's loaders, ``open_sequence``) or
``synthetic:SCENE:SEED:FRAMES[:HxW][:FIELD=VALUE...]``, the frames ``tsmap synth OUT --scene
SCENE --seed SEED --frames FRAMES --size HxW`` writes, rendered in memory (only the keyframes
are rendered); FIELD=VALUE sets other SyntheticConfig fields (laps=2, revisit=other_lane; the
block and orbit take their length from their laps, FRAMES is ignored there).

The odometry is the ground truth with a drift: every step's translation is longer by
``--scale`` and turns by ``--yaw`` degrees per metre about the camera's y axis (defaults
1 % and 0.005 deg/m: one 426 m block lap ends ~5 m from its start, the measured stereo VO
3.04 m). Keyframes are taken on the odometry every ``--kf-m`` metres or ``--kf-deg``
degrees. Depth: ``gt`` (the exact disparity) or ``sgbm`` (depth/sgbm.py at its defaults).

``run`` describes and detects every keyframe and reports: queries, candidates, rejections
by test, loops accepted, each accepted loop's error against the truth (a false loop: more
than 1 m or 5 degrees off), and mean ms of describe / retrieval / verification.

``retrieval`` compares retrieval indexes on the same keyframes: the bag of words (several
vocabulary sizes), an LSH index (OpenCV FLANN, rebuilt every 25 keyframes) and brute force
(every eligible keyframe matched); recall@k of the true revisits (a query whose truth has an
eligible keyframe within 4 m and 15 degrees; hit: one within 6 m and 20 degrees among the
top k) and the ms per query at 380-420 and 780-820 indexed keyframes.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

TRUE_M, TRUE_DEG = 4.0, 15.0  # a true revisit exists (the other lane is 3.5 m over)
HIT_M, HIT_DEG = 6.0, 20.0  # a retrieved keyframe is a revisit
FALSE_M, FALSE_DEG = 1.0, 5.0  # an accepted loop further off than this is false


class Drive:
    """Grey image, depth and poses of a source's frames."""

    def __init__(self, source: str, depth: str):
        self.name = source
        self.depth_kind = depth
        if source.startswith("synthetic:"):
            from tsmap.app.datasets.synthetic import make_synthetic

            parts = source.split(":")
            scene, seed, frames = parts[1], int(parts[2]), int(parts[3])
            kw: dict = {}
            for part in parts[4:]:
                if "=" in part:  # a SyntheticConfig field: laps=2, revisit=other_lane
                    key, value = part.split("=", 1)
                    kw[key] = int(value) if value.isdigit() else value
                else:
                    h, w = (int(v) for v in part.split("x"))
                    kw.update(height=h, width=w)
            self.seq = make_synthetic(scene=scene, seed=seed, frames=frames, **kw)
            self.synthetic = True
        else:
            from tsmap.app.datasets import open_sequence

            self.seq = open_sequence(source)
            self.synthetic = False
        self.calib = self.seq.calib
        self.gt = np.asarray(self.seq.gt_poses(), np.float64)
        self._sgbm = None

    def __len__(self) -> int:
        return len(self.gt)

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        if self.synthetic:
            r = self.seq.render(i)
            left, depth = r.left, (r.depth if self.depth_kind == "gt" else None)
            frame = self.seq[i] if depth is None else None
        else:
            frame = self.seq[i]
            left = frame.left
            depth = None
            if self.depth_kind == "gt":
                d = frame.gt_disparity
                if d is None:
                    raise SystemExit(f"{self.name}: frame {i} has no ground-truth disparity")
                depth = np.where(d > 0, self.calib.fx_baseline / np.maximum(d, 1e-6), 0)
        if depth is None:
            from tsmap.depth.sgbm import SgbmEstimator

            self._sgbm = self._sgbm or SgbmEstimator()
            depth = self._sgbm(frame).depth_m
        return cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), np.asarray(depth, np.float32)


def drifted(gt: np.ndarray, scale: float, yaw_deg_per_m: float) -> np.ndarray:
    from tsmap.core.geometry import invert, rotation_from_axis_angle

    out = [gt[0].copy()]
    for i in range(1, len(gt)):
        rel = invert(gt[i - 1]) @ gt[i]
        d = float(np.linalg.norm(rel[:3, 3]))
        rel[:3, 3] *= 1.0 + scale
        turn = np.eye(4)
        turn[:3, :3] = rotation_from_axis_angle([0.0, np.radians(yaw_deg_per_m * d), 0.0])
        out.append(out[-1] @ rel @ turn)
    return np.stack(out)


def keyframes(odom: np.ndarray, kf_m: float, kf_deg: float) -> list[int]:
    from tsmap.pose.keyframes import KeyframeSelector

    sel = KeyframeSelector(kf_m, kf_deg)
    return [i for i in range(len(odom)) if sel.is_keyframe(odom[i])]


def pose_error(estimate, truth) -> tuple[float, float]:
    from tsmap.core.geometry import invert, rotation_angle

    e = invert(truth) @ estimate
    return float(np.linalg.norm(e[:3, 3])), float(np.degrees(rotation_angle(e)))


def edge_error(i_from_j, world_from_i, world_from_j) -> np.ndarray:
    """[rotation vector, translation] of inv(i_from_j) @ inv(world_from_i) @ world_from_j,
    the pose graph's edge error (tsmap.pose.loop.graph)."""
    from scipy.spatial.transform import Rotation
    from tsmap.core.geometry import invert

    E = invert(i_from_j) @ invert(world_from_i) @ world_from_j
    return np.concatenate([Rotation.from_matrix(E[:3, :3]).as_rotvec(), E[:3, 3]])


def parse_sets(items: list[str]):
    from tsmap.pose.loop.places import PlaceConfig

    types = {f.name: f.type for f in fields(PlaceConfig)}
    out = {}
    for item in items:
        key, value = item.split("=", 1)
        if key not in types:
            raise SystemExit(f"--set {key}: not a PlaceConfig field")
        out[key] = float(value) if "." in value or "e" in value else int(value)
    return replace(PlaceConfig(), **out)


def gt_offset(gt, a: int, b: int) -> tuple[float, float]:
    """Distance (m) and angle (deg) between the true poses of frames a and b."""
    return pose_error(gt[a], gt[b])


class Variant:
    """One PlaceRecognizer fed the drive's keyframes, and the truth of what it decided."""

    def __init__(self, name, config, drive):
        from tsmap.pose.loop.places import PlaceRecognizer

        self.name, self.config, self.drive = name, config, drive
        self.pr = PlaceRecognizer(config, drive.calib.K, drive.calib.baseline_m)
        self.accepted: list[dict] = []
        self.verified_true = self.verified_false = 0
        self.cycles = {"true": [], "false": []}  # cycle errors of consecutive verified matches
        self._prev: list = []
        self.chi2: list[float] = []
        self.rejected_max: dict[str, list[int]] = {}  # test: [most matches, most inliers]

    def feed(self, k: int, i: int, gray, depth, odom) -> None:
        from tsmap.core.geometry import invert

        gt, pr = self.drive.gt, self.pr
        kf = pr.describe(k, i, gray, depth, odom)
        d = pr.detect(kf)
        now = []
        for m in d.verified:
            dt, dr = pose_error(m.match_from_query, invert(gt[m.match_frame]) @ gt[m.query_frame])
            ok = dt <= FALSE_M and dr <= FALSE_DEG
            if ok:  # the information's calibration: chi2 of the true error, 6 dof
                e = edge_error(m.match_from_query, gt[m.match_frame], gt[m.query_frame])
                self.chi2.append(float(e @ m.information @ e))
            self.verified_true += ok
            self.verified_false += not ok
            now.append((m, ok))
            for p, p_ok in self._prev:
                if p.query_id == k - 1 and abs(p.match_id - m.match_id) <= self.config.match_gap:
                    self.cycles["true" if ok and p_ok else "false"].append(
                        pr._cycle_error(p, m, kf))
        self._prev = now
        for r in d.rejected:
            top = self.rejected_max.setdefault(r["test"], [0, 0])
            top[0] = max(top[0], r["matches"])
            top[1] = max(top[1], r["inliers"])
        if d.accepted is not None:
            m = d.accepted
            dt, dr = pose_error(m.match_from_query, invert(gt[m.match_frame]) @ gt[m.query_frame])
            self.accepted.append({
                "query_frame": m.query_frame, "match_frame": m.match_frame,
                "inliers": m.inliers, "chain": m.chain,
                "gt_apart_m": round(gt_offset(gt, m.query_frame, m.match_frame)[0], 2),
                "error_m": round(dt, 3), "error_deg": round(dr, 3),
                "false": bool(dt > FALSE_M or dr > FALSE_DEG)})

    def report(self) -> dict:
        pr, acc = self.pr, self.accepted
        out = {
            "config": {f.name: getattr(self.config, f.name) for f in fields(self.config)},
            "queries": pr.stats["queries"], "candidates": pr.stats["candidates"],
            "verified": pr.stats["verified"], "verified_true": self.verified_true,
            "verified_false": self.verified_false, "rejected": pr.stats["rejected"],
            "rejected_max_matches_inliers": self.rejected_max,
            "accepted": len(acc), "accepted_false": sum(a["false"] for a in acc),
            "first_accepted": acc[0] if acc else None,
            "accepted_error_m_max": max((a["error_m"] for a in acc), default=None),
            "ms": {k: round(v, 2) for k, v in pr.mean_ms().items()},
            "cpu_ms": {k: round(v, 2) for k, v in pr.mean_ms(cpu=True).items()},
            "accepted_loops": acc,
            "snapshot_kib_per_keyframe": round(sum(a.nbytes for a in pr.snapshot().values())
                                               / 1024 / max(len(pr.keyframes), 1), 1),
        }
        if self.chi2:
            c = np.array(self.chi2)
            # a 6-dof chi2 has median 5.35 and 95th percentile 12.6 when the information
            # is right; sigma_px scales it as 1 / sigma^2
            out["chi2_true_p50_p95"] = np.percentile(c, [50, 95]).round(2).tolist()
            out["sigma_px_for_median"] = round(self.config.information_sigma_px * float(
                np.sqrt(np.median(c) / 5.35)), 2)
        for name, v in self.cycles.items():
            a = np.array(v).reshape(-1, 2)
            out[f"cycle_{name}"] = ({"n": len(a), "m_p50_p95_max": np.percentile(
                a[:, 0], [50, 95, 100]).round(3).tolist(), "deg_p50_p95_max": np.percentile(
                a[:, 1], [50, 95, 100]).round(3).tolist()} if len(a) else {"n": 0})
        return out


def cmd_run(args) -> dict:
    drive = Drive(args.source, args.depth)
    variants = [Variant("default", parse_sets(args.set), drive)]
    for spec in args.variant:
        name, _, sets = spec.partition(":")
        variants.append(Variant(name, parse_sets(args.set + [s for s in sets.split(",") if s]),
                                drive))
    odom = drifted(drive.gt, args.scale, args.yaw)
    kfs = keyframes(odom, args.kf_m, args.kf_deg)
    t_start = time.perf_counter()
    for k, i in enumerate(kfs):
        gray, depth = drive.frame(i)
        for v in variants:
            v.feed(k, i, gray, depth, odom[i])
    wall = time.perf_counter() - t_start
    end_gap = float(np.linalg.norm(odom[-1][:3, 3] - drive.gt[-1][:3, 3]))
    path = float(np.linalg.norm(np.diff(drive.gt[:, :3, 3], axis=0), axis=1).sum())
    return {
        "source": args.source, "depth": args.depth, "frames": len(drive),
        "size": f"{drive.calib.height}x{drive.calib.width}", "path_m": round(path, 1),
        "drift": {"scale": args.scale, "yaw_deg_per_m": args.yaw,
                  "odometry_end_error_m": round(end_gap, 2)},
        "keyframes": len(kfs), "kf_m": args.kf_m, "kf_deg": args.kf_deg,
        "wall_s": round(wall, 1),
        "variants": {v.name: v.report() for v in variants},
    }


# ------------------------------------------------------------------ retrieval study


def cmd_retrieval(args) -> dict:
    import cv2
    from tsmap.pose.loop.places import PlaceRecognizer
    from tsmap.pose.loop.words import Vocabulary

    drive = Drive(args.source, args.depth)
    config = parse_sets(args.set)
    odom = drifted(drive.gt, args.scale, args.yaw)
    kfs = keyframes(odom, args.kf_m, args.kf_deg)
    pr = PlaceRecognizer(config, drive.calib.K, drive.calib.baseline_m)
    described = []
    for k, i in enumerate(kfs):
        gray, depth = drive.frame(i)
        kf = pr.describe(k, i, gray, depth, odom[i])
        kf.path_m = pr._path_to(kf)  # what detect sets: eligibility reads it
        pr._add(kf)  # index only
        described.append(kf)
    n = len(described)
    gt = drive.gt[kfs]
    pos = gt[:, :3, 3]
    fwd = gt[:, :3, 2]

    def near(q: int, ids: np.ndarray, max_m: float, max_deg: float) -> np.ndarray:
        d = np.linalg.norm(pos[ids] - pos[q], axis=1)
        ang = np.degrees(np.arccos(np.clip(fwd[ids] @ fwd[q], -1, 1)))
        return (d <= max_m) & (ang <= max_deg)

    eligible = [pr._eligible(kf) if kf.id > 0 else np.zeros(0, np.int64) for kf in described]
    # eligible() of a keyframe already added looks at itself as the newest: the same set
    # as at its query time because ids after it are excluded by the recent window
    queries = [q for q in range(n) if len(eligible[q]) and near(q, eligible[q], TRUE_M,
                                                                 TRUE_DEG).any()]
    ks = (1, 4, 10)
    results: dict = {}
    rank_fns: dict = {}

    def evaluate(name: str, rank_fn, timed_at=(400, 800), stride=1):
        hits = {k: 0 for k in ks}
        times: dict[int, list[float]] = {t: [] for t in timed_at}
        asked = queries[:: stride * args.query_stride]
        for q in asked:
            ids = eligible[q]
            t0, c0 = time.perf_counter(), time.process_time()
            order = rank_fn(q, ids)
            ms = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
            for t in timed_at:
                if abs(q - t) <= 20:
                    times[t].append(ms)
            good = near(q, order[: max(ks)], HIT_M, HIT_DEG)
            for k in ks:
                hits[k] += bool(good[:k].any())
        # timing at index sizes the queries did not reach: queries of every keyframe there
        for t in timed_at:
            if not times[t] and t + 20 < n:
                for q in range(t - 20, t + 21, 4 * stride):
                    t0, c0 = time.perf_counter(), time.process_time()
                    rank_fn(q, eligible[q])
                    times[t].append(((time.perf_counter() - t0) * 1e3,
                                     (time.process_time() - c0) * 1e3))
        results[name] = {f"recall@{k}": round(hits[k] / max(len(asked), 1), 3) for k in ks}
        results[name]["queries"] = len(asked)
        for t, v in times.items():
            a = np.array(v).reshape(-1, 2)
            results[name][f"ms@{t}"] = round(float(a[:, 0].mean()), 2) if len(a) else None
            results[name][f"cpu_ms@{t}"] = round(float(a[:, 1].mean()), 2) if len(a) else None
        print(name, results[name], flush=True)

    # bag of words, several vocabulary sizes (trained on the first keyframes)
    first = [k.descriptors for k in described[: config.vocabulary_keyframes]]
    for words in (256, 1024, 4096):
        t0 = time.perf_counter()
        voc = Vocabulary.train(first, words, config.vocabulary_iterations, config.seed)
        train_ms = (time.perf_counter() - t0) * 1e3
        word_ids = [voc.quantize(k.descriptors) for k in described]
        t0 = time.perf_counter()
        for k in described[:50]:
            voc.quantize(k.descriptors)
        quant_ms = (time.perf_counter() - t0) * 1e3 / 50
        rows = [voc.vector(w) for w in word_ids]
        from scipy import sparse

        indptr = np.concatenate([[0], np.cumsum([len(r[0]) for r in rows])])
        M = sparse.csr_matrix((np.concatenate([r[1] for r in rows]),
                               np.concatenate([r[0] for r in rows]), indptr),
                              shape=(n, len(voc.words)))

        def bow_rank(q, ids, M=M, rows=rows, voc=voc):
            voc.quantize(described[q].descriptors)  # the query's quantisation is part of it
            qi, qw = rows[q]
            v = sparse.csr_matrix((qw, qi, [0, len(qi)]), shape=(1, M.shape[1]))
            s = np.asarray((M[ids] @ v.T).todense()).ravel()
            return ids[np.argsort(-s, kind="stable")]

        evaluate(f"bow{words}", bow_rank)
        rank_fns[f"bow{words}"] = bow_rank
        results[f"bow{words}"].update({"train_ms": round(train_ms, 1),
                                       "quantize_ms": round(quant_ms, 2)})

    bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def good_matches(a: np.ndarray, b: np.ndarray) -> int:
        if len(a) < 2 or len(b) < 2:
            return 0
        return sum(1 for p in bf.knnMatch(a, b, k=2)
                   if len(p) == 2 and p[0].distance < config.ratio * p[1].distance)

    def brute_rank(q, ids):
        s = np.array([good_matches(described[q].descriptors, described[i].descriptors)
                      for i in ids])
        return ids[np.argsort(-s, kind="stable")]

    # LSH: one FLANN index over all descriptors of keyframes up to the last rebuild
    lsh = {"upto": -1, "index": None, "owner": None, "build_ms": []}

    def lsh_rank(q, ids):
        last = int(ids.max())
        if lsh["upto"] < last:
            upto = min(last + 25, n - 1)
            data = np.concatenate([described[i].descriptors for i in range(upto + 1)])
            owner = np.concatenate([np.full(len(described[i].descriptors), i)
                                    for i in range(upto + 1)])
            t0 = time.perf_counter()
            index = cv2.flann_Index(data, {"algorithm": 6, "table_number": 6, "key_size": 12,
                                           "multi_probe_level": 1})
            lsh["build_ms"].append((time.perf_counter() - t0) * 1e3)
            lsh.update(upto=upto, index=index, owner=owner)
        idx, dist = lsh["index"].knnSearch(described[q].descriptors, 2, params={})
        owner = lsh["owner"]
        ok = dist[:, 0] < config.ratio * np.maximum(dist[:, 1], 1)
        votes = np.bincount(owner[idx[ok, 0]], minlength=n).astype(float)
        s = votes[ids]
        return ids[np.argsort(-s, kind="stable")]

    if args.no_lsh:
        lsh_rank = None
    else:
        evaluate("lsh", lsh_rank)
    if lsh_rank is not None:
        rank_fns["lsh"] = lsh_rank
        results["lsh"]["build_ms_mean"] = round(float(np.mean(lsh["build_ms"])), 1)
    if not args.no_brute:
        evaluate("brute", brute_rank, stride=args.brute_stride)
        # the other indexes on the same queries as brute force
        for name, fn in list(rank_fns.items()):
            evaluate(f"{name}/brute-queries", fn, timed_at=(), stride=args.brute_stride)
    return {"source": args.source, "keyframes": n, "kf_m": args.kf_m, "kf_deg": args.kf_deg,
            "queries_with_revisit": len(queries), "results": results}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("command", choices=("run", "retrieval"))
    ap.add_argument("source")
    ap.add_argument("--depth", choices=("gt", "sgbm"), default="gt")
    ap.add_argument("--scale", type=float, default=0.01)
    ap.add_argument("--yaw", type=float, default=0.005)
    ap.add_argument("--kf-m", type=float, default=1.5)
    ap.add_argument("--kf-deg", type=float, default=10.0)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME:key=value,key=value: another recognizer on the same keyframes "
                    "(the --set values, then these)")
    ap.add_argument("--no-brute", action="store_true")
    ap.add_argument("--no-lsh", action="store_true",
                    help="leave out LSH (1.8 s a query at 400 keyframes of the block)")
    ap.add_argument("--query-stride", type=int, default=1,
                    help="retrieval: every N-th query with a true revisit")
    ap.add_argument("--brute-stride", type=int, default=8,
                    help="brute force on every N-th of those only (16 ms a keyframe pair)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    out = cmd_run(args) if args.command == "run" else cmd_retrieval(args)
    text = json.dumps(out, indent=1, default=float)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    if "variants" in out:
        for name, v in out["variants"].items():
            brief = {k: x for k, x in v.items() if k not in ("accepted_loops", "config")}
            print(name, json.dumps(brief, default=float))
    print(json.dumps({k: v for k, v in out.items() if k != "variants"}, default=float))


if __name__ == "__main__":
    main()
