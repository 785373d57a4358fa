"""The one protocol every dataset loader implements, and helpers loaders share."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from tsmap.core import FrameError, RangeError, StereoCalib, StereoFrame


@dataclass
class SequenceInfo:
    """What ``tsmap info`` prints about a sequence; cheap to compute (no image decoding)."""

    format: str
    """Layout name: kitti_raw, kitti_odometry, tartanair, generic, synthetic."""
    path: str
    """Folder (or name) the sequence was opened from."""
    frames: int
    """Number of stereo pairs."""
    width: int
    height: int
    calib: StereoCalib
    gt_poses: bool
    """Whether ground-truth poses exist for every frame."""
    gt_disparity_frames: list[int] = field(default_factory=list)
    """Indices of frames with ground-truth disparity (dense or sparse)."""
    duration_s: float = 0.0
    extras: dict = field(default_factory=dict)
    """Format-specific facts worth printing (e.g. OXTS path length)."""


@runtime_checkable
class StereoSequence(Protocol):
    """A rectified stereo video. Frames are addressed by position 0..len-1."""

    format: str
    calib: StereoCalib

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> StereoFrame:
        """Frame ``index``; raises FrameError naming the file when it cannot be read."""
        ...

    def info(self) -> SequenceInfo: ...

    def gt_poses(self) -> np.ndarray | None:
        """N x 4 x 4 world_from_cam of the left camera (first frame identity), or None."""
        ...

    def timestamps(self) -> np.ndarray:
        """N timestamps in seconds (from the start of the sequence)."""
        ...


def check_range(n_frames: int, start: int, count: int | None, source: str) -> range:
    """The frame positions [start, start + count) after checking them against the sequence."""
    if n_frames <= 0:
        raise RangeError(f"{source}: the sequence has no frames")
    if start < 0 or start >= n_frames:
        raise RangeError(f"--start {start} is outside {source}: valid range 0..{n_frames - 1}")
    if count is None:
        return range(start, n_frames)
    if count <= 0 or start + count > n_frames:
        raise RangeError(
            f"--frames {count} from --start {start} goes beyond {source}: "
            f"at most {n_frames - start} frames from there (sequence has {n_frames})"
        )
    return range(start, start + count)


def read_rgb(path: Path, what: str = "image") -> np.ndarray:
    """Read an image file as HxWx3 uint8 RGB (grey images are repeated to 3 channels)."""
    import cv2

    if not Path(path).is_file():
        raise FrameError(f"{path}: {what} file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise FrameError(f"{path}: cannot decode {what} (unreadable or truncated image file)")
    if img.dtype == np.uint16:
        img = (img / 257.0).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])


def check_pair(left: np.ndarray, right: np.ndarray, calib: StereoCalib, name: str) -> None:
    """Left/right must have the same size, and that size must match the calibration."""
    if left.shape != right.shape:
        raise FrameError(
            f"{name}: left image is {left.shape[1]}x{left.shape[0]} but right is "
            f"{right.shape[1]}x{right.shape[0]}; a rectified pair must have one size"
        )
    if (left.shape[1], left.shape[0]) != (calib.width, calib.height):
        raise FrameError(
            f"{name}: image is {left.shape[1]}x{left.shape[0]} but the calibration expects "
            f"{calib.width}x{calib.height}"
        )


def read_disparity_png(path: Path) -> np.ndarray:
    """KITTI-convention disparity PNG (uint16, value = disparity x 256, 0 = unknown)."""
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise FrameError(f"{path}: expected a single-channel uint16 disparity PNG")
    return d.astype(np.float32) / 256.0


def disparity_png_bytes(disparity: np.ndarray) -> np.ndarray:
    """uint16 image of a disparity map in the KITTI convention (x256, clipped, 0 = unknown)."""
    d = np.nan_to_num(np.asarray(disparity, dtype=np.float32), nan=0.0, posinf=0.0)
    return np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)
