"""TartanAir trajectories (``image_left/``, ``image_right/``, ``depth_left/``, ``pose_left.txt``).

TartanAir stores poses as ``tx ty tz qx qy qz qw`` of the left camera body in NED axes
(x forward, y right, z down); they are converted to camera axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import FrameError, SourceError, StereoCalib, StereoFrame
from tsmap.core.geometry import make_pose, rotation_from_quaternion

from .base import (
    NumberedFrameSequence,
    SequenceInfo,
    anchor_first,
    existing_folder,
    frame_number,
    list_stereo_images,
    read_rgb,
)

NED_FROM_CAM = make_pose(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
"""Camera axes in NED: cam x = NED y (right), cam y = NED z (down), cam z = NED x (forward)."""


@dataclass
class TartanAirConfig:
    """TartanAir's fixed pinhole pair (the published values) and the assumed frame rate."""

    fx: float = 320.0
    """Focal length in pixels (fx = fy)."""
    cx: float = 320.0
    """Principal point column."""
    cy: float = 240.0
    """Principal point row."""
    baseline_m: float = 0.25
    """Stereo baseline in metres."""
    fps: float = 10.0
    """Frame rate for timestamps (TartanAir ships none)."""


def ned_to_camera_poses(world_ned_from_body: np.ndarray) -> np.ndarray:
    """NED body poses (N x 4 x 4) -> world_from_cam in camera axes (N x 4 x 4).

    The world frame gets camera-like axes too, so a camera looking along NED x has identity
    rotation: world_from_cam = cam_from_ned @ T_ned @ ned_from_cam.
    """
    T = np.asarray(world_ned_from_body, dtype=np.float64)
    return NED_FROM_CAM.T[None] @ T @ NED_FROM_CAM[None]


def read_tartanair_poses(path: Path) -> np.ndarray:
    """``tx ty tz qx qy qz qw`` lines -> N x 4 x 4 world_ned_from_body."""
    out = []
    for n, line in enumerate(Path(path).read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            v = [float(x) for x in line.split()]
        except ValueError:
            raise SourceError(f"{path}: line {n} is not numbers (expected 7: tx ty tz qx qy qz "
                              "qw)") from None
        if len(v) != 7:
            raise SourceError(f"{path}: line {n} has {len(v)} numbers, expected 7 "
                              "(tx ty tz qx qy qz qw)")
        out.append(make_pose(rotation_from_quaternion(v[3:]), v[:3]))
    return np.array(out).reshape(-1, 4, 4)


class TartanAirSequence(NumberedFrameSequence):
    """A TartanAir trajectory folder as a rectified stereo sequence."""

    format = "tartanair"

    def __init__(self, path: str | Path, config: TartanAirConfig | None = None):
        self.config = config or TartanAirConfig()
        self.path = existing_folder(path, "TartanAir trajectory")
        left_dir, right_dir = self.path / "image_left", self.path / "image_right"
        self.left_files, self.right_files = list_stereo_images(
            left_dir, right_dir, "NNNNNN_left.png")
        if len(self.left_files) != len(self.right_files):
            raise SourceError(
                f"{self.path}: {len(self.left_files)} left images in image_left but "
                f"{len(self.right_files)} right images in image_right; a stereo pair needs both"
            )
        numbers = [frame_number(p) for p in self.left_files]
        for lf, rf, n in zip(self.left_files, self.right_files, numbers, strict=True):
            if n is None or frame_number(rf) != n:
                raise SourceError(f"{lf}: no right image with the same frame number in "
                                  f"{right_dir}")
        self.frame_numbers: list[int] = [int(n) for n in numbers]
        first = read_rgb(self.left_files[0], "left image")
        c = self.config
        self.calib = StereoCalib(fx=c.fx, fy=c.fx, cx=c.cx, cy=c.cy, baseline_m=c.baseline_m,
                                 width=first.shape[1], height=first.shape[0])
        self.depth_dir = self.path / "depth_left"
        self._poses = self._read_poses()

    def _read_poses(self) -> np.ndarray | None:
        f = self.path / "pose_left.txt"
        if not f.is_file():
            return None
        ned = read_tartanair_poses(f)
        need = max(self.frame_numbers)
        if need >= len(ned):
            raise SourceError(f"{f}: {len(ned)} poses but frame {need} needs line {need + 1}")
        return anchor_first(ned_to_camera_poses(ned[self.frame_numbers]))

    def _depth_file(self, index: int) -> Path:
        return self.depth_dir / f"{self.frame_numbers[index]:06d}_left_depth.npy"

    def __getitem__(self, index: int) -> StereoFrame:
        index, left, right = self._read_pair(index)
        disp = None
        df = self._depth_file(index)
        if df.is_file():
            try:
                depth = np.load(df).astype(np.float32)
            except (ValueError, OSError, EOFError) as err:
                raise FrameError(f"{df}: cannot read depth ({err})") from None
            if depth.shape != left.shape[:2]:
                raise FrameError(f"{df}: depth is {depth.shape[1]}x{depth.shape[0]} but the "
                                 f"image is {left.shape[1]}x{left.shape[0]}")
            disp = np.zeros_like(depth)
            ok = np.isfinite(depth) & (depth > 0)
            disp[ok] = np.float32(self.calib.fx_baseline) / depth[ok]
        return self._frame(index, left, right, disp)

    def info(self) -> SequenceInfo:
        from tsmap.core.geometry import path_length

        extras: dict = {}
        if self._poses is not None:
            extras["gt_path_length_m"] = path_length(self._poses)
        ts = self.timestamps()
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=self._poses is not None,
            gt_disparity_frames=[i for i in range(len(self)) if self._depth_file(i).is_file()],
            duration_s=float(ts[-1] - ts[0]) if len(ts) else 0.0, extras=extras,
        )
