"""Trajectory accuracy: ATE after Umeyama alignment, RPE, endpoint drift, KITTI segment errors.

All inputs are N x 4 x 4 world_from_cam; ``est[i]`` and ``gt[i]`` belong to the same frame.
Definitions (they match evo's APE/RPE on the translation part and the KITTI odometry devkit):

- ATE: camera centres of ``est`` aligned to ``gt`` by the least-squares rigid (SE(3)) or
  similarity (Sim(3)) transform (Umeyama 1991); statistics of ||p_gt - (s R p_est + t)||.
- RPE over a frame gap d: E_i = inv(inv(gt_i) gt_{i+d}) @ (inv(est_i) est_{i+d}); translation
  error ||trans(E_i)|| in m and rotation error angle(E_i) in degrees. Over a distance L: the
  pair (i, j) with j the first frame whose ground-truth path length from i reaches L.
- Endpoint drift: both trajectories re-anchored to their first used frame (no alignment:
  drift is what a run without ground truth accumulates), ||p_est_last - p_gt_last|| as a
  percentage of the ground-truth path length.
- KITTI: for segment lengths 100, 200, ..., 800 m, every 10th first frame, the relative pose
  error over the segment divided by its length: translation in %, rotation in deg per 100 m.
"""

from __future__ import annotations

import math

import numpy as np
from tsmap.core.geometry import invert

KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = False
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum ||dst_i - (s R src_i + t)||^2 over N x 3 point sets.

    ``with_scale=False`` fixes s = 1 (rigid). Needs at least 3 non-collinear points for a
    unique rotation; with fewer the result is still a valid rigid transform.
    """
    X = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    Y = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(X) != len(Y) or len(X) == 0:
        raise ValueError(f"need matching non-empty point sets, got {len(X)} and {len(Y)}")
    mx, my = X.mean(axis=0), Y.mean(axis=0)
    Xc, Yc = X - mx, Y - my
    cov = Yc.T @ Xc / len(X)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    if with_scale:
        var_x = float((Xc ** 2).sum() / len(X))
        s = float(np.trace(np.diag(D) @ S) / var_x) if var_x > 0 else 1.0
    else:
        s = 1.0
    t = my - s * R @ mx
    return R, t, s


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"rmse": None, "mean": None, "median": None, "max": None, "count": 0}
    return {
        "rmse": float(np.sqrt(np.mean(v ** 2))),
        "mean": float(np.mean(v)),
        "median": float(np.median(v)),
        "max": float(np.max(v)),
        "count": int(v.size),
    }


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of a batch of ...x3x3 rotations."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def ate(est: np.ndarray, gt: np.ndarray, with_scale: bool = False) -> dict:
    """ATE statistics (m) of the camera centres after Umeyama alignment, plus the transform."""
    pe, pg = est[:, :3, 3], gt[:, :3, 3]
    R, t, s = umeyama_alignment(pe, pg, with_scale=with_scale)
    err = np.linalg.norm(pg - (s * pe @ R.T + t), axis=1)
    out = _stats(err)
    out["scale"] = float(s)
    out["rotation_deg"] = float(_angle_deg(R))
    out["translation_m"] = [float(x) for x in t]
    return out


def _relative_errors(est: np.ndarray, gt: np.ndarray, i: np.ndarray, j: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) errors of the relative motions i -> j."""
    rel_gt = invert(gt[i]) @ gt[j]
    rel_est = invert(est[i]) @ est[j]
    E = invert(rel_gt) @ rel_est
    return np.linalg.norm(E[:, :3, 3], axis=1), _angle_deg(E[:, :3, :3])


def rpe(est: np.ndarray, gt: np.ndarray, delta: int = 1, valid: np.ndarray | None = None) -> dict:
    """RPE over a gap of ``delta`` frames: translation (m) and rotation (deg) statistics."""
    n = len(est)
    i = np.arange(max(n - delta, 0))
    j = i + delta
    if valid is not None:
        keep = valid[i] & valid[j]
        i, j = i[keep], j[keep]
    t_err, r_err = _relative_errors(est, gt, i, j)
    return {"delta_frames": int(delta), "translation_m": _stats(t_err),
            "rotation_deg": _stats(r_err)}


def _cumulative_distance(gt: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _pairs_at_distance(dist: np.ndarray, length: float, step: int = 1
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(i, j): i every ``step`` frames, j the first frame with dist[j] - dist[i] >= length."""
    i = np.arange(0, len(dist), step)
    j = np.searchsorted(dist, dist[i] + length, side="left")
    keep = j < len(dist)
    return i[keep], j[keep]


def rpe_distance(est: np.ndarray, gt: np.ndarray, length_m: float,
                 valid: np.ndarray | None = None) -> dict | None:
    """RPE over segments of ``length_m`` metres of ground-truth path (None if too short)."""
    i, j = _pairs_at_distance(_cumulative_distance(gt), length_m)
    if valid is not None:
        keep = valid[i] & valid[j]
        i, j = i[keep], j[keep]
    if len(i) == 0:
        return None
    t_err, r_err = _relative_errors(est, gt, i, j)
    return {"length_m": float(length_m), "pairs": int(len(i)),
            "translation_m": _stats(t_err), "translation_pct": _stats(100.0 * t_err / length_m),
            "rotation_deg": _stats(r_err)}


def endpoint_drift(est: np.ndarray, gt: np.ndarray) -> dict:
    """Drift of the last pose with both trajectories anchored at their first pose."""
    e = invert(est[0]) @ est
    g = invert(gt[0]) @ gt
    length = float(_cumulative_distance(g)[-1])
    err_m = float(np.linalg.norm(e[-1, :3, 3] - g[-1, :3, 3]))
    rot = float(_angle_deg((invert(g[-1]) @ e[-1])[:3, :3]))
    return {
        "endpoint_m": err_m,
        "path_length_m": length,
        "percent": float(100.0 * err_m / length) if length > 0 else None,
        "rotation_deg": rot,
        "estimated_path_length_m": float(_cumulative_distance(e)[-1]),
    }


def kitti_segment_errors(est: np.ndarray, gt: np.ndarray,
                         lengths=KITTI_LENGTHS_M, step: int = KITTI_STEP_FRAMES) -> dict:
    """The KITTI odometry devkit errors; ``None`` values with a reason when too short."""
    dist = _cumulative_distance(gt)
    t_all, r_all, per_length = [], [], {}
    for length in lengths:
        i, j = _pairs_at_distance(dist, length, step)
        if len(i) == 0:
            continue
        t_err, r_err = _relative_errors(est, gt, i, j)
        t_all.append(t_err / length)
        r_all.append(r_err / length)
        per_length[f"{int(length)}m"] = {
            "segments": int(len(i)),
            "translation_pct": float(100.0 * np.mean(t_err / length)),
            "rotation_deg_per_100m": float(100.0 * np.mean(r_err / length)),
        }
    if not t_all:
        return {"translation_pct": None, "rotation_deg_per_100m": None, "segments": 0,
                "per_length": {},
                "reason": f"path of {dist[-1]:.1f} m is shorter than the shortest KITTI "
                          f"segment ({lengths[0]:.0f} m)"}
    t = np.concatenate(t_all)
    r = np.concatenate(r_all)
    return {"translation_pct": float(100.0 * t.mean()),
            "rotation_deg_per_100m": float(100.0 * r.mean()),
            "segments": int(len(t)), "per_length": per_length, "reason": None}


def _finite_or_none(obj):
    """Replace NaN/inf with None so the result is valid JSON."""
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def trajectory_metrics(est, gt, valid=None, *, rpe_distances_m=(5.0, 10.0, 20.0, 50.0, 100.0),
                       sim3: bool = True) -> dict:
    """Every metric of ``est`` against ``gt`` (N x 4 x 4 each) as a JSON-serialisable dict.

    ``valid`` (N bools) drops frames whose estimate the source marked invalid: ATE uses the
    valid frames, RPE the pairs with both ends valid, drift and KITTI the valid sub-sequence.
    Distance-based RPE entries for distances longer than the path are omitted.
    """
    E = np.asarray(est, dtype=np.float64)
    G = np.asarray(gt, dtype=np.float64)
    if E.shape != G.shape or E.ndim != 3 or E.shape[1:] != (4, 4):
        raise ValueError(f"est and gt must both be N x 4 x 4, got {E.shape} and {G.shape}")
    n = len(E)
    ok = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(n)
    idx = np.nonzero(ok)[0]
    out: dict = {"frames": int(n), "valid_frames": int(len(idx))}
    if len(idx) < 2:
        out["reason"] = "fewer than two valid poses"
        return out
    Ev, Gv = E[idx], G[idx]
    out["path_length_m"] = float(_cumulative_distance(Gv)[-1])
    out["ate"] = ate(Ev, Gv, with_scale=False)
    if sim3:
        out["ate_sim3"] = ate(Ev, Gv, with_scale=True)
    out["rpe"] = rpe(E, G, 1, valid=ok)
    by_dist = {}
    for d in rpe_distances_m:
        r = rpe_distance(Ev, Gv, d)
        if r is not None:
            by_dist[f"{d:g}m"] = r
    out["rpe_distance"] = by_dist
    out["drift"] = endpoint_drift(Ev, Gv)
    out["kitti"] = kitti_segment_errors(Ev, Gv)
    return _finite_or_none(out)
