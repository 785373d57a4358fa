"""One training sample: a window cropped (shifting the principal point), augmented and
stacked, and a batch of samples as tensors."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tsmap.core import StereoCalib, StereoFrame
from tsmap.core.geometry import relative_pose


@dataclass
class Sample:
    """One training window: W frames (oldest first) and the last frame's label."""

    left: np.ndarray  # W x H x W x 3 uint8
    right: np.ndarray
    gt: np.ndarray  # H x W float32 (0 = unknown), for the last frame
    sparse: bool
    K: np.ndarray  # 3x3 after the crop
    baseline: float
    cur_from_prev: np.ndarray  # (W-1) x 4 x 4, cur_from_prev of frames 1..W-1


def augment_pair(left: np.ndarray, right: np.ndarray, rng: np.random.Generator):
    """Asymmetric chromatic augmentation (per eye) and an occluding patch on the right image.

    The same per-eye parameters apply to every frame of a window, so temporal consistency is
    kept while the two eyes differ.
    """
    def params():
        return dict(bright=rng.uniform(0.8, 1.2), contrast=rng.uniform(0.8, 1.2),
                    gamma=rng.uniform(0.85, 1.15), sat=rng.uniform(0.8, 1.2))

    pl, pr = params(), params()

    def apply(img, p):
        x = img.astype(np.float32) / 255.0
        grey = x.mean(axis=-1, keepdims=True)
        x = grey + (x - grey) * p["sat"]
        x = (x - 0.5) * p["contrast"] + 0.5
        x = np.clip(x * p["bright"], 0, 1) ** p["gamma"]
        return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)

    left = apply(left, pl)
    right = apply(right, pr)
    if rng.random() < 0.5:
        h, w = right.shape[-3:-1]
        ph, pw = int(rng.integers(h // 10, h // 4)), int(rng.integers(w // 10, w // 4))
        y0, x0 = int(rng.integers(0, h - ph)), int(rng.integers(0, w - pw))
        fill = right[..., y0:y0 + ph, x0:x0 + pw, :].reshape(-1, 3).mean(axis=0)
        right = right.copy()
        right[-1, y0:y0 + ph, x0:x0 + pw, :] = fill.astype(np.uint8)
    return left, right


def camera_effects(left: np.ndarray, right: np.ndarray, rng: np.random.Generator):
    """What a real stereo rig adds to a rendered pair, drawn per window (W x H x W x 3 uint8).

    The synthetic renderer is sharp, evenly lit and nearly noise-free; KITTI's eyes differ in
    white balance and vignetting, are slightly soft and carry sensor noise. Optics and
    exposure parameters hold for a whole window; the noise is drawn per frame.
    """
    import cv2

    h, w = left.shape[1:3]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    blur = rng.uniform(0.0, 1.0) if rng.random() < 0.6 else 0.0
    motion = int(rng.integers(3, 8)) if rng.random() < 0.15 else 0

    def eye(imgs):
        gains = rng.uniform(0.9, 1.1, size=3).astype(np.float32)
        cx, cy = w / 2 + rng.uniform(-0.2, 0.2) * w, h / 2 + rng.uniform(-0.2, 0.2) * h
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.25 * (w * w + h * h))
        shade = (1.0 - rng.uniform(0.0, 0.35) * r2)[..., None] * gains
        sigma = max(0.0, blur + rng.uniform(-0.15, 0.15)) if blur else 0.0
        noise = rng.uniform(0.0, 3.5)
        out = np.empty_like(imgs)
        for i, img in enumerate(imgs):
            x = img.astype(np.float32) * shade
            if sigma > 0.2:
                x = cv2.GaussianBlur(x, (0, 0), sigma)
            if motion:
                x = cv2.blur(x, (motion, 1))
            if noise > 0:
                x += rng.normal(0.0, noise, size=x.shape).astype(np.float32)
            out[i] = np.clip(x + 0.5, 0, 255).astype(np.uint8)
        return out

    return eye(left), eye(right)


def make_sample(frames: list[StereoFrame], gt: np.ndarray, sparse: bool, crop: tuple[int, int],
                rng: np.random.Generator, augment: bool = True,
                camera: bool = False) -> Sample:
    """Crop (shifting the principal point), augment and stack one window."""
    calib: StereoCalib = frames[-1].calib
    H, W = frames[-1].left.shape[:2]
    ch, cw = crop
    scale = 1.0
    if H < ch or W < cw:  # upscale small sources so the crop fits; disparity scales with x
        scale = max(ch / H, cw / W)
    left = np.stack([f.left for f in frames])
    right = np.stack([f.right for f in frames])
    gtd = np.asarray(gt, dtype=np.float32)
    if scale != 1.0:
        import cv2

        nh, nw = int(math.ceil(H * scale)), int(math.ceil(W * scale))
        left = np.stack([cv2.resize(x, (nw, nh), interpolation=cv2.INTER_LINEAR) for x in left])
        right = np.stack([cv2.resize(x, (nw, nh), interpolation=cv2.INTER_LINEAR)
                          for x in right])
        from tsmap.core.geometry import resize_disparity

        gtd = resize_disparity(gtd, nw, nh, "nearest" if sparse else "linear")
        calib = calib.resized(nw, nh)
        H, W = nh, nw
    y0 = int(rng.integers(0, H - ch + 1))
    x0 = int(rng.integers(0, W - cw + 1))
    left = left[:, y0:y0 + ch, x0:x0 + cw]
    right = right[:, y0:y0 + ch, x0:x0 + cw]
    gtd = gtd[y0:y0 + ch, x0:x0 + cw]
    calib = calib.cropped(x0, y0, cw, ch)
    if augment:
        if camera:
            left, right = camera_effects(left, right, rng)
        left, right = augment_pair(left, right, rng)
    poses = [f.gt_world_from_cam for f in frames]
    if all(p is not None for p in poses):
        rel = [relative_pose(poses[i], poses[i - 1]) for i in range(1, len(frames))]
    else:
        rel = [np.eye(4)] * (len(frames) - 1)
    rel = np.array(rel, dtype=np.float64).reshape(-1, 4, 4)
    return Sample(left=np.ascontiguousarray(left), right=np.ascontiguousarray(right), gt=gtd,
                  sparse=sparse, K=calib.K, baseline=calib.baseline_m,
                  cur_from_prev=rel)


def to_tensors(samples: list[Sample], device):
    """A batch as tensors: left and right images W x B x 3 x H x W in 0..1, labels
    B x 1 x H x W, K B x 3 x 3, baselines B, and cur_from_prev (W-1) x B x 4 x 4."""
    import torch

    def imgs(key):
        x = np.stack([getattr(s, key) for s in samples])  # B x W x H x W x 3
        return torch.from_numpy(x).to(device).permute(1, 0, 4, 2, 3).float().div_(255.0)

    left, right = imgs("left"), imgs("right")  # W x B x 3 x H x W
    gt = torch.from_numpy(np.stack([s.gt for s in samples])[:, None]).to(device)
    K = torch.from_numpy(np.stack([s.K for s in samples])).to(device)
    base = torch.tensor([s.baseline for s in samples], dtype=torch.float64, device=device)
    rel = torch.from_numpy(np.stack([s.cur_from_prev for s in samples])).to(device)
    return left, right, gt, K, base, rel.permute(1, 0, 2, 3)  # (W-1) x B x 4 x 4

