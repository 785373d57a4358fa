"""TrainConfig, what ``tsmap train`` runs with, and its making from a YAML file and flags."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tsmap.core import ConfigError
from tsmap.core.config import check_literals
from tsmap.core.device import DeviceName


@dataclass
class TrainConfig:
    """Everything ``tsmap train`` needs; written to <out>/train_config.yaml."""

    network: Literal["full", "small", "tiny"] = "small"
    """Architecture (depth.types.TemporalStereoConfig.named)."""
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
    """Training crop (H, W), multiples of 32, at least 96 x 96."""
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
    """Windows per optimiser step."""
    steps: int = 1000
    """Optimiser steps of the whole run."""
    single_fraction: float = 0.5
    """Share of the steps trained single-pair before temporal windows start."""
    window: int = 4
    """Temporal window W (the last frame is supervised)."""
    lr: float = 1e-3
    """Learning rate of RMSprop before decay."""
    decay_at: tuple[float, ...] = (0.7, 0.9)
    """Fractions of ``steps`` where the learning rate is multiplied by 0.1."""
    warmup_steps: int = 0
    """Steps over which the learning rate ramps up linearly from lr / warmup_steps. RMSprop
    starts with an empty square average, so its first steps move every weight by ~10 lr
    whatever its gradient: from trained weights (``init``) that undoes them (docs/training.md
    has the measurement)."""
    clip: float = 0.1
    """Gradient-norm clipping."""
    max_disp: float = 192.0
    """Disparities (px) at or above this are left out of the loss and the training EPE."""
    log_every: int = 10
    """Steps between two rows of train_log.csv (step 1 is always logged)."""
    val_every: int = 250
    """Steps between two validations (0: only at the end)."""
    ckpt_every: int = 250
    """Steps between two checkpoints (0: only the final ``last.pt`` and trainer state)."""
    val_synthetic: int = 2
    """Held-out synthetic sequences (fixed seeds, never trained on) for validation."""
    val_frames: int = 8
    """Frames of each held-out synthetic sequence."""
    val_kitti: str | None = None
    """A KITTI raw drive for validation against Velodyne (frames with a scan)."""
    seed: int = 0
    """Seed of the sampling, the augmentation and the weights' initialisation."""
    device: DeviceName = "auto"
    """Where training runs: auto | cpu | cuda."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """bf16 autocast steps (fp32 master weights) or plain fp32; auto is bf16 on a CPU with
    AMX/AVX512-BF16 or a CUDA device with bf16, else fp32."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    save_half: bool = True
    """Store checkpoints in fp16 (half the size)."""
    camera_augment: bool = False
    """Also simulate a real camera per eye: colour gains (white balance), vignetting, optical
    and motion blur, sensor noise (see samples.camera_effects)."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name, value in (("steps", self.steps), ("batch", self.batch),
                            ("window", self.window)):
            if value <= 0:
                raise ConfigError.field(name, value, "a positive integer")
        if self.warmup_steps < 0:
            raise ConfigError.field("warmup_steps", self.warmup_steps, "an integer >= 0")
        if not 0.0 <= self.single_fraction <= 1.0:
            raise ConfigError.field("single_fraction", self.single_fraction,
                                    "a fraction in 0..1")
        h, w = self.crop
        if h % 32 or w % 32 or h < 96 or w < 96:
            raise ConfigError.field("crop", self.crop, "multiples of 32, at least 96x96")
        if self.teacher not in ("none", "sgbm") and not self.teacher.startswith("dir:"):
            raise ConfigError.field("teacher", self.teacher, "none, sgbm or dir:PATH")
        if not isinstance(self.model, dict):
            raise ConfigError.field("model", self.model, "a mapping of network fields")
        if self.synthetic_scenes < 0:
            raise ConfigError.field("synthetic_scenes", self.synthetic_scenes,
                                    "an integer >= 0")
        for name, value in (("val_every", self.val_every), ("ckpt_every", self.ckpt_every)):
            if value < 0:
                raise ConfigError.field(name, value, "an integer >= 0")
        if self.log_every <= 0:
            raise ConfigError.field("log_every", self.log_every, "a positive integer")
        if self.cache_max_gb <= 0 and not self.cache_off:
            raise ConfigError.field("cache_max_gb", self.cache_max_gb,
                                    "a positive size in GB (or cache_dir: none to switch "
                                    "the cache off)")

    @property
    def cache_off(self) -> bool:
        """``cache_dir: none``: every synthetic frame is rendered on the fly."""
        return self.cache_dir is not None and str(self.cache_dir).lower() == "none"


_FLAGS = ("network", "steps", "batch", "crop", "window", "single_fraction", "teacher",
          "device", "precision", "val_every", "ckpt_every")
"""The fields ``tsmap train`` sets from a flag of the same name: their errors name the flag."""


def build_train_config(*, config_file, network, data, teacher, steps, batch, crop, window,
                       single_fraction, lr, init, val_kitti, val_every, ckpt_every, seed,
                       device, precision: str = "auto") -> TrainConfig:
    """TrainConfig from the YAML file (when given) and the flags (flags win)."""
    from ..config import from_dict, load_yaml
    from ..synth import parse_size

    cfg = from_dict(TrainConfig, load_yaml(config_file)) if config_file else TrainConfig()
    try:
        h, w = parse_size(crop)
    except ConfigError:
        raise ConfigError(f"--crop {crop}: expected HxW, e.g. 192x448") from None
    if init is not None and not Path(init).is_file():
        from tsmap.core import WeightsError

        raise WeightsError(f"{init}: weights file not found")
    given = dict(network=network, steps=steps, batch=batch, crop=crop, window=window,
                 single_fraction=single_fraction, teacher=teacher, device=device,
                 precision=precision, val_every=val_every, ckpt_every=ckpt_every)
    try:
        return dataclasses.replace(
            cfg, network=network, data=list(data) if data else cfg.data, teacher=teacher,
            steps=steps, batch=batch, crop=(h, w), window=window,
            single_fraction=single_fraction, lr=lr, init=str(init) if init else cfg.init,
            val_kitti=val_kitti or cfg.val_kitti, val_every=val_every, ckpt_every=ckpt_every,
            seed=seed, device=device,
            precision=precision if precision != "auto" or not config_file else cfg.precision)
    except ConfigError as err:
        if err.key not in _FLAGS or err.expected is None:
            raise
        flag = "--" + err.key.replace("_", "-")
        raise ConfigError(f"{flag} {given[err.key]}: expected {err.expected}") from None
