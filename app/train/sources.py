"""Where training windows come from: labelled (or teacher-labelled) sequences, the synthetic
world's scene pool, and the held-out synthetic streets validation scores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tsmap.core import ConfigError, StereoFrame

from .cache import FrameCache
from .config import TrainConfig


class SequenceSource:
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
        """The disparity the loss is taken against; None where the teacher has none."""
        if self.teacher == "none" or (self.teacher == "sgbm" and frame.gt_disparity is not None):
            return frame.gt_disparity
        if self.teacher == "sgbm":
            if self._sgbm is None:
                from tsmap.depth.sgbm import SgbmEstimator

                self._sgbm = SgbmEstimator()
            d = self._sgbm(frame)
            return np.where(d.valid, d.disparity, 0).astype(np.float32)
        # dir:PATH, the one teacher left (TrainConfig admits no other).
        from ..datasets.base import read_disparity_png

        path = Path(self.teacher[4:]) / f"{frame.index:06d}.png"
        return read_disparity_png(path) if path.is_file() else None

    def window(self, w: int) -> tuple[list[StereoFrame], np.ndarray | None]:
        """``w`` consecutive frames, oldest first, and the last one's label."""
        last = int(self.rng.choice(self.targets))
        first = max(0, last - w + 1)
        frames = [self.seq[i] for i in range(first, last + 1)]
        while len(frames) < w:  # too close to the start: repeat the first frame (no motion)
            frames.insert(0, frames[0])
        return frames, self.label(frames[-1])


class SyntheticSource:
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
        from ..datasets.synthetic import SyntheticConfig, make_synthetic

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
        """``w`` consecutive frames of a pool scene, oldest first, and the last one's
        ground-truth disparity."""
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


def training_sources(cfg: TrainConfig, rng: np.random.Generator,
                     cache: FrameCache) -> list[SequenceSource | SyntheticSource]:
    """One source per ``cfg.data`` entry, all drawing from ``rng``."""
    from ..datasets.detect import open_sequence

    out: list[SequenceSource | SyntheticSource] = []
    for i, spec in enumerate(cfg.data):
        if spec == "synthetic":
            out.append(SyntheticSource(cfg, rng, seed_base=10_000 * (i + 1), cache=cache))
        else:
            out.append(SequenceSource(open_sequence(spec), cfg.teacher, rng))
    if not out:
        raise ConfigError("--data: at least one training source is needed")
    if cfg.window > 1 and cfg.single_fraction < 1.0 and not any(s.has_poses for s in out):
        raise ConfigError("--data: temporal windows need ground-truth poses and no source "
                          "has them; train single pairs only with --single-fraction 1")
    return out


def held_out_synthetic(count: int, frames: int, size: tuple[int, int]) -> list:
    """The synthetic street sequences training validates on and never trains on."""
    from ..datasets.synthetic import SyntheticConfig, make_synthetic

    h, w = size
    # Seeds far from every training seed (training seeds are < 1e6 + 1e4 * n_sources).
    return [make_synthetic(SyntheticConfig(scene="street", frames=frames, height=h, width=w,
                                           seed=90_000_000 + k)) for k in range(count)]
