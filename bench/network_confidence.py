"""What each term of the network's per-pixel confidence does to its map on KITTI 0009.

Usage: python bench/network_confidence.py [--drive DRIVE] [--weights W] [--only NAME,...]
                                          [--cache DIR] [--json OUT]

The bundled TemporalStereo runs once over the drive in temporal mode with StereoVO's poses
(as ``tsmap run --depth temporalstereo`` does), and once more per frame on the mirrored,
swapped pair (the right view's disparity, at half and at full network size); all are
cached. Each row then fuses the same disparities, shifted by VO's running estimate of the
pair's disparity offset, with the default fusion and a different per-pixel confidence, and
prints precision / recall / F-score at 0.2 m and the median error against the Velodyne
(tsmap's map_lidar definitions, docs/accuracy-and-speed.md):

  top2            the final stage's top-2 split alone (the previous default)
  spread          x the 5 x 5 neighbourhood spread term, 0.5 px
  lr_hard         x the spread, pixels whose left-right disagreement exceeds 1 px dropped
  lr_soft1 / lr_soft03
                  x the spread, x 1 / (1 + (e / s)^2) for e the left-right disagreement,
                  s = 1 / 0.3 px
  default         the same with s = 0.5 px: EstimatorConfig's defaults (the mirrored
                  pair at half the network size, lr_scale 0.5)
  default_fullsize  the same with the mirrored pair at the network's full size
  default_nospread  left-right term without the spread term
  default_border  the default x SGBM's left-border factor (x / 192)^2
  plane_spread    the default with the spread taken about the best local plane (0.2 px)
  default_t004    the default with the fusion's surface threshold at 0.004 (not 0.0075)
  hybrid          SGBM where it has a value, the network (default confidence) in its holes
  hybrid_fill03 / hybrid_fill01
                  the same with the network's fills at 0.3 / 0.1 of their confidence
  hybrid_gate01 / hybrid_gate03 / hybrid_gate05
                  the same with only the fills whose confidence reaches 0.1 / 0.3 / 0.5
  sgbm_only       SGBM alone through this harness (the baseline of the hybrid rows)
  default_t002    the default with the fusion's surface threshold at 0.002
  default_sqrt / default_sqrt_t004
                  the square root of the default confidence (threshold 0.0075 / 0.004)
  default_texture1 / default_texture2
                  the default x SGBM's texture term t / (t + s^2), t the mean squared
                  horizontal gradient in 7 x 7, s = 1 / 2 grey levels per px
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DRIVE = ROOT / ".." / "shared" / "data" / "kitti_raw" / "2011_09_26" / \
    "2011_09_26_drive_0009_sync"

ROWS = {
    "top2": dict(spread=None, lr=None),
    "spread": dict(spread=0.5, lr=None),
    "lr_hard": dict(spread=0.5, lr=("hard", 1.0)),
    "lr_soft1": dict(spread=0.5, lr=("soft", 1.0)),
    "lr_soft03": dict(spread=0.5, lr=("soft", 0.3)),
    "default": dict(spread=0.5, lr=("soft", 0.5)),
    "default_fullsize": dict(spread=0.5, lr=("soft", 0.5), full=True),
    "default_nospread": dict(spread=None, lr=("soft", 0.5)),
    "default_border": dict(spread=0.5, lr=("soft", 0.5), border=True),
    "plane_spread": dict(spread=None, plane=0.2, lr=("soft", 0.5)),
    "default_t004": dict(spread=0.5, lr=("soft", 0.5), tsdf={"stereo_min_weight": 0.004}),
    "hybrid": dict(spread=0.5, lr=("soft", 0.5), hybrid=True),
    "hybrid_fill03": dict(spread=0.5, lr=("soft", 0.5), hybrid=True, fill_scale=0.3),
    "hybrid_gate01": dict(spread=0.5, lr=("soft", 0.5), hybrid=True, fill_min=0.1),
    "hybrid_gate03": dict(spread=0.5, lr=("soft", 0.5), hybrid=True, fill_min=0.3),
    "hybrid_gate05": dict(spread=0.5, lr=("soft", 0.5), hybrid=True, fill_min=0.5),
    "hybrid_fill01": dict(spread=0.5, lr=("soft", 0.5), hybrid=True, fill_scale=0.1),
    "default_t002": dict(spread=0.5, lr=("soft", 0.5), tsdf={"stereo_min_weight": 0.002}),
    "default_sqrt": dict(spread=0.5, lr=("soft", 0.5), power=0.5),
    "default_sqrt_t004": dict(spread=0.5, lr=("soft", 0.5), power=0.5,
                              tsdf={"stereo_min_weight": 0.004}),
    "sgbm_only": dict(spread=0.5, lr=("soft", 0.5), hybrid=True, fill_min=2.0),
    "default_texture1": dict(spread=0.5, lr=("soft", 0.5), texture=1.0),
    "default_texture2": dict(spread=0.5, lr=("soft", 0.5), texture=2.0),
}


def network_depth(frames, poses, weights: str, cache: Path) -> list[tuple]:
    """Per frame (disparity, top-2 confidence, right-view disparity), computed once."""
    from tsmap.core import StereoFrame
    from tsmap.core.geometry import relative_pose
    from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator

    f = cache / "network_lr_v2.npz"
    if f.is_file():
        with np.load(f) as z:
            return [tuple(z[f"{k}{i}"] for k in "dcrf") for i in range(len(frames))]
    # The terms under study off: the disparity and the top-2 term as the pipeline gets them.
    est = TemporalStereoEstimator(EstimatorConfig(weights=weights, lr_check=False,
                                                  neighbourhood_spread_px=None))
    h, w = frames[0].shape
    size = est.network_size(h, w)
    # The right view's disparity at the estimator's left-right size and at full size.
    mirrors = (est.with_config(mode="single", network_size=est.lr_network_size(size)),
               est.with_config(mode="single"))
    out = []
    for i, fr in enumerate(frames):
        rel = None if i == 0 else relative_pose(poses[i], poses[i - 1])
        d = est(fr, rel)
        swapped = StereoFrame(index=fr.index, timestamp_s=fr.timestamp_s,
                              left=np.ascontiguousarray(fr.right[:, ::-1]),
                              right=np.ascontiguousarray(fr.left[:, ::-1]), calib=fr.calib)
        rights = [np.ascontiguousarray(m(swapped).disparity[:, ::-1], dtype=np.float32)
                  for m in mirrors]
        out.append((np.where(d.valid, d.disparity, 0.0).astype(np.float32), d.confidence,
                    *rights))
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(f, **{f"{k}{i}": a for i, t in enumerate(out) for k, a in zip("dcrf", t,
                                                                         strict=True)})
    return out


def plane_spread_confidence(d: np.ndarray, valid: np.ndarray, s: float,
                            window: int = 5) -> np.ndarray:
    """1 / (1 + r / s^2), r the variance of the disparity about its least-squares plane over
    the window (full windows; the network's output is dense)."""
    import cv2

    dd = np.where(valid, d, 0.0).astype(np.float32)
    k, h = (window, window), window // 2
    o = np.arange(-h, h + 1, dtype=np.float32)
    kx = np.tile(o, (window, 1))
    n = np.float32(window * window)
    border = cv2.BORDER_CONSTANT
    mean = cv2.boxFilter(dd, -1, k, normalize=False, borderType=border) / n
    sq = cv2.boxFilter(dd * dd, -1, k, normalize=False, borderType=border) / n
    sxx = np.float32((o * o).sum() * window)
    gx = cv2.filter2D(dd, -1, kx, borderType=border) / sxx
    gy = cv2.filter2D(dd, -1, np.ascontiguousarray(kx.T), borderType=border) / sxx
    r = np.maximum(sq - mean * mean - (sxx / n) * (gx * gx + gy * gy), 0.0)
    return np.where(valid, 1.0 / (1.0 + r / np.float32(s * s)), 0.0).astype(np.float32)


def row_depth(row: dict, net, sgbm, offsets, frames) -> tuple[list, list]:
    from tsmap.depth.estimator import lr_disagreement
    from tsmap.depth.sgbm import spread_confidence, texture_confidence

    disps, confs = [], []
    for i, (d, c, r_small, r_full) in enumerate(net):
        r = r_full if row.get("full") else r_small
        valid = d > 0
        c = c.copy()
        if row["spread"] is not None:
            c *= spread_confidence(d, valid, row["spread"])
        if row.get("plane") is not None:
            c *= plane_spread_confidence(d, valid, row["plane"])
        if row["lr"] is not None:
            kind, s = row["lr"]
            e = lr_disagreement(d, r)
            if kind == "hard":
                valid &= e <= s
            else:
                c *= 1.0 / (1.0 + (e / np.float32(s)) ** 2)
        if row.get("border"):
            x = np.arange(d.shape[1], dtype=np.float32)
            c *= (np.clip(x / 192.0, 0, 1) ** 2)[None, :]
        if row.get("texture") is not None:
            c *= texture_confidence(frames[i].left, row["texture"])
        if row.get("power") is not None:
            c = c ** np.float32(row["power"])
        if row.get("hybrid"):
            sd, sc = sgbm[0][i], sgbm[1][i]
            has = sd > 0
            c = c * np.float32(row.get("fill_scale", 1.0))
            valid &= has | (c >= row.get("fill_min", 0.0))
            d, c, valid = np.where(has, sd, d), np.where(has, sc, c), valid | has
        shifted = np.where(valid, d + np.float32(offsets[i]), 0.0)
        valid &= shifted > 1e-3
        disps.append(np.where(valid, shifted, 0.0).astype(np.float32))
        confs.append(np.where(valid, c, 0.0).astype(np.float32))
    return disps, confs


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import fusion_ablation as fa
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.app.lidar import build_lidar_reference, score_map

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drive", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--weights", default=str(ROOT / "depth" / "weights" / "default.pt"))
    ap.add_argument("--only", default=None, help="comma-separated row names")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/tsmap_network_confidence"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(ROWS)
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise SystemExit(f"--only: unknown rows {unknown}; expected some of {list(ROWS)}")

    seq = KittiRawSequence(args.drive)
    frames = [seq[i] for i in range(len(seq))]
    poses, offsets = fa.vo_offsets(frames)
    net = network_depth(frames, poses, args.weights, args.cache)
    sgbm = fa.depth_cache("kitti", frames, args.cache, fill_left=True) \
        if any(ROWS[n].get("hybrid") for n in names) else None
    ref = build_lidar_reference(seq, list(range(len(seq))), np.stack(poses))
    res = {}
    for name in names:
        depth = row_depth(ROWS[name], net, sgbm, offsets, frames)
        _, cloud, _ = fa.fuse(depth, frames, poses, seq.calib,
                              dict(tsdf=ROWS[name].get("tsdf", {}), conf=True))
        m = score_map(cloud.points.astype(np.float64), ref, seq.calib).metrics
        at = m["at"]["0.2"]
        res[name] = {"precision": at["precision"], "recall": at["recall"],
                     "fscore": at["fscore"], "median_m": m["error_median_m"]}
        print(f"{name:17s} P {100 * at['precision']:5.1f}  R {100 * at['recall']:5.1f}  "
              f"F {100 * at['fscore']:5.1f}  median {m['error_median_m']:.3f} m", flush=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
