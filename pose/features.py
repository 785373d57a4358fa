"""Image features for stereo VO: bucketed corner detection, KLT tracking, row-constrained stereo.

All functions work on single-channel uint8 images and float32 N x 2 pixel arrays. (OpenCV's
Python binding of calcOpticalFlowPyrLK does not accept prebuilt pyramids, so each call builds
its own.)
"""

from __future__ import annotations

import numpy as np


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB (or HxW grey) -> HxW uint8 grey, C-contiguous."""
    import cv2

    if rgb.ndim == 2:
        return np.ascontiguousarray(rgb, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def occupancy_mask(shape: tuple[int, int], points: np.ndarray, radius: int,
                   border: int) -> np.ndarray:
    """uint8 mask, 255 where a new corner may go: off the border, not near existing points.

    Occupancy is marked on a grid of ``radius``-px cells dilated by one cell, so a new corner
    keeps roughly ``radius``..``2 radius`` px from every existing one (vectorised, no loops).
    """
    import cv2

    h, w = shape
    r = max(int(radius), 1)
    gh, gw = (h + r - 1) // r, (w + r - 1) // r
    occ = np.zeros((gh, gw), np.uint8)
    if len(points):
        p = np.asarray(points)
        u = np.clip((p[:, 0] // r).astype(np.int64), 0, gw - 1)
        v = np.clip((p[:, 1] // r).astype(np.int64), 0, gh - 1)
        occ[v, u] = 1
        occ = cv2.dilate(occ, np.ones((3, 3), np.uint8))
    free = (occ == 0).astype(np.uint8) * 255
    mask = np.repeat(np.repeat(free, r, axis=0), r, axis=1)[:h, :w]
    mask = np.ascontiguousarray(mask)
    if border > 0:
        mask[:border] = 0
        mask[-border:] = 0
        mask[:, :border] = 0
        mask[:, -border:] = 0
    return mask


def detect_bucketed(gray: np.ndarray, existing: np.ndarray, cell: int, per_cell: int,
                    quality: float = 0.01, min_distance: int = 8, border: int = 12,
                    block_size: int = 3, half_resolution: bool = False) -> np.ndarray:
    """New Shi-Tomasi corners that fill a grid of ``cell``-px buckets up to ``per_cell`` each.

    Buckets spread the features over the whole image (near and far, left and right), which
    conditions PnP far better than the strongest corners clustered on a few textured objects.
    Cells already holding ``per_cell`` existing points get nothing new. With
    ``half_resolution`` the corner response is computed on the 2x-downsampled image (4x
    cheaper); KLT tracks the patch around a point, so it does not need the exact corner
    maximum. Returns M x 2 float32 full-resolution pixels.
    """
    import cv2

    h, w = gray.shape
    gw, gh = (w + cell - 1) // cell, (h + cell - 1) // cell
    max_corners = int(gw * gh * per_cell * 3)
    if half_resolution:
        small = cv2.pyrDown(gray)
        ex = (np.asarray(existing, np.float32).reshape(-1, 2) - 0.5) / 2.0
        mask = occupancy_mask(small.shape, ex, max(min_distance // 2, 1), max(border // 2, 1))
        corners = cv2.goodFeaturesToTrack(small, maxCorners=max_corners, qualityLevel=quality,
                                          minDistance=max(min_distance / 2.0, 1.0), mask=mask,
                                          blockSize=block_size)
        if corners is not None:
            corners = corners.reshape(-1, 2) * 2.0 + 0.5
    else:
        mask = occupancy_mask((h, w), existing, min_distance, border)
        corners = cv2.goodFeaturesToTrack(gray, maxCorners=max_corners, qualityLevel=quality,
                                          minDistance=min_distance, mask=mask,
                                          blockSize=block_size)
    if corners is None:
        return np.zeros((0, 2), np.float32)
    corners = corners.reshape(-1, 2)
    inside = ((corners[:, 0] >= border) & (corners[:, 0] <= w - 1 - border)
              & (corners[:, 1] >= border) & (corners[:, 1] <= h - 1 - border))
    corners = corners[inside]
    # Room left in each bucket after the existing points.
    room = np.full(gw * gh, per_cell, np.int64)
    if len(existing):
        e = np.asarray(existing)
        ec = (np.clip(e[:, 1] // cell, 0, gh - 1).astype(np.int64) * gw
              + np.clip(e[:, 0] // cell, 0, gw - 1).astype(np.int64))
        room -= np.bincount(ec, minlength=gw * gh)
    cid = (np.clip(corners[:, 1] // cell, 0, gh - 1).astype(np.int64) * gw
           + np.clip(corners[:, 0] // cell, 0, gw - 1).astype(np.int64))
    # Corners come sorted by strength; keep the first `room` of each bucket (stable rank).
    order = np.argsort(cid, kind="stable")
    sorted_cid = cid[order]
    first = np.searchsorted(sorted_cid, sorted_cid, side="left")
    rank = np.empty_like(cid)
    rank[order] = np.arange(len(cid)) - first
    keep = rank < room[cid]
    return np.ascontiguousarray(corners[keep], dtype=np.float32)


def track_klt(prev, cur, points: np.ndarray, guess: np.ndarray | None = None, win: int = 21,
              levels: int = 3, fb_max: float = 1.0, iters: int = 30,
              back_check: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade from ``prev`` to ``cur`` with a forward-backward check.

    ``prev``/``cur`` are grey images; ``guess`` (N x 2) seeds the search (e.g. landmarks
    projected with the motion prior). A point is kept when both directions converge and it
    returns within ``fb_max`` px of where it started. ``back_check`` (N bool) limits the
    backward pass to some points (the others only need to converge forwards).
    Returns (tracked N x 2 float32, ok N bool).
    """
    import cv2

    n = len(points)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iters, 0.01)
    flags = 0
    p1 = None
    if guess is not None:
        p1 = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, p1, winSize=(win, win),
                                          maxLevel=levels, criteria=crit, flags=flags)
    ok = (st1.ravel() == 1) & np.isfinite(p1.reshape(-1, 2)).all(1)
    sel = np.flatnonzero(ok if back_check is None else ok & np.asarray(back_check, bool))
    if len(sel):
        pb = p0[sel].copy()
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, np.ascontiguousarray(p1[sel]), pb,
                                              winSize=(win, win), maxLevel=levels,
                                              criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fb = np.linalg.norm(pb.reshape(-1, 2) - p0[sel].reshape(-1, 2), axis=1)
        ok[sel] = (st2.ravel() == 1) & (fb < fb_max)
    return p1.reshape(-1, 2), ok


def stereo_match(left, right, points: np.ndarray, width: int,
                 guess_disparity: np.ndarray | None = None, win: int = 21, levels: int = 3,
                 min_disparity: float = 1.0, max_disparity: float = 250.0,
                 max_vertical: float = 1.0, lr_max: float = 0.7, iters: int = 30,
                 back_check: np.ndarray | None = None) -> np.ndarray:
    """Disparity of each left point in a rectified pair (NaN where no reliable match).

    The right correspondence is tracked with KLT from the left image (seeded with
    ``guess_disparity`` where finite), then must lie on the same row within ``max_vertical``
    px (epipolar constraint of a rectified pair), fall inside the image, give a disparity in
    [min_disparity, max_disparity] and return to the left point within ``lr_max`` px when
    tracked back (left-right consistency; only for ``back_check`` points when given).
    Sub-pixel from KLT's iterative refinement.
    """
    n = len(points)
    out = np.full(n, np.nan, np.float32)
    if n == 0:
        return out
    pts = np.asarray(points, np.float32)
    guess = pts.copy()
    if guess_disparity is not None:
        g = np.asarray(guess_disparity, np.float32)
        fin = np.isfinite(g)
        guess[fin, 0] -= g[fin]
    r, ok = track_klt(left, right, pts, guess, win=win, levels=levels, fb_max=lr_max,
                      iters=iters, back_check=back_check)
    d = pts[:, 0] - r[:, 0]
    ok &= np.abs(r[:, 1] - pts[:, 1]) <= max_vertical
    ok &= (r[:, 0] >= 0) & (r[:, 0] <= width - 1)
    ok &= (d >= min_disparity) & (d <= max_disparity)
    out[ok] = d[ok]
    return out
