"""A plain stereo folder: ``left/``, ``right/`` (images sorted by name) and ``calib.yaml``.

``calib.yaml``, rectified: fx, fy, cx, cy, baseline (metres) required; width, height (checked
against the images) and fps (default 10, for timestamps when ``timestamps.txt`` is absent)
optional. Unrectified: an OpenCV stereoCalibrate calibration, a pair of ROS camera_info files
or a Kalibr camchain (:mod:`.rectify`); the loader then rectifies every frame, and fps is
optional there too. Optional ``poses.txt`` (KITTI format, world_from_cam of the left camera,
rectified) and ``timestamps.txt`` (one number of seconds a line).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import CalibrationError, SourceError, StereoCalib

from .base import (
    ImagePairSequence,
    SequenceInfo,
    anchor_first,
    existing_folder,
    list_stereo_images,
    read_poses_txt,
    read_rgb,
)
from .rectify import Rectification, rectify
from .rig import is_opencv_storage, read_opencv_storage, rig_from_mapping


@dataclass
class GenericConfig:
    """How to read a generic stereo folder."""

    calib_file: str = "calib.yaml"
    """Calibration file name inside the folder."""


def read_calib_yaml(path: Path) -> dict:
    """The mapping in a calibration YAML file; CalibrationError naming it when unusable."""
    import yaml

    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file is missing (needs fx, fy, cx, cy, "
                               "baseline)")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise CalibrationError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a mapping with fx, fy, cx, cy, baseline "
                               f"(got {type(data).__name__})")
    return data


def _number(data: dict, key: str, path: Path, default: float | None = None) -> float:
    if key not in data or data[key] is None:
        if default is not None:
            return default
        raise CalibrationError(f"{path}: key {key} missing")
    try:
        return float(data[key])
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: key {key} is {data[key]!r}, expected a number") from None


def pinhole_calib(data: dict, path: Path, width: int, height: int, image: Path,
                  note: str = "") -> StereoCalib:
    """The rectified pair a calib.yaml's fx, fy, cx, cy and baseline give at the images'
    size; CalibrationError naming ``path`` when one is missing or off, or when its optional
    width x height is not that of ``image`` (``note`` says more of the image's size)."""
    fx, fy = _number(data, "fx", path), _number(data, "fy", path)
    cx, cy = _number(data, "cx", path), _number(data, "cy", path)
    baseline = _number(data, "baseline", path)
    if fx <= 0 or fy <= 0 or baseline <= 0:
        raise CalibrationError(f"{path}: fx, fy and baseline must be > 0 (got fx={fx}, "
                               f"fy={fy}, baseline={baseline})")
    cw = int(_number(data, "width", path, default=width))
    ch = int(_number(data, "height", path, default=height))
    if (cw, ch) != (width, height):
        raise CalibrationError(f"{path}: width x height {cw}x{ch} does not match {image} "
                               f"({width}x{height}{note})")
    return StereoCalib(fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=baseline, width=width,
                       height=height)


class GenericSequence(ImagePairSequence):
    """A ``left/`` + ``right/`` + ``calib.yaml`` folder as a rectified stereo sequence."""

    format = "generic"

    def __init__(self, path: str | Path, config: GenericConfig | None = None):
        self.config = config or GenericConfig()
        self.path = existing_folder(path, "stereo")
        self.left_files, self.right_files = list_stereo_images(
            self.path / "left", self.path / "right", "png/jpg")
        if len(self.left_files) != len(self.right_files):
            raise SourceError(
                f"{self.path}: {len(self.left_files)} left images in left/ but "
                f"{len(self.right_files)} right images in right/; a stereo pair needs both"
            )
        self.calib_file = self.path / self.config.calib_file
        self.rectification: Rectification | None = None
        """How raw frames are rectified (None: the folder holds rectified pairs)."""
        if self.calib_file.is_file() and is_opencv_storage(self.calib_file):
            self._open_unrectified(read_opencv_storage(self.calib_file))
        else:
            data = read_calib_yaml(self.calib_file)
            rig = rig_from_mapping(data, self.calib_file)
            if rig is None:
                self._open_rectified(data)
            else:
                self._open_unrectified(rig)
        self._timestamps = self._read_timestamps()
        self._poses = self._read_poses()

    def _open_rectified(self, data: dict) -> None:
        f = self.calib_file
        self.fps = _number(data, "fps", f, default=10.0)
        if self.fps <= 0:
            raise CalibrationError(f"{f}: key fps is {self.fps}, expected > 0")
        first = read_rgb(self.left_files[0], "left image")
        self.calib = pinhole_calib(data, f, first.shape[1], first.shape[0], self.left_files[0])

    def _open_unrectified(self, rig) -> None:
        self.fps = rig.fps if rig.fps is not None else 10.0
        first = read_rgb(self.left_files[0], "left image")
        rig.check_image_size(first.shape[1], first.shape[0], self.left_files[0])
        self.rectification = rectify(rig)
        self.calib = self.rectification.calib

    def _read_timestamps(self) -> np.ndarray:
        f = self.path / "timestamps.txt"
        if not f.is_file():
            return np.arange(len(self.left_files), dtype=np.float64) / self.fps
        try:
            t = np.array([float(x) for x in f.read_text().split()], dtype=np.float64)
        except ValueError:
            raise SourceError(f"{f}: expected one number (seconds) a line") from None
        if len(t) < len(self.left_files):
            raise SourceError(f"{f}: {len(t)} timestamps for {len(self.left_files)} frames; "
                              "expected one a frame")
        t = t[: len(self.left_files)]
        return t - t[0]

    def _read_poses(self) -> np.ndarray | None:
        f = self.path / "poses.txt"
        if not f.is_file():
            return None
        poses = read_poses_txt(f)
        if len(poses) < len(self.left_files):
            raise SourceError(f"{f}: {len(poses)} poses for {len(self.left_files)} frames; "
                              "expected one a frame")
        return anchor_first(poses[: len(self.left_files)])

    def info(self) -> SequenceInfo:
        ts = self._timestamps
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=self._poses is not None,
            gt_disparity_frames=[], duration_s=float(ts[-1] - ts[0]) if len(ts) else 0.0,
            extras={} if self.rectification is None else {
                "rectified": self.rectification.describe()},
        )
