"""The on-disk cache of rendered synthetic training frames.

Rendering a frame costs more CPU than a small network's step, so each rendered frame is stored
once and read back whenever a window needs it again (augmentation is drawn anew on every
read).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from tsmap.core import StereoFrame

log = logging.getLogger("tsmap.train")

CACHE_MIN_FREE_GB = 2.0
"""The frame cache stops growing when its disk has less than this free (GB)."""


def default_cache_dir() -> Path:
    """$TSMAP_CACHE/synthetic, or ~/.cache/tsmap/synthetic."""
    import os

    root = os.environ.get("TSMAP_CACHE") or str(Path.home() / ".cache" / "tsmap")
    return Path(root) / "synthetic"


def _renderer_digest() -> str:
    """SHA-1 over the synthetic renderer's source: every module of its package, so a change
    to any of them makes a new cache."""
    import hashlib

    from ..datasets import synthetic

    source = hashlib.sha1()
    for module in sorted(Path(synthetic.__file__).parent.glob("*.py")):
        source.update(module.name.encode() + b"\0" + module.read_bytes())
    return source.hexdigest()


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

        if self._renderer is None:
            self._renderer = _renderer_digest()
        fields = {k: v for k, v in dataclasses.asdict(config).items() if k != "threads"}
        digest = hashlib.sha1((json.dumps(fields, sort_keys=True, default=str)
                               + self._renderer).encode()).hexdigest()[:12]
        return (f"{config.scene}-seed{config.seed}-{config.height}x{config.width}-"
                f"n{config.frames}-{digest}")

    def wrap(self, seq):
        """``seq`` (a SyntheticSequence) read through this cache (as is without a root)."""
        return seq if self.root is None else CachedSequence(seq, self)

    def load(self, folder: Path, index: int) -> dict | None:
        """The arrays stored for frame ``index``; None when absent or unreadable."""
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
        """Keep frame ``index``'s arrays, unless the cache has stopped growing."""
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
            from ..io import write_bytes

            write_bytes(folder / f"{index:06d}.npz", data)
            self._size = self._used() + len(data)
        except OSError as err:
            self._stop(f"cannot be written ({err})")


class CachedSequence:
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
