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
from .warp import METRIC_CLAMP, downscale_intrinsics, project_depths, softmax_splat_plain


def resize_disparity(disp: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize B x C x h x w disparities to ``size`` with values scaled by the width ratio."""
    if tuple(disp.shape[-2:]) == tuple(size):
        return disp
    return F.interpolate(disp, size=size, mode="bilinear", align_corners=False) * (
        size[1] / disp.shape[-1])


def _carry(source8: torch.Tensor, disparities: list[torch.Tensor], extra: torch.Tensor | None,
           T: torch.Tensor, K: torch.Tensor, baseline: torch.Tensor,
           image_size: tuple[int, int]) -> torch.Tensor:
    """Move H/8 maps into the current camera along the flow of ``source8``, as released.

    ``source8`` (B x 1) gives the flow and the splat metric (its value minus its mean over
    every pixel, clamped to +-50). Each map of ``disparities`` is reprojected on its own depth
    (``b fx / (d + 1e-5)`` there and back, negative values included), ``extra`` (scores) is
    carried unchanged; all of them are splatted along that one flow. Returns B x (n + e).
    """
    B = source8.shape[0]
    h8, w8 = source8.shape[-2:]
    H, W = image_size
    K8 = downscale_intrinsics(K, W / w8, H / h8)
    bf = baseline.float().reshape(B, 1, 1, 1) * K8[:, 0, 0].reshape(B, 1, 1, 1)
    stack = torch.cat([source8.float(), *[d.float() for d in disparities]], dim=1)
    flow, z = project_depths(bf / (stack + 1e-5), K8, T.float())
    moved = bf / (z[:, 1:] + 1e-5)
    # Per image (the released code takes one mean over the whole batch; equal at batch 1).
    mean = source8.float().reshape(B, -1).mean(dim=1).reshape(B, 1, 1, 1)
    metric = (source8.float() - mean).clamp(-METRIC_CLAMP, METRIC_CLAMP)
    vals = moved if extra is None else torch.cat([moved, extra.float()], dim=1)
    return softmax_splat_plain(vals, flow, metric)


def _entries(t: torch.Tensor | list[torch.Tensor]) -> list[torch.Tensor]:
    if isinstance(t, torch.Tensor):
        return [t[:, i:i + 1] for i in range(t.shape[1])]
    return list(t)


def past_at_coarse(cand8: torch.Tensor, score8: torch.Tensor,
                   size16: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The past candidates (H/8 px) and scores resized to the coarse stage (H/16)."""
    c = F.interpolate(cand8 * size16[1] / cand8.shape[-1], size=size16, mode="bilinear",
                      align_corners=True)
    s = F.interpolate(score8, size=size16, mode="bilinear", align_corners=True)
    return c, s


def past_memory(top_vals: torch.Tensor, top_score: torch.Tensor,
                size8: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The next frame's past costs from the precise stage's top-k at H/4: values in H/8 px
    and their scores, both resized to ``size8`` (bilinear, align_corners=True)."""
    c = F.interpolate(top_vals / (top_vals.shape[-1] / size8[1]), size=size8, mode="bilinear",
                      align_corners=True)
    s = F.interpolate(top_score, size=size8, mode="bilinear", align_corners=True)
    return c, s


def reanchor_local_map(state: StereoState, T: torch.Tensor) -> list[torch.Tensor]:
    """The local map moved by ``T`` (B x 4 x 4), the way a frame moves it: every entry on its
    own depth along the newest entry's flow."""
    if not state.local_map:
        return []
    first, *rest = state.local_map
    out = _carry(first, [first, *rest], None, T, state.K, state.baseline, state.image_size)
    return _entries(out)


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
    """What stages 1-2 get from the past at frame t (the released ``update_map``).

    Returns (local_map list of B x 1 x H/8 x W/8 in the current view, past candidates
    B x k x H/8 x W/8 or None, past scores or None).
    """
    H, W = state.image_size
    with torch.autocast(device_type=state.prev_disparity.device.type, enabled=False):
        prev = state.prev_disparity.float()
        prev8 = F.interpolate(prev * size8[1] / W, size=size8, mode="bilinear",
                              align_corners=True)
        local: list[torch.Tensor] = []
        if use_local_map and local_map_size > 0:
            local = ([prev8] if state.prev_is_keyframe else []) + list(state.local_map)
            local = local[:local_map_size]
        past = use_past_costs and state.past_candidates is not None
        if not local and not past:
            return [], None, None
        disps = [*local, *(_entries(state.past_candidates) if past else [])]
        out = _carry(prev8, disps, state.past_costs if past else None, T, K, baseline, (H, W))
        n = len(local)
        if not past:
            return _entries(out[:, :n]), None, None
        k = state.past_candidates.shape[1]
        return _entries(out[:, :n]), out[:, n:n + k], out[:, n + k:]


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
