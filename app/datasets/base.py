"""The one protocol every dataset loader implements, and helpers loaders share."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from tsmap.core import (
    CalibrationError,
    FrameError,
    RangeError,
    SourceError,
    StereoCalib,
    StereoFrame,
)
from tsmap.core.geometry import invert, orthonormalize

if TYPE_CHECKING:
    from .rectify import Rectification


@dataclass
class SequenceInfo:
    """What ``tsmap info`` prints about a sequence; cheap to compute (no image decoding)."""

    format: str
    """Layout name: kitti_raw, kitti_odometry, tartanair, sceneflow, generic, synthetic."""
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
    """A rectified stereo video. Frames are addressed by position 0..len-1. Loaders
    subclass :class:`SequenceBase`, which gives the optional parts their defaults."""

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

    # The optional parts, with defaults in SequenceBase:
    path: Path | None
    scene: Any
    lidar_elevation_deg: tuple[float, float] | None

    def prefetch(self, index: int) -> None: ...

    def lidar_frames(self) -> list[int]: ...

    def lidar_scan(self, position: int) -> np.ndarray: ...

    def lidar_sweep(self, position: int) -> tuple[float, float] | None: ...

    def visible_surface_samples(self, frames=None, stride: int = 4,
                                max_depth: float | None = None) -> np.ndarray | None: ...

    def run_files(self) -> dict[str, str]: ...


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
    check_pair_size(left, right, (calib.width, calib.height), name)


def check_pair_size(left: np.ndarray, right: np.ndarray, size: tuple[int, int],
                    name: str) -> None:
    """Left/right must have the same size, and that size must be ``size`` (width, height)."""
    if left.shape != right.shape:
        raise FrameError(
            f"{name}: left image is {left.shape[1]}x{left.shape[0]} but right is "
            f"{right.shape[1]}x{right.shape[0]}; a rectified pair must have one size"
        )
    if (left.shape[1], left.shape[0]) != tuple(size):
        raise FrameError(
            f"{name}: image is {left.shape[1]}x{left.shape[0]} but the calibration expects "
            f"{size[0]}x{size[1]}"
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


# ------------------------------------------------------- text formats the loaders share
# KITTI-style "key: numbers" calibration files, KITTI pose files, numbered image folders.

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".webp")


def read_calib_txt(path: Path) -> dict[str, np.ndarray]:
    """``key: n1 n2 ...`` lines of a KITTI calibration file as float64 arrays.

    Lines whose values are not numbers (``calib_time: 09-Jan-2012 ...``) are skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file is missing")
    out: dict[str, np.ndarray] = {}
    for line in path.read_text(errors="replace").splitlines():
        key, sep, rest = line.partition(":")
        if not sep or not key.strip():
            continue
        try:
            values = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            continue
        out[key.strip()] = values
    return out


def calib_value(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    """``calib[key]`` checked to hold ``size`` numbers; CalibrationError naming file and key."""
    if key not in calib:
        raise CalibrationError(f"{path}: key {key} missing")
    v = calib[key]
    if v.size != size:
        raise CalibrationError(f"{path}: key {key} has {v.size} numbers, expected {size}")
    return v


def read_poses_txt(path: Path) -> np.ndarray:
    """KITTI pose file: 12 numbers a line (row-major 3x4 world_from_cam) -> N x 4 x 4.

    Rotations are snapped to the nearest rotation matrix (text files carry few digits).
    """
    path = Path(path)
    rows = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = [float(x) for x in line.split()]
        except ValueError as err:
            raise SourceError(f"{path}: line {n} is not numbers ({err}); expected 12 (3x4 "
                              "pose)") from None
        if len(vals) != 12:
            raise SourceError(f"{path}: line {n} has {len(vals)} numbers, expected 12 (3x4 pose)")
        rows.append(vals)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
        for T in poses:
            T[:3, :3] = orthonormalize(T[:3, :3])
    return poses


def anchor_first(world_from_cam: np.ndarray) -> np.ndarray:
    """Re-express a trajectory so its first pose is the identity: inv(T_0) @ T_i."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    if len(T) == 0:
        return T.copy()
    return invert(T[0])[None] @ T


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder sorted by name (hidden files skipped)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(
        p for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()
    )


def existing_folder(path: str | Path, what: str) -> Path:
    """``path`` as a Path; SourceError when it is not a folder (``what`` names the layout)."""
    path = Path(path)
    if not path.is_dir():
        raise SourceError(f"{path}: {what} folder does not exist")
    return path


def list_stereo_images(left_dir: Path, right_dir: Path, expected: str,
                       other_camera: tuple[str, str, Path] | None = None
                       ) -> tuple[list[Path], list[Path]]:
    """Image files of both eyes; SourceError naming ``left_dir`` when it holds none.

    ``other_camera`` (its choice, its folder's name, its left folder) adds a hint to choose it
    when that folder holds images: a drive downloaded with the other camera only.
    """
    left, right = list_images(left_dir), list_images(right_dir)
    if not left:
        hint = ""
        if other_camera is not None and list_images(other_camera[2]):
            hint = f"; {other_camera[1]}/ exists: choose camera {other_camera[0]}"
        raise SourceError(f"{left_dir}: no images (expected {expected}){hint}")
    return left, right


def frame_number(path: Path) -> int | None:
    """The frame number in a file name (``0000000042.png``, ``000042_left.png``) or None."""
    import re

    m = re.match(r"^(\d+)", Path(path).stem)
    return int(m.group(1)) if m else None


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, decoding it once; FrameError naming it when unreadable."""
    img = read_rgb(path)
    return img.shape[1], img.shape[0]


def read_mask_png(path: Path) -> np.ndarray:
    """A 0/255 uint8 mask PNG as HxW bool."""
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None or m.ndim != 2:
        raise FrameError(f"{path}: expected a single-channel 0/255 mask PNG")
    return m > 127


def pair_frame_numbers(left_files: list[Path], right_files: list[Path], where: Path,
                       left_name: str, right_name: str, right_dir: Path,
                       pattern: str) -> list[int]:
    """Frame numbers of a listed stereo pair after checking both sides agree file by file."""
    if len(left_files) != len(right_files):
        raise SourceError(
            f"{where}: {len(left_files)} left images in {left_name} but "
            f"{len(right_files)} right images in {right_name}; a stereo pair needs both"
        )
    for lf, rf in zip(left_files, right_files, strict=True):
        if lf.stem != rf.stem:
            raise SourceError(f"{lf}: no right image of the same name in {right_dir}")
    numbers = [frame_number(p) for p in left_files]
    if any(n is None for n in numbers):
        bad = left_files[numbers.index(None)]
        raise SourceError(f"{bad}: file name is not a frame number ({pattern})")
    return [int(n) for n in numbers]


def calib_from_projections(P_left: np.ndarray, P_right: np.ndarray, path: Path,
                           keys: tuple[str, str], width: int, height: int) -> StereoCalib:
    """Rectified StereoCalib from the 3x4 projections of the left and right cameras.

    The baseline is (P_left[0,3] - P_right[0,3]) / fx, positive when the right camera is to
    the right of the left one; errors name the calibration file and the keys.
    """
    fx = float(P_left[0, 0])
    if fx <= 0:
        raise CalibrationError(f"{path}: key {keys[0]} has fx {fx:g}, expected > 0")
    baseline = (P_left[0, 3] - P_right[0, 3]) / fx
    if baseline <= 0:
        raise CalibrationError(
            f"{path}: {keys[0]}/{keys[1]} give baseline {baseline:.4f} m; expected the right "
            "camera to the right of the left (> 0)"
        )
    return StereoCalib(fx=fx, fy=float(P_left[1, 1]), cx=float(P_left[0, 2]),
                       cy=float(P_left[1, 2]), baseline_m=float(baseline), width=int(width),
                       height=int(height))


class SequenceBase:
    """Defaults of a sequence's optional parts, for loaders that lack them: no read-ahead,
    no LiDAR, no exact scene."""

    path: Path | None = None
    """The folder the sequence was read from (None: made in memory)."""
    scene = None
    """The exact scene geometry (the synthetic world's SyntheticScene), or None."""
    lidar_elevation_deg: tuple[float, float] | None = None
    """The LiDAR's vertical field of view (deg), where the loader knows its sensor."""

    def prefetch(self, index: int) -> None:
        """Start reading frame ``index`` ahead of time, where the loader can (it cannot)."""

    def lidar_frames(self) -> list[int]:
        """Sequence positions that have a LiDAR scan (none)."""
        return []

    def lidar_scan(self, position: int) -> np.ndarray:
        """The scan of ``position`` (N x 4 in the LiDAR's frame); only for lidar_frames()."""
        raise SourceError(f"{self.path or 'this source'}: has no LiDAR scans")

    def lidar_sweep(self, position: int) -> tuple[float, float] | None:
        """(start, end) time of the scan's sweep (s), where the loader knows it (it does not)."""
        return None

    def visible_surface_samples(self, frames=None, stride: int = 4,
                                max_depth: float | None = None) -> np.ndarray | None:
        """Exact points on the static surfaces the left camera saw, where the source can
        render them (None: derive them from the ground-truth disparity)."""
        return None

    def run_files(self) -> dict[str, str]:
        """Files the source adds to a run folder, name -> text (none): what a run needs to
        say about its input beyond the config, such as a rectification the loader made."""
        return {}


_READER = None
"""The background image reader of :meth:`ImagePairSequence.prefetch`."""


class ImagePairSequence(SequenceBase):
    """What every file-backed loader shares: a list of left/right image files (same length,
    matched by name), the sequence protocol's length and iteration, and reading one pair.

    Subclasses set ``path``, ``calib``, ``left_files`` and ``right_files``, and ``_timestamps``
    (N seconds) and ``_poses`` (N x 4 x 4 world_from_cam, first frame at identity, or None)
    unless they override :meth:`timestamps` and :meth:`gt_poses`.
    """

    path: Path
    calib: StereoCalib
    left_files: list[Path]
    right_files: list[Path]
    _timestamps: np.ndarray
    _poses: np.ndarray | None = None
    rectification: Rectification | None = None
    """How each raw pair is remapped (a loader of an unrectified rig sets it), or None."""

    def __len__(self) -> int:
        return len(self.left_files)

    def timestamps(self) -> np.ndarray:
        return self._timestamps.copy()

    def gt_poses(self) -> np.ndarray | None:
        return None if self._poses is None else self._poses.copy()

    def __getitem__(self, index: int) -> StereoFrame:
        index, left, right = self._read_pair(index)
        return StereoFrame(
            index=index, timestamp_s=float(self._timestamps[index]), left=left, right=right,
            calib=self.calib,
            gt_world_from_cam=None if self._poses is None else self._poses[index].copy(),
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def _read_pair(self, index) -> tuple[int, np.ndarray, np.ndarray]:
        """(index as int, left RGB, right RGB) after checking the index and the pair; the
        pair :meth:`prefetch` started, if it is this one."""
        if not isinstance(index, (int, np.integer)) or not 0 <= index < len(self):
            raise IndexError(f"{self.path}: frame {index} out of range 0..{len(self) - 1}")
        index = int(index)
        ahead = self.__dict__.pop("_ahead", None)
        if ahead is not None and ahead[0] == index:
            return index, *ahead[1].result()
        return index, *self._read_files(index)

    def _read_files(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        lf = self.left_files[index]
        left = read_rgb(lf, "left image")
        right = read_rgb(self.right_files[index], "right image")
        name = f"{self.path.name} frame {index} ({lf.name})"
        if self.rectification is None:
            check_pair(left, right, self.calib, name)
            return left, right
        check_pair_size(left, right, self.rectification.rig.left.size, name)
        return self.rectification.remap(left, right)

    def run_files(self) -> dict[str, str]:
        """``rectified_calib.yaml`` where the loader rectifies: the pair every frame was
        remapped to."""
        if self.rectification is None:
            return {}
        return {"rectified_calib.yaml": self.rectification.to_yaml()}

    def prefetch(self, index: int) -> None:
        """Start reading pair ``index`` in a background thread, for the next
        ``self[index]`` (one pair ahead: a later call replaces it). The image decoders
        release the GIL, so the reading overlaps whatever the caller does meanwhile; its
        errors surface when the frame is asked for."""
        global _READER
        if not 0 <= int(index) < len(self):
            return
        if _READER is None:
            from concurrent.futures import ThreadPoolExecutor

            # One reader thread for the process, whatever the number of sequences opened
            # (`tsmap batch` maps one drive after another).
            _READER = ThreadPoolExecutor(1, thread_name_prefix="tsmap-read")
        self._ahead = (int(index), _READER.submit(self._read_files, int(index)))


class NumberedFrameSequence(ImagePairSequence):
    """A file-backed sequence whose frames carry numbers but no timestamps (TartanAir,
    SceneFlow): time comes from the numbers and ``config.fps``; poses, when the dataset has
    them, sit in ``_poses`` (N x 4 x 4 world_from_cam, first frame at identity)."""

    frame_numbers: list[int]
    config: Any

    def timestamps(self) -> np.ndarray:
        n = np.asarray(self.frame_numbers, dtype=np.float64)
        return (n - n[0]) / self.config.fps

    def _frame(self, index: int, left: np.ndarray, right: np.ndarray,
               disparity: np.ndarray | None) -> StereoFrame:
        return StereoFrame(
            index=index, timestamp_s=float(self.timestamps()[index]), left=left, right=right,
            calib=self.calib,
            gt_world_from_cam=None if self._poses is None else self._poses[index].copy(),
            gt_disparity=disparity,
        )
