"""The trainer: the network, its optimiser and schedule, one step, and its checkpoints."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from tsmap.core import ConfigError

from ..io import atomic_path
from .cache import FrameCache, default_cache_dir
from .config import TrainConfig
from .samples import Sample, make_sample, to_tensors
from .sources import training_sources
from .validation import evaluate, validation_sets

log = logging.getLogger("tsmap.train")


def build_model(cfg: TrainConfig):
    """The network to train: named or --init architecture with ``cfg.model`` applied."""
    from tsmap.depth.checkpoint import load_checkpoint
    from tsmap.depth.model import TemporalStereo
    from tsmap.depth.types import TemporalStereoConfig

    start = load_checkpoint(cfg.init) if cfg.init else None
    base = start.cfg if start is not None else TemporalStereoConfig.named(cfg.network)
    if not cfg.model:
        return start if start is not None else TemporalStereo(base)
    net_cfg = TemporalStereoConfig.from_dict({**base.to_dict(), **cfg.model})
    model = TemporalStereo(net_cfg)
    if start is not None:
        try:
            model.load_state_dict(start.state_dict(), strict=True)
        except RuntimeError as err:
            raise ConfigError(f"train config model {cfg.model}: changes tensor shapes of the "
                              f"--init weights {cfg.init} ({str(err).splitlines()[0]})") from err
    return model


def frame_cache(cfg: TrainConfig, console=None) -> FrameCache:
    """The cache of rendered synthetic frames ``cfg`` asks for; its one message (when it
    stops growing) goes to the log and to ``console``."""
    if cfg.cache_off:
        return FrameCache(None)
    root = Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir()

    def notify(msg: str) -> None:
        log.warning("%s", msg)
        if console is not None:
            console.print(f"[yellow]{msg}[/yellow]")

    return FrameCache(root, cfg.cache_max_gb, notify)


class Trainer:
    """The training loop's state and steps; see the package docstring for the recipe."""

    def __init__(self, cfg: TrainConfig, out: Path, console=None):
        import torch
        from tsmap.core.device import torch_device
        from tsmap.depth.precision import resolve_precision, to_channels_last

        self.cfg = cfg
        self.out = Path(out)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.device = torch_device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        """'fp32' or 'bf16' ('auto' resolved)."""
        self.model = to_channels_last(build_model(cfg).to(self.device))
        self.opt = torch.optim.RMSprop(self.model.parameters(), lr=cfg.lr)
        milestones = sorted({max(1, int(f * cfg.steps)) for f in cfg.decay_at})
        self.sched = torch.optim.lr_scheduler.MultiStepLR(self.opt, milestones, gamma=0.1)
        self.step = 0
        self.cache = frame_cache(cfg, console)
        self.sources = training_sources(cfg, self.rng, self.cache)
        self.val_sets = validation_sets(cfg, self.cache)
        # Only now: every check of the config and the data above leaves no folder behind.
        self.out.mkdir(parents=True, exist_ok=True)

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
        """One optimiser step; returns its train_log.csv row."""
        import torch
        from tsmap.depth.losses import stereo_loss

        cfg = self.cfg
        temporal = self.step >= int(cfg.single_fraction * cfg.steps) and cfg.window > 1
        samples = self._batch(temporal)
        left, right, gt, K, base, rel = to_tensors(samples, self.device)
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

    def evaluate(self) -> dict:
        """The validation sets' scores at this step (a val_log.csv row)."""
        results = {"step": self.step,
                   **evaluate(self.model, self.val_sets, self.device, self.precision)}
        self.model.train()
        return results

    def save(self, final: bool = False) -> Path:
        """``step_NNNNNN.pt`` (or, final, only ``last.pt``), ``last.pt`` and
        ``trainer_state.pt``, each written atomically; returns the checkpoint's path."""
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
        """Continue from ``trainer_state.pt``: weights, optimiser, schedule, RNGs and step."""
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
