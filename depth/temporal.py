"""Temporal bookkeeping of TemporalStereo: moving the carried state into the current view,
building the next state, and the keyframe rule of the local map.

Semantics implemented (per frame t, given ``cur_from_prev`` = T):

* Past costs: the previous frame's precise top-k (candidate + offset) values and raw cost-head
  scores at H/8 (values in H/8 px) are carried along the flow of the previous final disparity
  (resized to H/8): each candidate value is itself reprojected (its depth moved by T and
  re-projected gives the new disparity) and splatted with the previous disparity's softmax
  metric; scores are splatted along. Holes get candidate 0 and score 0. Stage 2 uses them at
  H/8, stage 1 resized to H/16 with values halved.
* Local map (stage 2 only): if the previous frame is a keyframe its disparity (resized to
  H/8) is pushed to the front of the FIFO (at most ``local_map_size`` entries, oldest dropped);
  every entry, already in the previous camera, is reprojected into the current camera with
  its own depth and splatted with its own metric (the public code splats all entries with one
  flow; per-entry reprojection is the geometrically consistent version).
* Keyframes (paper): frame t is a keyframe when it moved more than ``keyframe_translation_m``
  or rotated more than ``keyframe_rotation_deg`` from the last keyframe (largest motion over the
  batch); the first frame always is; thresholds 0 and 0 make every frame a keyframe (the public
  code). Only the local map is gated; past costs and shift caches always come from frame t-1.
* Resampling between resolutions uses bilinear interpolation with align_corners=False (pixel
  centres), which is what the intrinsics scaling ``cx' = (cx + 0.5) s - 0.5`` assumes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .types import StereoState
from .warp import reproject_disparity, scale_intrinsics, softmax_splat, splat_metric


def resize_disparity(disp: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize B x C x h x w disparities to ``size`` with values scaled by the width ratio."""
    if tuple(disp.shape[-2:]) == tuple(size):
        return disp
    return F.interpolate(disp, size=size, mode="bilinear", align_corners=False) * (
        size[1] / disp.shape[-1])


def _warp_one(disp: torch.Tensor, T: torch.Tensor, K: torch.Tensor, baseline: torch.Tensor,
              extra: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    flow, new_d = reproject_disparity(disp, T, K, baseline)
    valid = (disp > 0) & (new_d > 0)
    metric = splat_metric(disp.to(new_d.dtype), valid)
    vals = new_d if extra is None else torch.cat([new_d, extra.to(new_d.dtype)], dim=1)
    out = softmax_splat(vals, flow, metric, valid=valid).to(disp.dtype)
    return out[:, :1], (None if extra is None else out[:, 1:])


def warp_past_costs(prev_disp8: torch.Tensor, cand8: torch.Tensor, score8: torch.Tensor,
                    T: torch.Tensor, K8: torch.Tensor, baseline: torch.Tensor):
    """Carry the past top-k candidates (H/8 px) and scores along the previous disparity's
    flow, each candidate value reprojected on its own depth. Returns (candidates, scores)."""
    flow, new_d = reproject_disparity(prev_disp8, T, K8, baseline)
    valid = (prev_disp8 > 0) & (new_d > 0)
    metric = splat_metric(prev_disp8.to(new_d.dtype), valid)
    new_c = [reproject_disparity(cand8[:, i:i + 1].clamp_min(0), T, K8, baseline)[1]
             for i in range(cand8.shape[1])]
    vals = torch.cat([*new_c, score8.to(new_d.dtype)], dim=1)
    out = softmax_splat(vals, flow, metric, valid=valid).to(cand8.dtype)
    k = cand8.shape[1]
    return out[:, :k], out[:, k:]


def warp_entries(entries: list[torch.Tensor], T: torch.Tensor, K: torch.Tensor,
                 baseline: torch.Tensor) -> list[torch.Tensor]:
    """Reproject each B x 1 x h x w disparity of ``entries`` into the current view."""
    return [_warp_one(e, T, K, baseline)[0] for e in entries]


def motion_exceeds(T: torch.Tensor, translation_m: float, rotation_deg: float) -> bool:
    """Whether any batch element of B x 4 x 4 motion ``T`` passes the keyframe thresholds."""
    if translation_m <= 0 and rotation_deg <= 0:
        return True
    t = torch.linalg.vector_norm(T[:, :3, 3], dim=1)
    tr = T[:, 0, 0] + T[:, 1, 1] + T[:, 2, 2]
    ang = torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0)))
    hit_t = (t > translation_m) if translation_m > 0 else torch.zeros_like(t, dtype=torch.bool)
    hit_r = (ang > rotation_deg) if rotation_deg > 0 else torch.zeros_like(t, dtype=torch.bool)
    return bool((hit_t | hit_r).any())


def temporal_inputs(state: StereoState, T: torch.Tensor, K: torch.Tensor,
                    baseline: torch.Tensor, size8: tuple[int, int], *, use_local_map: bool,
                    local_map_size: int, use_past_costs: bool):
    """What stages 1-2 get from the past at frame t.

    Returns (local_map list of B x 1 x H/8 x W/8 in the current view, past candidates
    B x k x H/8 x W/8 or None, past scores or None).
    """
    h8, w8 = size8
    H, W = state.image_size
    K8 = scale_intrinsics(K, w8 / W, h8 / H)
    prev8 = resize_disparity(state.prev_disparity, size8)
    local: list[torch.Tensor] = []
    if use_local_map and local_map_size > 0:
        entries = list(state.local_map)
        if state.prev_is_keyframe:
            entries = [prev8, *entries]
        local = warp_entries(entries[:local_map_size], T, K8, baseline)
    past_c = past_s = None
    if use_past_costs and state.past_candidates is not None:
        past_c, past_s = warp_past_costs(prev8, state.past_candidates, state.past_costs, T, K8,
                                         baseline)
    return local, past_c, past_s


def next_keyframe(state: StereoState | None, T: torch.Tensor | None, translation_m: float,
                  rotation_deg: float, batch: int, device, dtype=torch.float64):
    """(is_keyframe, key_from_cur) of the current frame, from the carried keyframe motion."""
    eye = torch.eye(4, dtype=dtype, device=device).expand(batch, 4, 4)
    if state is None or state.empty or T is None:
        return True, eye.clone()
    prev_from_cur = torch.linalg.inv(T.to(dtype))
    if state.prev_is_keyframe or state.key_from_prev is None:
        key_from_cur = prev_from_cur
    else:
        key_from_cur = state.key_from_prev.to(dtype) @ prev_from_cur
    return motion_exceeds(key_from_cur, translation_m, rotation_deg), key_from_cur
