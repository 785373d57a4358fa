"""``tsmap train``: train or fine-tune TemporalStereo with the paper's recipe.

Schedule: single-pair steps first (``single_fraction`` of the run), then temporal windows of
``window`` frames run oldest first, the first W-1 without gradient in eval mode, only the
last supervised (the public code's scheme). Loss: depth.losses.stereo_loss (reference
weights). Optimiser: RMSprop, step decay x0.1 at ``decay_at`` fractions of the run,
gradient-norm clipping. Augmentation, drawn per sample: asymmetric chromatic changes
(brightness, contrast, gamma, saturation, separately per eye), random occluding patches on
the right image, random crops that shift the principal point.

Data: the synthetic world (random scenes and trajectories rendered on the fly), any
sequence a loader opens (KITTI raw with Velodyne disparity, TartanAir, generic folders...)
using its ground-truth disparity, and unlabeled video through a teacher: ``sgbm`` (OpenCV
SGBM with a left-right check) or ``dir:PATH``, a folder of KITTI-convention disparity PNGs
named ``NNNNNN.png`` by frame index. Any depth source becomes a teacher that way, e.g.
``tsmap run SEQ --depth ... --save-disparity`` writes exactly such a folder.

Precision (``--precision``): 'auto' trains with bf16 autocast where the CPU has AMX/AVX512-BF16
or the GPU supports bf16 (fp32 elsewhere): convolutions run in bf16 while the weights, the
optimiser, BatchNorm statistics, the losses and every float32 layer of the network (heads,
softmax logits, sampling positions; depth/blocks.py) stay float32. The model's weights are
stored channels-last, the layout the fast CPU kernels want.

Synthetic frames: rendering costs about 260 ms of CPU a frame, more than a small network's
step, so each rendered frame is stored once in an on-disk cache (``cache_dir``, keyed by
scene, seed, size and the other render settings) and read back whenever a window needs it
again; augmentation is drawn anew on every read. Training draws from ``synthetic_scenes``
scenes (seeds fixed by ``--seed``), so frames are reused across epochs. The cache stops
growing at ``cache_max_gb`` or when the disk has less than ``CACHE_MIN_FREE_GB`` free (one
message says which), and training goes on rendering what is not stored.

Outputs in the training folder: ``train_log.csv`` (a row per logged step), ``val_log.csv``,
``curve.png``, checkpoints ``step_NNNNNN.pt`` and ``last.pt`` (tsmap format, loadable with
``--weights``), ``trainer_state.pt`` (optimiser, scheduler, RNG: ``--resume``), and
``train_config.yaml``.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tsmap.core import ConfigError, StereoCalib, StereoFrame
from tsmap.core.geometry import relative_pose

from .io import atomic_path, write_text

log = logging.getLogger("tsmap.train")


@dataclass
class TrainConfig:
    """Everything ``tsmap train`` needs; written to <out>/train_config.yaml."""

    network: str = "small"
    """Architecture: full | small | tiny (depth.types.TemporalStereoConfig.named)."""
    model: dict[str, Any] = field(default_factory=dict)
    """TemporalStereoConfig fields that override the named network's (or the --init
    checkpoint's), e.g. ``{past_costs: false}`` for an ablation."""
    init: str | None = None
    """Weights to start from (fine-tuning): a tsmap checkpoint or the authors' .ckpt."""
    data: list[str] = field(default_factory=lambda: ["synthetic"])
    """Sources: 'synthetic' and/or dataset folders / drive names (their ground truth)."""
    teacher: str = "none"
    """Labels for sources without ground truth: none | sgbm | dir:PATH."""
    crop: tuple[int, int] = (192, 448)
    """Training crop (H, W), multiples of 32."""
    synthetic_size: tuple[int, int] = (188, 621)
    """Render size (H, W) of synthetic scenes (crops are taken from it)."""
    synthetic_frames: int = 12
    """Frames per rendered synthetic scene (windows are drawn from them)."""
    synthetic_pool: int = 4
    """Synthetic scenes kept at once; one is replaced every ``synthetic_refresh`` samples."""
    synthetic_refresh: int = 8
    """Samples between two replacements in the scene pool."""
    synthetic_scenes: int = 256
    """Distinct synthetic scenes training draws from (their seeds follow from ``seed``), so
    cached frames are reused across epochs; 0: a new random scene at every refresh."""
    cache_dir: str | None = None
    """Folder of the rendered-frame cache (default: $TSMAP_CACHE or ~/.cache/tsmap, then
    synthetic/); 'none' renders every frame on the fly."""
    cache_max_gb: float = 8.0
    """Size cap of the frame cache (GB); past it, frames are rendered and not stored."""
    batch: int = 2
    steps: int = 1000
    single_fraction: float = 0.5
    """Share of the steps trained single-pair before temporal windows start."""
    window: int = 4
    """Temporal window W (the last frame is supervised)."""
    lr: float = 1e-3
    decay_at: tuple[float, ...] = (0.7, 0.9)
    """Fractions of ``steps`` where the learning rate is multiplied by 0.1."""
    warmup_steps: int = 0
    """Steps over which the learning rate ramps up linearly from lr / warmup_steps. RMSprop
    starts with an empty square average, so its first steps move every weight by ~10 lr
    whatever its gradient: from trained weights (``init``) that undoes them (fine-tuning the
    bundled weights at lr 3e-4 without a ramp: synthetic EPE 5.3 -> 9.2 px after 1500
    steps)."""
    clip: float = 0.1
    """Gradient-norm clipping."""
    max_disp: float = 192.0
    log_every: int = 10
    val_every: int = 250
    ckpt_every: int = 250
    val_synthetic: int = 2
    """Held-out synthetic sequences (fixed seeds, never trained on) for validation."""
    val_frames: int = 8
    val_kitti: str | None = None
    """A KITTI raw drive for validation against Velodyne (frames with a scan)."""
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    """auto | fp32 | bf16: bf16 autocast steps (fp32 master weights) or plain fp32; auto is
    bf16 on a CPU with AMX/AVX512-BF16 or a CUDA device with bf16, else fp32."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    save_half: bool = True
    """Store checkpoints in fp16 (half the size)."""
    camera_augment: bool = False
    """Also simulate a real camera per eye: colour gains (white balance), vignetting, optical
    and motion blur, sensor noise (see _camera_effects)."""


def build_train_config(*, config_file, network, data, teacher, steps, batch, crop, window,
                       single_fraction, lr, init, val_kitti, val_every, ckpt_every, seed,
                       device, precision: str = "auto") -> TrainConfig:
    """TrainConfig from the YAML file (when given) and the flags."""
    from .config import from_dict, load_yaml
    from .synth import parse_size

    cfg = from_dict(TrainConfig, load_yaml(config_file)) if config_file else TrainConfig()
    if network not in ("full", "small", "tiny"):
        raise ConfigError(f"--network {network!r}: expected full, small or tiny")
    if steps <= 0 or batch <= 0 or window <= 0:
        raise ConfigError("--steps, --batch and --window must be positive")
    if cfg.warmup_steps < 0:
        raise ConfigError(f"warmup_steps={cfg.warmup_steps}: expected >= 0")
    if not 0.0 <= single_fraction <= 1.0:
        raise ConfigError(f"--single-fraction {single_fraction}: expected 0..1")
    if device not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"--device {device!r}: expected auto, cpu or cuda")
    if precision not in ("auto", "fp32", "bf16"):
        raise ConfigError(f"--precision {precision!r}: expected auto, fp32 or bf16")
    h, w = parse_size(crop)
    if h % 32 or w % 32 or h < 96 or w < 96:
        raise ConfigError(f"--crop {crop}: expected multiples of 32, at least 96x96")
    if teacher != "none" and teacher != "sgbm" and not teacher.startswith("dir:"):
        raise ConfigError(f"--teacher {teacher!r}: expected none, sgbm or dir:PATH")
    if init is not None and not Path(init).is_file():
        from tsmap.core import WeightsError

        raise WeightsError(f"{init}: weights file not found")
    return dataclasses.replace(
        cfg, network=network, data=list(data) if data else cfg.data, teacher=teacher,
        steps=steps, batch=batch, crop=(h, w), window=window, single_fraction=single_fraction,
        lr=lr, init=str(init) if init else cfg.init, val_kitti=val_kitti or cfg.val_kitti,
        val_every=val_every, ckpt_every=ckpt_every, seed=seed, device=device,
        precision=precision if precision != "auto" or not config_file else cfg.precision)


# ------------------------------------------------------------------------------- data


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


class _SequenceSource:
    """Windows from a sequence with ground truth (or a teacher) on the last frame."""

    def __init__(self, seq, teacher: str, rng: np.random.Generator):
        self.seq = seq
        self.teacher = teacher
        self.rng = rng
        self.poses = seq.gt_poses()
        self.has_poses = self.poses is not None
        info = seq.info()
        labelled = list(info.gt_disparity_frames)
        self.sparse = seq.format in ("kitti_raw", "kitti_odometry")
        if teacher == "none":
            self.targets = labelled
        else:
            self.targets = list(range(len(seq)))
            self.sparse = False
        if not self.targets:
            raise ConfigError(f"{info.path}: no frame has ground-truth disparity; pass "
                              "--teacher sgbm or --teacher dir:PATH to train on it")
        self._sgbm = None

    def label(self, frame: StereoFrame) -> np.ndarray | None:
        if self.teacher == "none" or (self.teacher == "sgbm" and frame.gt_disparity is not None):
            return frame.gt_disparity
        if self.teacher == "sgbm":
            if self._sgbm is None:
                from tsmap.depth.sgbm import SgbmEstimator

                self._sgbm = SgbmEstimator()
            d = self._sgbm(frame)
            return np.where(d.valid, d.disparity, 0).astype(np.float32)
        if self.teacher.startswith("dir:"):
            from .datasets.base import read_disparity_png

            path = Path(self.teacher[4:]) / f"{frame.index:06d}.png"
            return read_disparity_png(path) if path.is_file() else None
        raise ConfigError(f"--teacher {self.teacher!r}: expected none, sgbm or dir:PATH")

    def window(self, w: int) -> tuple[list[StereoFrame], np.ndarray | None]:
        last = int(self.rng.choice(self.targets))
        first = max(0, last - w + 1)
        frames = [self.seq[i] for i in range(first, last + 1)]
        while len(frames) < w:  # too close to the start: repeat the first frame (no motion)
            frames.insert(0, frames[0])
        return frames, self.label(frames[-1])


CACHE_MIN_FREE_GB = 2.0
"""The frame cache stops growing when its disk has less than this free (GB)."""


def default_cache_dir() -> Path:
    """$TSMAP_CACHE/synthetic, or ~/.cache/tsmap/synthetic."""
    import os

    root = os.environ.get("TSMAP_CACHE") or str(Path.home() / ".cache" / "tsmap")
    return Path(root) / "synthetic"


class FrameCache:
    """Rendered synthetic frames on disk, one ``.npz`` per frame under a folder per scene.

    The folder name holds the scene, seed and size, plus a digest of every other render
    setting and of the renderer's source (a changed renderer never serves stale frames).
    Files are written atomically; an unreadable one is rendered again. Storing stops, with
    one message, at ``max_gb``, when the disk runs short, or on a write error: frames are
    then rendered on the fly, training goes on.
    """

    def __init__(self, root: Path | None, max_gb: float = 8.0, notify=None):
        self.root = Path(root) if root is not None else None
        self.max_bytes = int(max_gb * 1e9)
        self.notify = notify or (lambda msg: log.warning("%s", msg))
        self.hits = self.misses = 0
        self.stored = True
        self._size = None
        self._renderer = None

    def _used(self) -> int:
        if self._size is None:
            self._size = sum(f.stat().st_size for f in self.root.rglob("*.npz")) \
                if self.root.is_dir() else 0
        return self._size

    def _stop(self, why: str) -> None:
        if self.stored:
            self.stored = False
            self.notify(f"synthetic frame cache {self.root}: {why}; frames not cached yet "
                        "are rendered on the fly from now on")

    def key(self, config) -> str:
        """The folder name of the frames of one synthetic sequence config."""
        import hashlib
        import json

        from .datasets import synthetic

        if self._renderer is None:
            # the renderer is the whole package: a change to any of its modules is a new one
            source = hashlib.sha1()
            for module in sorted(Path(synthetic.__file__).parent.glob("*.py")):
                source.update(module.name.encode() + b"\0" + module.read_bytes())
            self._renderer = source.hexdigest()
        fields = {k: v for k, v in dataclasses.asdict(config).items() if k != "threads"}
        digest = hashlib.sha1((json.dumps(fields, sort_keys=True, default=str)
                               + self._renderer).encode()).hexdigest()[:12]
        return (f"{config.scene}-seed{config.seed}-{config.height}x{config.width}-"
                f"n{config.frames}-{digest}")

    def wrap(self, seq):
        """``seq`` (a SyntheticSequence) read through this cache (as is without a root)."""
        return seq if self.root is None else _CachedSequence(seq, self)

    def load(self, folder: Path, index: int):
        path = folder / f"{index:06d}.npz"
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError, EOFError) as err:
            log.warning("frame cache: %s unreadable (%s); rendering it again", path, err)
            return None

    def store(self, folder: Path, index: int, arrays: dict) -> None:
        import io
        import shutil

        if not self.stored:
            return
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        data = buf.getvalue()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            free = shutil.disk_usage(folder).free
            if free - len(data) < CACHE_MIN_FREE_GB * 1e9:
                self._stop(f"only {free / 1e9:.1f} GB free on its disk (it keeps "
                           f"{CACHE_MIN_FREE_GB:.0f} GB free)")
                return
            if self._used() + len(data) > self.max_bytes:
                self._stop(f"reached its cap of {self.max_bytes / 1e9:.3g} GB (raise "
                           "cache_max_gb, or clear the folder)")
                return
            from .io import write_bytes

            write_bytes(folder / f"{index:06d}.npz", data)
            self._size = self._used() + len(data)
        except OSError as err:
            self._stop(f"cannot be written ({err})")


class _CachedSequence:
    """A SyntheticSequence whose frames come from a FrameCache when stored there."""

    format = "synthetic"

    def __init__(self, seq, cache: FrameCache):
        self.seq = seq
        self.cache = cache
        self.calib = seq.calib
        self.folder = cache.root / cache.key(seq.config)

    def __len__(self) -> int:
        return len(self.seq)

    def gt_poses(self):
        return self.seq.gt_poses()

    def __getitem__(self, index: int) -> StereoFrame:
        i = int(index) % len(self.seq)
        arrays = self.cache.load(self.folder, i)
        if arrays is not None:
            self.cache.hits += 1
            return StereoFrame(index=i, timestamp_s=float(arrays["timestamp_s"]),
                               left=arrays["left"], right=arrays["right"], calib=self.calib,
                               gt_world_from_cam=arrays["world_from_cam"],
                               gt_disparity=arrays["disparity"],
                               gt_occlusion=arrays["occlusion"], gt_dynamic=arrays["dynamic"])
        self.cache.misses += 1
        f = self.seq[i]
        self.cache.store(self.folder, i, {
            "left": f.left, "right": f.right, "disparity": f.gt_disparity,
            "occlusion": f.gt_occlusion, "dynamic": f.gt_dynamic,
            "world_from_cam": f.gt_world_from_cam, "timestamp_s": np.float64(f.timestamp_s)})
        return f


class _SyntheticSource:
    """Synthetic scenes from a fixed set of ``synthetic_scenes`` (or new random ones), a small
    pool refreshed as training goes, their frames read through the frame cache."""

    def __init__(self, cfg: TrainConfig, rng: np.random.Generator, seed_base: int,
                 cache: FrameCache | None = None):
        self.cfg = cfg
        self.rng = rng
        self.seed_base = seed_base
        self.cache = cache or FrameCache(None)
        self.pool: list = []
        self.served = 0
        self.sparse = False
        self.has_poses = True

    def _new_scene(self):
        from .datasets.synthetic import SyntheticConfig, make_synthetic

        h, w = self.cfg.synthetic_size
        n = self.cfg.synthetic_scenes
        if n > 0:
            k = int(self.rng.integers(0, n))
            # The kind of scene k is a property of k, so its cached frames stay valid.
            street = np.random.default_rng([self.seed_base, k]).random() < 0.7
            seed = self.seed_base + k
        else:
            street = self.rng.random() < 0.7
            seed = self.seed_base + int(self.rng.integers(0, 1_000_000))
        cfg = SyntheticConfig(scene="street" if street else "handheld",
                              frames=self.cfg.synthetic_frames, height=h, width=w, seed=seed)
        return self.cache.wrap(make_synthetic(cfg))

    def window(self, w: int) -> tuple[list[StereoFrame], np.ndarray | None]:
        if len(self.pool) < self.cfg.synthetic_pool:
            self.pool.append(self._new_scene())
        elif self.served and self.served % self.cfg.synthetic_refresh == 0:
            self.pool[int(self.rng.integers(len(self.pool)))] = self._new_scene()
        self.served += 1
        seq = self.pool[int(self.rng.integers(len(self.pool)))]
        last = int(self.rng.integers(w - 1, len(seq))) if len(seq) >= w else len(seq) - 1
        frames = [seq[i] for i in range(max(0, last - w + 1), last + 1)]
        while len(frames) < w:
            frames.insert(0, frames[0])
        return frames, frames[-1].gt_disparity


def _augment_pair(left: np.ndarray, right: np.ndarray, rng: np.random.Generator):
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


def _camera_effects(left: np.ndarray, right: np.ndarray, rng: np.random.Generator):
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
            left, right = _camera_effects(left, right, rng)
        left, right = _augment_pair(left, right, rng)
    poses = [f.gt_world_from_cam for f in frames]
    if all(p is not None for p in poses):
        rel = [relative_pose(poses[i], poses[i - 1]) for i in range(1, len(frames))]
    else:
        rel = [np.eye(4)] * (len(frames) - 1)
    rel = np.array(rel, dtype=np.float64).reshape(-1, 4, 4)
    return Sample(left=np.ascontiguousarray(left), right=np.ascontiguousarray(right), gt=gtd,
                  sparse=sparse, K=calib.K, baseline=calib.baseline_m,
                  cur_from_prev=rel)


# ------------------------------------------------------------------------------ trainer


def _device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available")
    return torch.device(name)


def _to_tensors(samples: list[Sample], device):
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


def held_out_synthetic(count: int, frames: int, size: tuple[int, int]) -> list:
    """The synthetic street sequences training validates on and never trains on."""
    from .datasets.synthetic import SyntheticConfig, make_synthetic

    h, w = size
    # Seeds far from every training seed (training seeds are < 1e6 + 1e4 * n_sources).
    return [make_synthetic(SyntheticConfig(scene="street", frames=frames, height=h, width=w,
                                           seed=90_000_000 + k)) for k in range(count)]


def _build_model(cfg: TrainConfig):
    """The network to train: named or --init architecture with ``cfg.model`` applied."""
    from tsmap.depth.checkpoint import load_checkpoint
    from tsmap.depth.model import TemporalStereo
    from tsmap.depth.types import TemporalStereoConfig

    start = load_checkpoint(cfg.init) if cfg.init else None
    base = start.cfg if start is not None else TemporalStereoConfig.named(cfg.network)
    if not cfg.model:
        return start if start is not None else TemporalStereo(base)
    if not isinstance(cfg.model, dict):
        raise ConfigError(f"train config model: expected a mapping of network fields, got "
                          f"{cfg.model!r}")
    net_cfg = TemporalStereoConfig.from_dict({**base.to_dict(), **cfg.model})
    model = TemporalStereo(net_cfg)
    if start is not None:
        try:
            model.load_state_dict(start.state_dict(), strict=True)
        except RuntimeError as err:
            raise ConfigError(f"train config model {cfg.model}: changes tensor shapes of the "
                              f"--init weights {cfg.init} ({str(err).splitlines()[0]})") from err
    return model


class Trainer:
    """The training loop; see the module docstring."""

    def __init__(self, cfg: TrainConfig, out: Path, console=None):
        import torch
        from tsmap.depth.precision import resolve_precision, to_channels_last

        self.cfg = cfg
        self.out = Path(out)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.device = _device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        """'fp32' or 'bf16' ('auto' resolved)."""
        self.model = to_channels_last(_build_model(cfg).to(self.device))
        for h, w in (cfg.crop,):
            if h % 32 or w % 32:
                raise ConfigError(f"--crop {h}x{w}: height and width must be multiples of 32")
        self.opt = torch.optim.RMSprop(self.model.parameters(), lr=cfg.lr)
        milestones = sorted({max(1, int(f * cfg.steps)) for f in cfg.decay_at})
        self.sched = torch.optim.lr_scheduler.MultiStepLR(self.opt, milestones, gamma=0.1)
        self.step = 0
        self.cache = self._frame_cache(console)
        self.sources = self._sources()
        self.val_sets = self._validation_sets()
        # Only now: every check of the config and the data above leaves no folder behind.
        self.out.mkdir(parents=True, exist_ok=True)

    def _frame_cache(self, console) -> FrameCache:
        spec = self.cfg.cache_dir
        if spec is not None and str(spec).lower() == "none":
            return FrameCache(None)
        if self.cfg.cache_max_gb <= 0:
            raise ConfigError(f"cache_max_gb={self.cfg.cache_max_gb}: expected a positive "
                              "size in GB (or cache_dir: none to switch the cache off)")
        root = Path(spec) if spec else default_cache_dir()

        def notify(msg: str) -> None:
            log.warning("%s", msg)
            if console is not None:
                console.print(f"[yellow]{msg}[/yellow]")

        return FrameCache(root, self.cfg.cache_max_gb, notify)

    def _sources(self):
        from .datasets.detect import open_sequence

        if self.cfg.synthetic_scenes < 0:
            raise ConfigError(f"synthetic_scenes={self.cfg.synthetic_scenes}: expected >= 0")
        out = []
        for i, spec in enumerate(self.cfg.data):
            if spec == "synthetic":
                out.append(_SyntheticSource(self.cfg, self.rng, seed_base=10_000 * (i + 1),
                                            cache=self.cache))
            else:
                out.append(_SequenceSource(open_sequence(spec), self.cfg.teacher, self.rng))
        if not out:
            raise ConfigError("--data: at least one training source is needed")
        if (self.cfg.window > 1 and self.cfg.single_fraction < 1.0
                and not any(s.has_poses for s in out)):
            raise ConfigError("--data: temporal windows need ground-truth poses and no source "
                              "has them; train single pairs only with --single-fraction 1")
        return out

    def _validation_sets(self):
        sets = [("synthetic", self.cache.wrap(seq)) for seq in held_out_synthetic(
            self.cfg.val_synthetic, self.cfg.val_frames, self.cfg.synthetic_size)]
        if self.cfg.val_kitti:
            from .datasets.detect import open_sequence

            sets.append(("kitti", open_sequence(self.cfg.val_kitti)))
        return sets

    # --------------------------------------------------------------------- steps
    def _batch(self, temporal: bool) -> list[Sample]:
        w = self.cfg.window if temporal else 1
        # A window is aligned by its poses: without them the motion would be taken as zero.
        sources = [s for s in self.sources if s.has_poses] if temporal else self.sources
        samples = []
        while len(samples) < self.cfg.batch:
            src = sources[int(self.rng.integers(len(sources)))]
            frames, gt = src.window(w)
            if gt is None or not (np.asarray(gt) > 0).any():
                continue
            samples.append(make_sample(frames, gt, src.sparse, self.cfg.crop, self.rng,
                                       camera=self.cfg.camera_augment))
        return samples

    def train_step(self) -> dict:
        import torch
        from tsmap.depth.losses import stereo_loss

        cfg = self.cfg
        temporal = self.step >= int(cfg.single_fraction * cfg.steps) and cfg.window > 1
        samples = self._batch(temporal)
        left, right, gt, K, base, rel = _to_tensors(samples, self.device)
        amp = self.precision == "bf16"
        state = None
        if temporal:
            # Warm-up frames: eval mode, no gradient, only the state is kept.
            self.model.eval()
            with torch.no_grad(), torch.autocast(self.device.type, dtype=torch.bfloat16,
                                                 enabled=amp):
                for t in range(left.shape[0] - 1):
                    prev = None if t == 0 else rel[t - 1]
                    state = self.model(left[t], right[t], state=state, cur_from_prev=prev,
                                       K=K, baseline=base).state
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=amp):
            out = self.model(left[-1], right[-1], state=state,
                             cur_from_prev=rel[-1] if temporal else None, K=K, baseline=base,
                             intermediate=True)
        sparse = all(s.sparse for s in samples)
        loss, parts = stereo_loss([d.float() for d in out.disparities], out.stages, gt,
                                  sparse=sparse, max_disp=cfg.max_disp)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.clip))
        ramp = min(1.0, (self.step + 1) / cfg.warmup_steps) if cfg.warmup_steps > 0 else 1.0
        scheduled = [g["lr"] for g in self.opt.param_groups]
        for g in self.opt.param_groups:
            g["lr"] *= ramp
        self.opt.step()
        for g, lr in zip(self.opt.param_groups, scheduled, strict=True):
            g["lr"] = lr
        self.sched.step()
        self.step += 1
        with torch.no_grad():
            d = out.disparity.detach().float()
            mask = (gt > 0) & (gt < cfg.max_disp)
            epe = float((d - gt).abs()[mask].mean()) if mask.any() else math.nan
        return {"step": self.step, "phase": "temporal" if temporal else "single",
                "loss": parts["total"], "huber": parts["huber"], "offset": parts["offset"],
                "epe": epe, "lr": scheduled[0] * ramp, "grad_norm": grad_norm}

    # ---------------------------------------------------------------- validation
    def validate(self) -> dict:
        from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator
        from tsmap.depth.metrics import aggregate, disparity_metrics

        results: dict = {"step": self.step}
        self.model.eval()
        for mode in ("single", "temporal"):
            # Validation runs at the frames' own size (rounded up to a multiple of 32).
            # Disparity is scored, not confidence: no left-right pass.
            est = TemporalStereoEstimator(EstimatorConfig(mode=mode, device=self.device.type,
                                                          network_size=None,
                                                          precision=self.precision,
                                                          lr_check=False),
                                          model=self.model)
            per_set: dict[str, list] = {}
            for name, seq in self.val_sets:  # sequences of one name are pooled
                est.reset()
                per = per_set.setdefault(name, [])
                poses = seq.gt_poses()
                for i in range(len(seq)):
                    f = seq[i]
                    rel = (None if i == 0 or poses is None
                           else relative_pose(poses[i], poses[i - 1]))
                    d = est(f, rel)
                    if f.gt_disparity is not None:
                        per.append(disparity_metrics(d.disparity, f.gt_disparity,
                                                     pred_valid=d.valid,
                                                     occlusion=f.gt_occlusion))
            for name, per in per_set.items():
                if per:
                    for region, vals in aggregate(per).items():
                        for metric in ("epe", "d1", "bad3"):
                            results[f"{name}_{mode}_{region}_{metric}"] = vals[metric]
        self.model.train()
        return results

    # ------------------------------------------------------------------- files
    def save(self, final: bool = False) -> Path:
        import torch
        from tsmap.depth.checkpoint import save_checkpoint

        path = self.out / ("last.pt" if final else f"step_{self.step:06d}.pt")
        with atomic_path(path) as tmp:
            save_checkpoint(self.model, tmp, half=self.cfg.save_half)
        if not final:
            with atomic_path(self.out / "last.pt") as tmp:
                save_checkpoint(self.model, tmp, half=self.cfg.save_half)
        state = {"step": self.step, "optimizer": self.opt.state_dict(),
                 "scheduler": self.sched.state_dict(), "rng": self.rng.bit_generator.state,
                 "torch_rng": torch.get_rng_state(), "fp32_state_dict": self.model.state_dict()}
        with atomic_path(self.out / "trainer_state.pt") as tmp:
            torch.save(state, tmp)
        return path

    def restore(self) -> None:
        import torch

        path = self.out / "trainer_state.pt"
        if not path.is_file():
            raise ConfigError(f"{self.out}: no trainer_state.pt to resume from")
        state = torch.load(path, map_location=self.device, weights_only=False)
        self.model.load_state_dict(state["fp32_state_dict"])
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.step = int(state["step"])


def _append_csv(path: Path, row: dict) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _curve(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader((out / "train_log.csv").open()))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]

    def smooth(values, n=10):
        # Batches of a few crops make single values noisy: show a trailing mean over them.
        v = np.asarray(values, dtype=float)
        c = np.cumsum(np.insert(np.nan_to_num(v), 0, 0.0))
        k = np.minimum(np.arange(1, len(v) + 1), n)
        return (c[1:] - c[np.arange(len(v)) + 1 - k]) / k

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    loss = [float(r["loss"]) for r in rows]
    ax[0].plot(steps, loss, alpha=0.3, color="C0")
    ax[0].plot(steps, smooth(loss), color="C0", label="loss (trailing mean)")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_title("training loss")
    ax[0].legend(fontsize=7)
    epe = [float(r["epe"]) for r in rows]
    ax[1].plot(steps, epe, alpha=0.25, color="grey")
    ax[1].plot(steps, smooth(epe), color="grey", label="train EPE (trailing mean)")
    vpath = out / "val_log.csv"
    if vpath.is_file():
        vrows = list(csv.DictReader(vpath.open()))
        for key in vrows[0] if vrows else []:
            if key.endswith("_all_epe"):
                ax[1].plot([int(r["step"]) for r in vrows],
                           [float(r[key]) if r[key] not in ("", "nan") else np.nan
                            for r in vrows], "o-", label=key)
    ax[1].set_yscale("log")
    ax[1].set_xlabel("step")
    ax[1].set_title("EPE (px)")
    ax[1].legend(fontsize=7)
    with atomic_path(out / "curve.png") as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight", format="png")
    plt.close(fig)


def train(cfg: TrainConfig, out: Path, resume: bool = False, console=None) -> dict:
    """Run the schedule; returns the last validation results."""
    import yaml

    from .config import to_dict

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        from tsmap.core import OutputError

        raise OutputError(f"{out}: training folder exists and is not empty; pass --resume to "
                          "continue it or choose another --out")
    trainer = Trainer(cfg, out, console=console)
    if resume:
        trainer.restore()
    write_text(out / "train_config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False))
    t0 = time.perf_counter()
    last_val: dict = {}
    while trainer.step < cfg.steps:
        row = trainer.train_step()
        row["elapsed_s"] = round(time.perf_counter() - t0, 2)
        if trainer.step % cfg.log_every == 0 or trainer.step == 1:
            _append_csv(out / "train_log.csv", row)
            if console is not None:
                console.print(f"step {row['step']:6d} {row['phase']:8s} loss {row['loss']:.3f} "
                              f"epe {row['epe']:.2f} lr {row['lr']:.1e} "
                              f"({row['elapsed_s']:.0f} s)")
        if cfg.val_every and trainer.step % cfg.val_every == 0:
            last_val = trainer.validate()
            _append_csv(out / "val_log.csv", last_val)
        if cfg.ckpt_every and trainer.step % cfg.ckpt_every == 0:
            trainer.save()
            _curve(out)
    if not last_val or last_val.get("step") != trainer.step:
        last_val = trainer.validate()
        _append_csv(out / "val_log.csv", last_val)
    trainer.save(final=True)
    _curve(out)
    return last_val


__all__ = ["FrameCache", "TrainConfig", "Trainer", "default_cache_dir", "held_out_synthetic",
           "make_sample", "train"]
