"""SceneFlow sequences (Mayer et al., CVPR 2016): FlyingThings3D, Monkaa and Driving.

A sequence folder holds ``left/`` and ``right/`` images named by frame number (``0006.png``)
somewhere below a ``frames_cleanpass`` or ``frames_finalpass`` folder. Ground truth mirrors
that path with the pass folder replaced: ``disparity/.../left/0006.pfm`` and one
``camera_data/.../camera_data.txt`` per sequence.

Poses: each ``camera_data.txt`` block (``Frame N``, then ``L`` and ``R`` with 16 numbers,
a row-major 4x4) holds camera-to-world matrices (p_world = T p_cam, as the dataset page
states) in Blender's camera axes: x right, y up, looking along -z. The RAFT-3D SceneFlow
reader (princeton-vl/RAFT-3D, data_readers/sceneflow.py) does the same conversion as here,
a 180-degree turn about x to get x right, y down, z forward. The translations are in scene
units and the baseline is 1 unit, so depth = fx / disparity in the same units.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import FrameError, SourceError, StereoCalib, StereoFrame
from tsmap.core.geometry import make_pose, orthonormalize

from .base import (
    NumberedFrameSequence,
    SequenceInfo,
    anchor_first,
    existing_folder,
    frame_number,
    list_images,
    read_rgb,
)

log = logging.getLogger("tsmap.datasets")

PASS_DIRS = ("frames_cleanpass", "frames_finalpass")
"""Folder names that mark where a SceneFlow sequence path starts."""

BLENDER_FROM_CAM = make_pose(np.diag([1.0, -1.0, -1.0]))
"""Camera axes (x right, y down, z forward) in Blender camera axes (x right, y up, z back)."""

FX_DEFAULT = 1050.0
"""FlyingThings3D, Monkaa and Driving's 35 mm sequences (a 35 mm lens on 960 px)."""
FX_15MM = 450.0
"""Driving's 15 mm sequences."""


@dataclass
class SceneFlowConfig:
    """SceneFlow's fixed virtual rig (the published values) and the assumed frame rate."""

    fx: float | None = None
    """Focal length in pixels (fx = fy); None: 450 under a ``*15mm*`` folder, else 1050."""
    cx: float | None = None
    """Principal point column; None: the image centre, (W - 1) / 2 = 479.5 at 960 px."""
    cy: float | None = None
    """Principal point row; None: (H - 1) / 2 = 269.5 at 540 px."""
    baseline_m: float = 1.0
    """Stereo baseline in scene units (SceneFlow's scale is arbitrary; poses share it)."""
    fps: float = 10.0
    """Frame rate for timestamps (SceneFlow ships none)."""


def pass_dir_index(path: Path) -> int | None:
    """Position in ``path.parts`` of the nearest frames_cleanpass/finalpass folder, or None.

    Only folders strictly above ``path`` count; ``frames_cleanpass_webp`` (the WebP release)
    counts too.
    """
    parts = Path(path).absolute().parts
    for i in range(len(parts) - 2, -1, -1):
        if any(parts[i] == p or parts[i].startswith(p + "_") for p in PASS_DIRS):
            return i
    return None


def mirror_path(path: Path, folder: str) -> Path:
    """``path`` with its pass folder replaced by ``folder`` (disparity, camera_data)."""
    parts = list(Path(path).absolute().parts)
    i = pass_dir_index(path)
    if i is None:
        raise SourceError(f"{path}: not below a {' or '.join(PASS_DIRS)} folder")
    parts[i] = folder
    return Path(*parts)


_PFM_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+(\S+)\s")


def read_pfm(path: Path) -> np.ndarray:
    """A PFM image as HxW float32, rows top to bottom (first channel of a colour PFM)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise FrameError(f"{path}: cannot read PFM file ({err.strerror})") from None
    m = _PFM_HEADER.match(data[:256])
    if not m:
        raise FrameError(f"{path}: not a PFM file (expected 'Pf' or 'PF', then 'W H' and a "
                         "scale)")
    channels = 3 if m.group(1) == b"PF" else 1
    w, h = int(m.group(2)), int(m.group(3))
    try:
        scale = float(m.group(4))
    except ValueError:
        scale = 0.0
    if scale == 0.0 or not np.isfinite(scale) or w == 0 or h == 0:
        raise FrameError(f"{path}: bad PFM header (size {w}x{h}, scale "
                         f"{m.group(4).decode(errors='replace')}; expected a non-zero scale)")
    need = w * h * channels * 4
    have = len(data) - m.end()
    if have < need:
        raise FrameError(f"{path}: truncated PFM: {have} bytes of pixels, expected {need} "
                         f"for {w}x{h}x{channels} float32")
    # The sign of the scale gives the byte order: negative is little endian.
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    img = np.frombuffer(data, dtype=dtype, count=w * h * channels, offset=m.end())
    img = img.reshape(h, w, channels)[::-1, :, 0]  # PFM stores the bottom row first
    return np.ascontiguousarray(img, dtype=np.float32)


def read_camera_data(path: Path) -> dict[int, np.ndarray]:
    """``camera_data.txt`` -> {frame number: 4x4 camera-to-world of the left camera}.

    Matrices are as stored (Blender camera axes); rotations are snapped to the nearest
    rotation matrix since the file is text.
    """
    path = Path(path)
    out: dict[int, np.ndarray] = {}
    frame = None
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        words = line.split()
        if not words:
            continue
        if words[0] == "Frame":
            if len(words) != 2 or not words[1].isdigit():
                raise SourceError(f"{path}: line {n} is {line.strip()!r}, expected 'Frame N'")
            frame = int(words[1])
            continue
        if words[0] not in ("L", "R"):
            raise SourceError(f"{path}: line {n} starts with {words[0]!r}, expected Frame, L "
                              "or R")
        if frame is None:
            raise SourceError(f"{path}: line {n} has a camera before any 'Frame N' line")
        try:
            values = [float(x) for x in words[1:]]
        except ValueError:
            raise SourceError(f"{path}: line {n} is not numbers after {words[0]}") from None
        if len(values) != 16:
            raise SourceError(f"{path}: line {n} has {len(values)} numbers after {words[0]}, "
                              "expected 16 (a 4x4 matrix)")
        if words[0] == "L":  # the right camera is the left one moved by the baseline
            T = np.asarray(values, dtype=np.float64).reshape(4, 4)
            T[:3, :3] = orthonormalize(T[:3, :3])
            out[frame] = T
    return out


def blender_to_camera_poses(world_from_blender_cam: np.ndarray) -> np.ndarray:
    """Camera-to-world matrices in Blender camera axes (N x 4 x 4) -> world_from_cam."""
    T = np.asarray(world_from_blender_cam, dtype=np.float64)
    return T @ BLENDER_FROM_CAM[None]


def _by_frame(files: list[Path], folder: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for f in files:
        n = frame_number(f)
        if n is None:
            raise SourceError(f"{f}: file name is not a frame number (expected NNNN.png)")
        if n in out:
            raise SourceError(f"{f}: a second image of frame {n} in {folder} "
                              f"(also {out[n].name})")
        out[n] = f
    return out


class SceneFlowSequence(NumberedFrameSequence):
    """A SceneFlow sequence folder (``.../frames_cleanpass/.../left``) as a stereo sequence."""

    format = "sceneflow"

    def __init__(self, path: str | Path, config: SceneFlowConfig | None = None):
        self.config = config or SceneFlowConfig()
        self.path = existing_folder(path, "SceneFlow sequence")
        if pass_dir_index(self.path) is None:
            raise SourceError(f"{self.path}: a SceneFlow sequence must lie below a "
                              f"{' or '.join(PASS_DIRS)} folder")
        left_dir, right_dir = self.path / "left", self.path / "right"
        left = _by_frame(list_images(left_dir), left_dir)
        right = _by_frame(list_images(right_dir), right_dir)
        if not left:
            raise SourceError(f"{left_dir}: no images (expected NNNN.png)")
        for n, lf in left.items():
            if n not in right:
                raise SourceError(f"{right_dir / lf.name}: right image of frame {n} is missing "
                                  f"(the left one is {lf})")
        for n, rf in right.items():
            if n not in left:
                raise SourceError(f"{left_dir / rf.name}: left image of frame {n} is missing "
                                  f"(the right one is {rf})")
        self.frame_numbers: list[int] = sorted(left)
        self.left_files = [left[n] for n in self.frame_numbers]
        self.right_files = [right[n] for n in self.frame_numbers]
        self.disparity_dir = mirror_path(self.path, "disparity") / "left"
        self.camera_file = mirror_path(self.path, "camera_data") / "camera_data.txt"
        first = read_rgb(self.left_files[0], "left image")
        h, w = first.shape[:2]
        c = self.config
        fx = c.fx if c.fx is not None else self._focal_from_path()
        self.calib = StereoCalib(fx=fx, fy=fx, cx=(w - 1) / 2 if c.cx is None else c.cx,
                                 cy=(h - 1) / 2 if c.cy is None else c.cy,
                                 baseline_m=c.baseline_m, width=w, height=h)
        self._poses = self._read_poses()

    def _focal_from_path(self) -> float:
        # Driving renders each scene with a 15 mm and a 35 mm lens, named in the path.
        parts = self.path.absolute().parts[pass_dir_index(self.path) + 1:]
        return FX_15MM if any("15mm" in p for p in parts) else FX_DEFAULT

    def _read_poses(self) -> np.ndarray | None:
        f = self.camera_file
        if not f.is_file():
            return None
        cams = read_camera_data(f)
        for n, lf in zip(self.frame_numbers, self.left_files, strict=True):
            if n not in cams:
                # Some released sequences have fewer poses than images: their disparity is
                # still good ground truth, so the sequence opens without poses.
                log.warning("%s: no 'Frame %d' block for image %s; the sequence has no "
                            "ground-truth poses", f, n, lf.name)
                return None
        T = np.stack([cams[n] for n in self.frame_numbers])
        return anchor_first(blender_to_camera_poses(T))

    def _disparity_file(self, index: int) -> Path:
        return self.disparity_dir / f"{self.left_files[index].stem}.pfm"

    def __getitem__(self, index: int) -> StereoFrame:
        index, left, right = self._read_pair(index)
        disp = None
        df = self._disparity_file(index)
        if df.is_file():
            d = read_pfm(df)
            if d.shape != left.shape[:2]:
                raise FrameError(f"{df}: disparity is {d.shape[1]}x{d.shape[0]} but the image "
                                 f"is {left.shape[1]}x{left.shape[0]}")
            # SceneFlow's left disparities are positive; anything else carries no depth.
            disp = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
        return self._frame(index, left, right, disp)

    def info(self) -> SequenceInfo:
        from tsmap.core.geometry import path_length

        extras: dict = {"pass": self.path.absolute().parts[pass_dir_index(self.path)]}
        if self._poses is not None:
            extras["gt_path_length_m"] = path_length(self._poses)
        ts = self.timestamps()
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=self._poses is not None,
            gt_disparity_frames=[i for i in range(len(self)) if self._disparity_file(i).is_file()],
            duration_s=float(ts[-1] - ts[0]) if len(ts) else 0.0, extras=extras,
        )
