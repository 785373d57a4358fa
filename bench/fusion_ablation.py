"""Each fusion choice's effect on the map: KITTI 0009 against its LiDAR, synthetic streets
against their exact surfaces.

Usage: python bench/fusion_ablation.py [--drive DRIVE] [--seeds 21,0,7] [--only NAME,...]
                                        [--cache DIR] [--json OUT]

Depth is computed once per frame with tsmap's SGBM and cached (with and without its left
border filled);
KITTI poses come from StereoVO on the drive, the synthetic ones are exact (the fusion is
judged alone; moving objects are masked as the pipeline masks them). Each row fuses the
same depth with one setting changed and prints, for KITTI, precision / recall / F-score at
0.2 m and the median error against the Velodyne (tsmap's map_lidar definitions,
docs/accuracy-and-speed.md),
and for each synthetic street the mesh accuracy (mean distance to the true surface) and
completeness (true visible surface within 2 voxels), tsmap eval's map metrics.

Rows, each adding one step to the one before it up to the default:
  uniform            every observation weighs 1, SGBM's left 192 columns empty (old default)
  stereo             1/sigma_z^2 weights, extraction threshold 0.02 (the old stereo option)
  stereo_t0075       the same, threshold 0.0075
  conf               + SGBM's spread confidence
  conf_floaters      + floaters under 50 triangles dropped
  fill_left          + the left border matched, its confidence times (x / 192)^2
  vo_offset          + the pair's disparity offset added to every disparity, StereoVO's running
                     estimate at each frame (depth.disparity_offset_px null)
  vo_offset_delay10  + each frame fused with the estimate of 10 frames later (the last ones
                     with the final one; pipeline.fuse_delay_frames)
  texture            + SGBM's texture term, t / (t + 1) with t the mean squared horizontal
                     gradient in 7 x 7 (sgbm.confidence_texture_grey 1): the default, except
                     that tsmap run also fuses what waits at each checkpoint
and variants of the default:
  default_dmax20/15  depth_max 20 / 15 m (a depth range tied to the disparity's precision)
  mv_agree           pixels kept only where one of the 2 previous frames agrees within 1 px
                     (multi-view consistency)
  mv_freespace       pixels dropped where one of the 2 previous frames sees past them by
                     more than 1 px (a free-space violation)
  default_texture05/15/2/4/8  the texture term's scale 0.5 / 1.5 / 2 / 4 / 8 grey levels per px
  default_blank1/2   no texture term; instead pixels whose horizontal gradient is under 1 / 2
                     grey levels per px (rms over 7 x 7) dropped
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


# ------------------------------------------------------------------------------- depth


def depth_cache(name: str, frames, cache: Path, fill_left: bool):
    """Per frame (disparity 0 = invalid, confidence without the texture term, which the rows
    apply) from tsmap's SGBM, computed once."""
    from tsmap.depth.sgbm import SgbmConfig, SgbmEstimator

    f = cache / f"{name}_{'fill' if fill_left else 'plain'}_v2.npz"
    if f.is_file():
        with np.load(f) as z:
            return ([z[f"d{i}"] for i in range(len(frames))],
                    [z[f"c{i}"] for i in range(len(frames))])
    est = SgbmEstimator(SgbmConfig(fill_left_border=fill_left, confidence_texture_grey=None))
    disps, confs = [], []
    for fr in frames:
        out = est(fr)
        disps.append(np.where(out.valid, out.disparity, 0.0).astype(np.float32))
        confs.append(out.confidence)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(f, **{f"d{i}": d for i, d in enumerate(disps)},
             **{f"c{i}": c for i, c in enumerate(confs)})
    return disps, confs


# ------------------------------------------------------------------- multi-view checks


def _project_into(d_t, T_t, d_n, T_n, calib):
    """For each valid pixel of d_t: its expected disparity in frame n and n's disparity at
    the pixel it lands on (0 when it leaves the image or n has none there)."""
    from tsmap.core.geometry import invert

    H, W = d_t.shape
    v, u = np.nonzero(d_t > 0)
    z = calib.fx_baseline / d_t[v, u]
    X = np.stack([(u - calib.cx) * z / calib.fx, (v - calib.cy) * z / calib.fy, z], 1)
    M = invert(T_n) @ T_t
    Y = X @ M[:3, :3].T + M[:3, 3]
    zn = Y[:, 2]
    ok = zn > 0.1
    zs = np.where(ok, zn, 1.0)
    un = np.rint(calib.fx * Y[:, 0] / zs + calib.cx).astype(np.int64)
    vn = np.rint(calib.fy * Y[:, 1] / zs + calib.cy).astype(np.int64)
    ok &= (un >= 0) & (un < W) & (vn >= 0) & (vn < H)
    seen = np.zeros(len(z), np.float32)
    seen[ok] = d_n[vn[ok], un[ok]]
    return (v, u), calib.fx_baseline / zs, seen


def multiview_filter(disps, poses, calib, rule: str, tol: float = 1.0):
    """``agree``: keep a pixel when one of the two previous frames sees it within ``tol`` px;
    ``freespace``: drop it when one of them sees past it by more than ``tol`` px."""
    out = [disps[0]]
    for t in range(1, len(disps)):
        v, u = np.nonzero(disps[t] > 0)
        agree = np.zeros(len(v), np.int32)
        violate = np.zeros(len(v), np.int32)
        for n in (t - 1, t - 2):
            if n < 0:
                continue
            _, expected, seen = _project_into(disps[t], poses[t], disps[n], poses[n], calib)
            has = seen > 0
            agree += has & (np.abs(expected - seen) <= tol)
            violate += has & (seen < expected - tol)
        keep = agree >= 1 if rule == "agree" else violate == 0
        d = np.zeros_like(disps[t])
        d[v[keep], u[keep]] = disps[t][v[keep], u[keep]]
        out.append(d)
    return out


# --------------------------------------------------------------------------------- rows


ROWS = {
    "uniform": dict(tsdf={"weighting": "uniform", "min_component_triangles": 0}, conf=False,
                    fill_left=False),
    "stereo": dict(tsdf={"stereo_min_weight": 0.02, "min_component_triangles": 0}, conf=False,
                   fill_left=False),
    "stereo_t0075": dict(tsdf={"min_component_triangles": 0}, conf=False, fill_left=False),
    "conf": dict(tsdf={"min_component_triangles": 0}, conf=True, fill_left=False),
    "conf_floaters": dict(tsdf={}, conf=True, fill_left=False),
    "fill_left": dict(tsdf={}, conf=True, fill_left=True),
    "vo_offset": dict(tsdf={}, conf=True, fill_left=True, offset=True),
    "vo_offset_delay10": dict(tsdf={}, conf=True, fill_left=True, offset=True, delay=10),
}
ROWS["texture"] = {**ROWS["vo_offset_delay10"], "texture": 1.0}
_DEFAULT = ROWS["texture"]
ROWS.update({
    "default_dmax20": {**_DEFAULT, "tsdf": {"depth_max": 20.0}},
    "default_dmax15": {**_DEFAULT, "tsdf": {"depth_max": 15.0}},
    "mv_agree": {**_DEFAULT, "filter": "agree"},
    "mv_freespace": {**_DEFAULT, "filter": "freespace"},
    "default_texture05": {**_DEFAULT, "texture": 0.5},
    "default_texture2": {**_DEFAULT, "texture": 2.0},
    "default_texture15": {**_DEFAULT, "texture": 1.5},
    "default_texture4": {**_DEFAULT, "texture": 4.0},
    "default_texture8": {**_DEFAULT, "texture": 8.0},
    "default_blank1": {**_DEFAULT, "texture": None, "blank": 1.0},
    "default_blank2": {**_DEFAULT, "texture": None, "blank": 2.0},
})


def fuse(depth, frames, poses, calib, row, masks=None):
    """(mesh, cloud, ms per frame) of one row."""
    from tsmap.core.geometry import disparity_to_depth
    from tsmap.fusion.cleanup import remove_floaters
    from tsmap.fusion.tsdf import TsdfConfig, TsdfMap

    disps, confs = depth
    cfg = TsdfConfig(**row["tsdf"])
    tsdf = TsdfMap(cfg)
    t0 = time.perf_counter()
    for i, (d, fr, T) in enumerate(zip(disps, frames, poses, strict=True)):
        z = np.where(d > 0, disparity_to_depth(d, calib.fx, calib.baseline_m), 0.0)
        z = z.astype(np.float32)
        if masks is not None and masks[i] is not None:
            z[masks[i]] = 0.0
        tsdf.integrate(z, fr.left, calib, T, weight=confs[i] if row["conf"] else None)
    ms = 1e3 * (time.perf_counter() - t0) / len(disps)
    mesh, cloud, _ = remove_floaters(tsdf.extract_mesh(), tsdf.extract_point_cloud(),
                                     cfg.min_component_triangles, cfg.voxel_size)
    return mesh, cloud, ms


def vo_offsets(frames) -> tuple[list, list]:
    """StereoVO's poses and its running disparity-offset estimate after each frame."""
    from tsmap.pose.stereo_vo import StereoVO

    vo = StereoVO()
    poses, offsets = [], []
    for f in frames:
        poses.append(vo.update(f, None).world_from_cam)
        offsets.append(vo.disparity_offset_px)
    return poses, offsets


def depth_for(row, name, frames, poses, calib, cache, offsets=None):
    disps, confs = depth_cache(name, frames, cache, row["fill_left"])
    if row.get("offset"):
        if row.get("delay"):
            n = len(offsets)
            offsets = [offsets[min(i + row["delay"], n - 1)] for i in range(n)]
        shifted = [np.where(d > 0, d + np.float32(o), 0.0) for d, o in zip(disps, offsets,
                                                                           strict=True)]
        disps = [np.where(d > 1e-3, d, 0.0).astype(np.float32) for d in shifted]
        confs = [np.where(d > 0, c, 0.0).astype(np.float32) for d, c in zip(disps, confs,
                                                                          strict=True)]
    if row.get("filter"):
        disps = multiview_filter(disps, poses, calib, row["filter"])
    if row.get("texture"):
        from tsmap.depth.sgbm import texture_confidence

        confs = [c * texture_confidence(f.left, row["texture"]) for c, f in zip(confs, frames,
                                                                                 strict=True)]
    if row.get("blank"):
        from tsmap.depth.sgbm import texture_confidence

        # texture_confidence(image, 1) = t / (t + 1): below b^2 / (b^2 + 1) where rms < b.
        b2 = row["blank"] ** 2
        confs = [np.where(texture_confidence(f.left, 1.0) < b2 / (b2 + 1), 0.0, c)
                 .astype(np.float32) for c, f in zip(confs, frames, strict=True)]
    return disps, confs


def kitti_rows(drive: Path, names, cache: Path) -> dict:
    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.app.lidar import build_lidar_reference, score_map
    seq = KittiRawSequence(drive)
    frames = [seq[i] for i in range(len(seq))]
    poses, offsets = vo_offsets(frames)
    ref = build_lidar_reference(seq, list(range(len(seq))), np.stack(poses))
    out = {}
    for name in names:
        row = ROWS[name]
        d = depth_for(row, "kitti", frames, poses, seq.calib, cache, offsets)
        _, cloud, ms = fuse(d, frames, poses, seq.calib, row)
        m = score_map(cloud.points.astype(np.float64), ref, seq.calib).metrics
        at = m["at"]["0.2"]
        out[name] = {"precision": at["precision"], "recall": at["recall"], "fscore": at["fscore"],
                     "median_m": m["error_median_m"], "fusion_ms": ms}
        print(f"kitti {name:16s} P {100 * at['precision']:5.1f}  R {100 * at['recall']:5.1f}  "
              f"F {100 * at['fscore']:5.1f}  median {m['error_median_m']:.3f} m  "
              f"({ms:.0f} ms/frame)", flush=True)
    return out


def synthetic_rows(seed: int, names, cache: Path, n_frames: int = 40) -> dict:
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic
    from tsmap.fusion.evaluate import map_accuracy

    seq = make_synthetic(SyntheticConfig(scene="street", frames=n_frames, seed=seed))
    frames = [seq[i] for i in range(len(seq))]
    poses = [f.gt_world_from_cam for f in frames]
    masks = [f.gt_dynamic for f in frames]
    _, offsets = vo_offsets(frames)  # fusion uses the exact poses, the offset is VO's
    out = {}
    samples = {}
    for name in names:
        row = ROWS[name]
        d = depth_for(row, f"street{seed}", frames, poses, seq.calib, cache, offsets)
        mesh, _, ms = fuse(d, frames, poses, seq.calib, row, masks)
        dmax = row["tsdf"].get("depth_max", 30.0)
        if dmax not in samples:
            # Completeness over the surface seen within 30 m whatever the row's depth range,
            # so a shorter range pays for what it leaves out.
            samples[dmax] = seq.visible_surface_samples(stride=4, max_depth=30.0)
        r = map_accuracy(mesh.vertices, seq.scene.surface_distance, samples[dmax], 0.1,
                         mesh_triangles=mesh.triangles)
        out[name] = {"accuracy_m": r["accuracy_mean_m"], "completeness": r["completeness"],
                     "fusion_ms": ms}
        print(f"street {seed:3d} {name:16s} accuracy {r['accuracy_mean_m']:.3f} m  "
              f"completeness {100 * r['completeness']:5.1f} %  ({ms:.0f} ms/frame)", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--seeds", default="21,0,7")
    ap.add_argument("--only", default=None, help="comma-separated row names")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/tsmap_fusion_ablation"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    names = list(ROWS) if args.only is None else args.only.split(",")
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; expected some of {', '.join(ROWS)}")
    result = {"kitti": kitti_rows(args.drive, names, args.cache) if args.drive.is_dir() else {}}
    for s in (int(x) for x in args.seeds.split(",") if x):
        result[f"street{s}"] = synthetic_rows(s, names, args.cache)
    heads = [k for k in result if k.startswith("street")]
    print("\n| row | KITTI P / R / F at 0.2 m (%) | median m | "
          + " | ".join(f"{h} accuracy m / completeness %" for h in heads) + " |")
    print("|---|---|---|" + "---|" * len(heads))
    for n in names:
        k = result["kitti"].get(n)
        cells = ([f"{100 * k['precision']:.1f} / {100 * k['recall']:.1f} / "
                  f"{100 * k['fscore']:.1f}", f"{k['median_m']:.3f}"] if k else ["-", "-"])
        for h in heads:
            r = result[h][n]
            cells.append(f"{r['accuracy_m']:.3f} / {100 * r['completeness']:.1f}")
        print(f"| {n} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
