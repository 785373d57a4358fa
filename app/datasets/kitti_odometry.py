"""KITTI odometry sequences (``<root>/sequences/NN`` with ``calib.txt``, ``times.txt``).

Ground truth poses come from ``<root>/poses/NN.txt`` (world_from_cam0, rectified cam0) when
present; sparse disparity from ``velodyne/NNNNNN.bin`` through ``Tr`` (velo -> cam0) when
the scans exist.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tsmap.core import FrameError, SourceError, StereoFrame
from tsmap.core.config import check_literals
from tsmap.core.geometry import invert

from .base import (
    ImagePairSequence,
    SequenceInfo,
    anchor_first,
    calib_from_projections,
    calib_value,
    existing_folder,
    image_size,
    list_stereo_images,
    pair_frame_numbers,
    read_calib_txt,
    read_poses_txt,
)
from .kitti_raw import HDL64_ELEVATION_DEG, camera_offset, lidar_disparity, read_velodyne_bin

# camera choice -> (left folder, right folder, left projection key, right projection key)
_CAMERAS = {
    "color": ("image_2", "image_3", "P2", "P3"),
    "gray": ("image_0", "image_1", "P0", "P1"),
}


@dataclass
class KittiOdometryConfig:
    """How to read a KITTI odometry sequence."""

    camera: Literal["auto", "color", "gray"] = "auto"
    """``color`` (image_2/image_3), ``gray`` (image_0/image_1) or ``auto`` (colour if present)."""
    velodyne_disparity: bool = True
    """Project the Velodyne scans (when ``velodyne/`` exists) as sparse ground-truth disparity."""
    min_lidar_depth_m: float = 0.5
    """LiDAR points closer than this (rectified camera z) are dropped."""
    fps: float = 10.0
    """Frame rate used for timestamps when ``times.txt`` is absent."""

    def __post_init__(self) -> None:
        check_literals(self)


class KittiOdometrySequence(ImagePairSequence):
    """A KITTI odometry sequence as a rectified stereo sequence."""

    format = "kitti_odometry"

    def __init__(self, path: str | Path, config: KittiOdometryConfig | None = None):
        self.config = config or KittiOdometryConfig()
        self.path = existing_folder(path, "KITTI odometry sequence")
        camera = self.config.camera
        if camera == "auto":
            camera = "color" if (self.path / "image_2").is_dir() else "gray"
        self.camera = camera
        left_name, right_name, p_left_key, p_right_key = _CAMERAS[camera]

        other = ("gray", "image_0") if camera == "color" else ("color", "image_2")
        self.left_files, self.right_files = list_stereo_images(
            self.path / left_name, self.path / right_name, "NNNNNN.png",
            (*other, self.path / other[1]))
        self.frame_numbers: list[int] = pair_frame_numbers(
            self.left_files, self.right_files, self.path, left_name, right_name,
            Path(right_name), "NNNNNN.png")

        self.calib_file = self.path / "calib.txt"
        cc = read_calib_txt(self.calib_file)
        self.P_left = calib_value(cc, p_left_key, 12, self.calib_file).reshape(3, 4)
        self.P_right = calib_value(cc, p_right_key, 12, self.calib_file).reshape(3, 4)
        w, h = image_size(self.left_files[0])
        self.calib = calib_from_projections(self.P_left, self.P_right, self.calib_file,
                                            (p_left_key, p_right_key), w, h)
        self.cam0_from_cam = camera_offset(self.P_left)

        self._velo_files: dict[int, Path] = {}
        self._cam0_from_velo: np.ndarray | None = None
        velo_dir = self.path / "velodyne"
        if self.config.velodyne_disparity and velo_dir.is_dir():
            for i, n in enumerate(self.frame_numbers):
                f = velo_dir / f"{n:06d}.bin"
                if f.is_file():
                    self._velo_files[i] = f
            if self._velo_files:
                tr = calib_value(cc, "Tr", 12, self.calib_file).reshape(3, 4)
                self._cam0_from_velo = np.vstack([tr, [0.0, 0.0, 0.0, 1.0]])

        self.poses_file = self.path.parent.parent / "poses" / f"{self.path.name}.txt"
        self._timestamps = self._read_timestamps()
        self._poses = self._read_poses()

    def _read_timestamps(self) -> np.ndarray:
        f = self.path / "times.txt"
        if not f.is_file():
            n = np.asarray(self.frame_numbers, dtype=np.float64)
            return (n - n[0]) / self.config.fps
        try:
            t = np.array([float(x) for x in f.read_text().split()], dtype=np.float64)
        except ValueError:
            raise SourceError(f"{f}: expected one number (seconds) a line") from None
        need = max(self.frame_numbers)
        if need >= len(t):
            raise SourceError(f"{f}: lists {len(t)} times but frame {need} needs line {need + 1}")
        t = t[self.frame_numbers]
        return t - t[0]

    def _read_poses(self) -> np.ndarray | None:
        if not self.poses_file.is_file():
            return None
        world_from_cam0 = read_poses_txt(self.poses_file)
        need = max(self.frame_numbers)
        if need >= len(world_from_cam0):
            raise SourceError(
                f"{self.poses_file}: {len(world_from_cam0)} poses but frame {need} needs line "
                f"{need + 1}"
            )
        return anchor_first(world_from_cam0[self.frame_numbers] @ self.cam0_from_cam)

    def __getitem__(self, index: int) -> StereoFrame:
        index, left, right = self._read_pair(index)
        disp = None
        if index in self._velo_files:
            disp = lidar_disparity(read_velodyne_bin(self._velo_files[index]),
                                   self._cam0_from_velo, self.P_left, self.calib.width,
                                   self.calib.height, self.calib.fx_baseline,
                                   self.config.min_lidar_depth_m)
        return StereoFrame(
            index=index, timestamp_s=float(self._timestamps[index]), left=left, right=right,
            calib=self.calib,
            gt_world_from_cam=None if self._poses is None else self._poses[index].copy(),
            gt_disparity=disp,
        )

    # ------------------------------------------------------------------------- LiDAR

    lidar_elevation_deg = HDL64_ELEVATION_DEG

    def lidar_frames(self) -> list[int]:
        """Positions of the frames that have a Velodyne scan (empty without one)."""
        return sorted(self._velo_files)

    @property
    def cam_from_lidar(self) -> np.ndarray:
        """Left (reference) camera from Velodyne: the camera offset of P_left after ``Tr``."""
        if self._cam0_from_velo is None:
            raise SourceError(f"{self.path}: no Velodyne scans (velodyne/NNNNNN.bin), so no Tr "
                              "was read")
        return invert(self.cam0_from_cam) @ self._cam0_from_velo

    def lidar_scan(self, index: int) -> np.ndarray:
        """The Velodyne scan of frame ``index`` in the sensor frame (N x 4: x, y, z,
        reflectance). The odometry benchmark's scans are already motion compensated."""
        f = self._velo_files.get(index)
        if f is None:
            where = (f"no velodyne/{self.frame_numbers[index]:06d}.bin"
                     if 0 <= index < len(self.frame_numbers) else f"frames are 0..{len(self) - 1}")
            raise FrameError(f"{self.path}: frame {index} has no Velodyne scan ({where})")
        return read_velodyne_bin(f)

    def info(self) -> SequenceInfo:
        from tsmap.core.geometry import path_length

        extras: dict = {"camera": self.camera, "velodyne_frames": len(self._velo_files)}
        if self._poses is not None:
            extras["gt_path_length_m"] = path_length(self._poses)
        ts = self._timestamps
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=self._poses is not None,
            gt_disparity_frames=sorted(self._velo_files),
            duration_s=float(ts[-1] - ts[0]) if len(ts) else 0.0, extras=extras,
        )
