"""Temporal bookkeeping of TemporalStereo: moving the carried state into the current view,
building the next state, and the keyframe rule of the local map.

The released weights learned to read the inputs the released code builds, so this follows its
``update_map`` operation for operation (bench/official_parity.py reproduces it to the bit on
the reference states). Per frame t, given ``cur_from_prev`` = T:

* The previous final disparity is resized to H/8 as ``interpolate(d * w8 / W,
  align_corners=True)``; intrinsics at H/8 are K with rows 0 and 1 divided by 8 (cx / 8).
* Everything moves along one flow, that of the previous disparity at H/8, and is softmax
  splatted with its metric (disparity minus its mean over all pixels, clamped to +-50); each
  disparity-valued map is reprojected on its own depth (depth/warp.py).
* Past costs: the previous frame's precise top-k (candidate + offset) values at H/8 px and
  their raw scores; candidates are reprojected (negative ones too), scores carried. Stage 2
  uses them at H/8, stage 1 resized to H/16 with values halved (:func:`past_at_coarse`).
* Local map (stage 2 only): if the previous frame is a keyframe, its disparity at H/8 is pushed
  to the front of the FIFO (at most ``local_map_size`` entries, oldest dropped); every entry
  is moved into the current camera.
* Keyframes (paper): frame t is a keyframe when it moved more than ``keyframe_translation_m``
  or rotated more than ``keyframe_rotation_deg`` from the last keyframe (largest motion over the
  batch); the first frame always is; thresholds 0 and 0 make every frame a keyframe (the
  released code). Only the local map is gated; past costs and shift caches always come from
  frame t-1.
* Resizes between stages and frames are bilinear with align_corners=True, as released.

One deliberate difference: the splat metric's mean is taken per image, where the released code
takes one mean over the batch (the same at batch 1, its inference batch).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .types import StereoState
from .warp import downscale_intrinsics, warp_maps


def resize_disparity(disp: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize B x C x h x w disparities to ``size`` with values scaled by the width ratio."""
    if tuple(disp.shape[-2:]) == tuple(size):
        return disp
    return F.interpolate(disp, size=size, mode="bilinear", align_corners=False) * (
        size[1] / disp.shape[-1])


def _moved(stack: list[torch.Tensor], extra: torch.Tensor | None, T: torch.Tensor,
           K: torch.Tensor, baseline: torch.Tensor, image_size: tuple[int, int],
           dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``stack`` (B x 1 maps at H/8, the first giving the flow) and ``extra`` in the current
    view, with the released intrinsics at H/8."""
    h8, w8 = stack[0].shape[-2:]
    H, W = image_size
    K8 = downscale_intrinsics(torch.as_tensor(K).to(dtype), W / w8, H / h8)
    return warp_maps(torch.cat([m.to(dtype) for m in stack], dim=1), T, K8, baseline,
                     None if extra is None else extra.to(dtype))


def _entries(t: torch.Tensor) -> list[torch.Tensor]:
    return [t[:, i:i + 1] for i in range(t.shape[1])]


def past_at_coarse(cand8: torch.Tensor, score8: torch.Tensor,
                   size16: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The past candidates (H/8 px) and scores resized to the coarse stage (H/16): bilinear,
    align_corners=True, candidates rescaled first as (c * w16) / w8, as released."""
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
    with torch.autocast(device_type=state.local_map[0].device.type, enabled=False):
        return _entries(_moved(state.local_map, None, T, state.K, state.baseline,
                               state.image_size))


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
                    local_map_size: int, use_past_costs: bool,
                    dtype: torch.dtype = torch.float32):
    """What stages 1-2 get from the past at frame t (the released ``update_map``).

    ``dtype``: float32, as the released code and the network; float64 gives the
    reference evaluation a float32 one is judged against (tests/depth/test_official_outputs.py).
    Returns (local_map list of B x 1 x H/8 x W/8 in the current view, past candidates
    B x k x H/8 x W/8 or None, past scores or None).
    """
    H, W = state.image_size
    with torch.autocast(device_type=state.prev_disparity.device.type, enabled=False):
        prev = state.prev_disparity.to(dtype)
        # (d * w8) / W, the released order of operations, then the resize.
        prev8 = F.interpolate(prev * size8[1] / W, size=size8, mode="bilinear",
                              align_corners=True)
        push = use_local_map and local_map_size > 0 and state.prev_is_keyframe
        older: list[torch.Tensor] = []
        if use_local_map and local_map_size > 0:
            older = list(state.local_map)[:local_map_size - int(push)]
        past = use_past_costs and state.past_candidates is not None
        if not (push or older or past):
            return [], None, None
        # prev8 first: its flow moves everything. It is the newest local-map entry when pushed.
        stack = [prev8, *older, *(_entries(state.past_candidates) if past else [])]
        out = _moved(stack, state.past_costs if past else None, T, K, baseline, (H, W), dtype)
        n = 1 + len(older)
        local = _entries(out[:, (0 if push else 1):n])
        if not past:
            return local, None, None
        k = state.past_candidates.shape[1]
        return local, out[:, n:n + k], out[:, n + k:]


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
