"""KITTI raw drives (``YYYY_MM_DD/YYYY_MM_DD_drive_NNNN_sync``, calibration in the date folder).

Ground truth: poses from OXTS (GPS/IMU) following the KITTI devkit, sparse disparity from the
Velodyne scans; a ``gt/`` folder in the drive (the synthetic writer's layout) takes precedence
over both.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

import numpy as np
from tsmap.core import CalibrationError, FrameError, SourceError, StereoFrame
from tsmap.core.config import check_literals
from tsmap.core.geometry import invert, make_pose, orthonormalize, path_length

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
    read_disparity_png,
    read_mask_png,
    read_poses_txt,
)

DRIVE_NAME = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})(_sync)?$")
"""A KITTI raw drive folder or name: date, drive number, optional ``_sync``."""

EARTH_RADIUS_M = 6378137.0
"""Earth radius the KITTI devkit uses for its Mercator projection of OXTS positions."""

HDL64_ELEVATION_DEG = (-24.8, 2.0)
"""Vertical field of view of KITTI's Velodyne HDL-64E (lowest and highest beam, degrees)."""

# camera choice -> (left folder, right folder, left projection key, right projection key,
# rectified size key)
_CAMERAS = {
    "color": ("image_02", "image_03", "P_rect_02", "P_rect_03", "S_rect_02"),
    "gray": ("image_00", "image_01", "P_rect_00", "P_rect_01", "S_rect_00"),
}


@dataclass
class KittiRawConfig:
    """How to read a KITTI raw drive."""

    camera: Literal["auto", "color", "gray"] = "color"
    """Which stereo pair: ``color`` (image_02/image_03), ``gray`` (image_00/image_01) or
    ``auto`` (colour when image_02/ exists, else grey)."""
    velodyne_disparity: bool = True
    """Project the Velodyne scans into the left image as sparse ground-truth disparity."""
    min_lidar_depth_m: float = 0.5
    """LiDAR points closer than this (rectified camera z) are dropped."""
    fps: float = 10.0
    """Frame rate used for timestamps when ``timestamps.txt`` is absent (KITTI records 10 Hz)."""

    def __post_init__(self) -> None:
        check_literals(self)


# ------------------------------------------------------------------------- shared pieces


def parse_kitti_timestamps(path: Path, allow_missing: bool = False
                           ) -> list[tuple[int, float] | None]:
    """KITTI ``YYYY-MM-DD HH:MM:SS.fffffffff`` lines as (whole seconds, fraction) pairs.

    Whole seconds and fraction are kept apart so nanosecond digits survive float64. With
    ``allow_missing`` a blank line (a dropped Velodyne sweep in real drives) gives None.
    """
    out: list[tuple[int, float] | None] = []
    lines = Path(path).read_text(errors="replace").splitlines()
    while lines and not lines[-1].strip() and not allow_missing:
        lines.pop()
    for n, line in enumerate(lines, start=1):
        if allow_missing and not line.strip():
            out.append(None)
            continue
        try:
            date, clock = line.split()
            hms, _, frac = clock.partition(".")
            dt = datetime.strptime(f"{date} {hms}", "%Y-%m-%d %H:%M:%S")
            whole = int(dt.replace(tzinfo=timezone.utc).timestamp())
            out.append((whole, float("0." + frac) if frac else 0.0))
        except ValueError:
            raise SourceError(
                f"{path}: line {n} is not a KITTI timestamp (YYYY-MM-DD HH:MM:SS.fff): {line!r}"
            ) from None
    return out


def oxts_world_from_imu(packets: np.ndarray) -> np.ndarray:
    """World_from_imu poses of OXTS packets (N x >=6: lat, lon, alt, roll, pitch, yaw).

    KITTI devkit convention: Mercator projection with the scale of the first packet's
    latitude, rotation Rz(yaw) Ry(pitch) Rx(roll). The world origin is arbitrary (far away).
    """
    pk = np.asarray(packets, dtype=np.float64)
    lat, lon, alt, roll, pitch, yaw = (pk[:, k] for k in range(6))
    scale = math.cos(lat[0] * math.pi / 180.0)
    tx = scale * EARTH_RADIUS_M * lon * math.pi / 180.0
    ty = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * math.pi / 360.0))
    out = np.tile(np.eye(4), (len(pk), 1, 1))
    for i in range(len(pk)):
        cr, sr = math.cos(roll[i]), math.sin(roll[i])
        cp, sp = math.cos(pitch[i]), math.sin(pitch[i])
        cy, sy = math.cos(yaw[i]), math.sin(yaw[i])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        out[i, :3, :3] = rz @ ry @ rx
        out[i, :3, 3] = (tx[i], ty[i], alt[i])
    return out


def read_velodyne_bin(path: Path) -> np.ndarray:
    """A Velodyne scan file: float32 (x, y, z, reflectance) records -> N x 4."""
    raw = np.fromfile(str(path), dtype=np.float32)
    if raw.size % 4:
        raise FrameError(f"{path}: Velodyne scan holds {raw.size} float32 values, not a whole "
                         "number of points (4 each: x, y, z, reflectance); truncated?")
    return raw.reshape(-1, 4)


def lidar_disparity(points_velo: np.ndarray, rect_from_velo: np.ndarray, P: np.ndarray,
                    width: int, height: int, fx_baseline: float,
                    min_depth_m: float = 0.5) -> np.ndarray:
    """Sparse disparity (HxW float32, 0 = unknown) of LiDAR points in a rectified camera.

    ``rect_from_velo`` takes points into the rectified reference camera whose coordinates the
    3x4 projection ``P`` expects; the third row of ``P`` gives the depth in the target camera.
    Where several points hit one pixel the nearest wins.
    """
    pts = np.asarray(points_velo, dtype=np.float64)[:, :3]
    X = pts @ rect_from_velo[:3, :3].T + rect_from_velo[:3, 3]
    proj = X @ P[:, :3].T + P[:, 3]
    z = proj[:, 2]
    keep = (X[:, 2] > min_depth_m) & (z > min_depth_m)
    proj, z = proj[keep], z[keep]
    u = np.round(proj[:, 0] / z).astype(np.int64)
    v = np.round(proj[:, 1] / z).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[inside], v[inside], z[inside]
    flat = np.zeros(width * height, dtype=np.float64)
    # Largest disparity = nearest point: the z-buffer.
    np.maximum.at(flat, v * width + u, fx_baseline / z)
    return flat.reshape(height, width).astype(np.float32)


def camera_offset(P: np.ndarray) -> np.ndarray:
    """rectcam0_from_cam of a rectified camera with projection ``P = K [I | t]``.

    The camera frame is rectified cam0 shifted by t = K^-1 P[:, 3], so its centre sits at -t
    (for KITTI's P_rect_02: x = -0.0598 m, 6 cm left of cam0). The common shortcut
    t_x = P[0,3]/fx (0.0622) ignores the small t_z KITTI's P_rect_02 carries; the full
    solve agrees with the unrectified T_02 extrinsics to 0.3 mm.
    """
    t = np.linalg.solve(np.asarray(P, dtype=np.float64)[:, :3], np.asarray(P)[:, 3])
    return make_pose(translation=-t)


def rt_to_pose(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """The 4x4 transform of a KITTI ``R:``/``T:`` calibration file.

    The files print 7 digits, so R is snapped to the nearest rotation: inverses stay exact and
    the first pose of a trajectory comes out as the identity.
    """
    R = orthonormalize(calib_value(calib, "R", 9, path).reshape(3, 3))
    T = calib_value(calib, "T", 3, path)
    return make_pose(R, T)


def _image_folder(drive: Path, name: str) -> Path:
    """``image_0X/data`` as in KITTI; a bare ``image_0X`` holding the images also works."""
    data = drive / name / "data"
    return data if data.is_dir() else drive / name


# ------------------------------------------------------------------------------ loader


class KittiRawSequence(ImagePairSequence):
    """A KITTI raw drive as a rectified stereo sequence (see module docstring)."""

    format = "kitti_raw"

    def __init__(self, path: str | Path, config: KittiRawConfig | None = None):
        self.config = config or KittiRawConfig()
        self.path = existing_folder(path, "KITTI raw drive")
        camera = self.config.camera
        if camera == "auto":
            camera = "gray" if not (self.path / "image_02").is_dir() and (
                self.path / "image_00").is_dir() else "color"
        self.camera = camera
        left_name, right_name, p_left_key, p_right_key, size_key = _CAMERAS[camera]
        self.calib_dir = self.path.parent

        # --- images: the frames are the images that exist, matched left/right by name.
        left_dir, right_dir = _image_folder(self.path, left_name), _image_folder(
            self.path, right_name)
        other = ("gray", "image_00") if camera == "color" else ("color", "image_02")
        self.left_files, self.right_files = list_stereo_images(
            left_dir, right_dir, f"{left_name}/data/NNNNNNNNNN.png",
            (*other, _image_folder(self.path, other[1])))
        self.frame_numbers: list[int] = pair_frame_numbers(
            self.left_files, self.right_files, self.path, left_name, right_name, right_dir,
            "NNNNNNNNNN.png")

        # --- calibration
        self.cam_to_cam_file = self.calib_dir / "calib_cam_to_cam.txt"
        cc = read_calib_txt(self.cam_to_cam_file)
        self.P_left = calib_value(cc, p_left_key, 12, self.cam_to_cam_file).reshape(3, 4)
        self.P_right = calib_value(cc, p_right_key, 12, self.cam_to_cam_file).reshape(3, 4)
        # One decode at open catches a calibration of another resolution before any frame
        # is skipped for it; a broken first image is left to __getitem__ (a FrameError the
        # pipeline can skip) when S_rect gives the size.
        try:
            w, h = image_size(self.left_files[0])
        except FrameError:
            if size_key not in cc:
                raise
            w = h = None
        if size_key in cc:
            cw, ch = (int(round(x)) for x in calib_value(cc, size_key, 2, self.cam_to_cam_file))
            if w is None:
                w, h = cw, ch
            elif (cw, ch) != (w, h):
                raise CalibrationError(
                    f"{self.cam_to_cam_file}: key {size_key} says {cw}x{ch} but "
                    f"{self.left_files[0]} is {w}x{h}"
                )
        self.calib = calib_from_projections(self.P_left, self.P_right, self.cam_to_cam_file,
                                            (p_left_key, p_right_key), w, h)
        self._cc = cc
        self.rectcam0_from_cam = camera_offset(self.P_left)

        # --- ground truth sources
        self.gt_dir = self.path / "gt"
        self._gt_poses_file = self.gt_dir / "poses_kitti.txt"
        self._gt_disp_dir = self.gt_dir / "disparity"
        self._has_gt_disp_dir = self._gt_disp_dir.is_dir()
        oxts_dir = self.path / "oxts" / "data"
        self._oxts_files = [oxts_dir / f"{n:010d}.txt" for n in self.frame_numbers]
        velo_dir = self.path / "velodyne_points" / "data"
        self._velo_files: dict[int, Path] = {}
        if self.config.velodyne_disparity and not self._has_gt_disp_dir and velo_dir.is_dir():
            for i, n in enumerate(self.frame_numbers):
                f = velo_dir / f"{n:010d}.bin"
                if f.is_file():
                    self._velo_files[i] = f
        self._use_oxts = (not self._gt_poses_file.is_file()) and oxts_dir.is_dir()
        # Needed calibration files are checked now, so a drive fails on open, not mid-run.
        self._rect_from_velo: np.ndarray | None = None
        self._imu_from_velo: np.ndarray | None = None
        if self._velo_files or self._use_oxts:
            self._rect_from_velo = self._read_rect_from_velo()
        if self._use_oxts:
            f = self.calib_dir / "calib_imu_to_velo.txt"
            self._imu_from_velo = invert(rt_to_pose(read_calib_txt(f), f))

        self._time_origin: tuple[int, float] | None = None
        self._timestamps = self._read_timestamps(left_name)
        self._sweeps: dict[int, tuple[float, float]] | None = None
        self._poses: np.ndarray | None = None
        self._poses_loaded = False
        self._oxts_missing = 0

    # ------------------------------------------------------------------ calibration pieces

    def _read_rect_from_velo(self) -> np.ndarray:
        """Rectified cam0 from Velodyne: R_rect_00 @ cam0_from_velo."""
        f = self.calib_dir / "calib_velo_to_cam.txt"
        cam0_from_velo = rt_to_pose(read_calib_txt(f), f)
        r_rect = orthonormalize(
            calib_value(self._cc, "R_rect_00", 9, self.cam_to_cam_file).reshape(3, 3))
        return make_pose(r_rect) @ cam0_from_velo

    def _read_timestamps(self, left_name: str) -> np.ndarray:
        ts_file = self.path / left_name / "timestamps.txt"
        if not ts_file.is_file():
            n = np.asarray(self.frame_numbers, dtype=np.float64)
            return (n - n[0]) / self.config.fps
        stamps = parse_kitti_timestamps(ts_file)
        need = max(self.frame_numbers)
        if need >= len(stamps):
            raise SourceError(
                f"{ts_file}: lists {len(stamps)} timestamps but image {need:010d} needs line "
                f"{need + 1}"
            )
        self._time_origin = stamps[self.frame_numbers[0]]
        w0, f0 = self._time_origin
        return np.array([(stamps[n][0] - w0) + (stamps[n][1] - f0) for n in self.frame_numbers])

    # -------------------------------------------------------------------------- protocol

    def gt_poses(self) -> np.ndarray | None:
        if not self._poses_loaded:
            self._poses = self._load_poses()
            self._poses_loaded = True
        return None if self._poses is None else self._poses.copy()

    def _load_poses(self) -> np.ndarray | None:
        if self._gt_poses_file.is_file():
            all_poses = read_poses_txt(self._gt_poses_file)
            need = max(self.frame_numbers)
            if need >= len(all_poses):
                raise SourceError(
                    f"{self._gt_poses_file}: {len(all_poses)} poses but frame {need} needs line "
                    f"{need + 1}"
                )
            return anchor_first(all_poses[self.frame_numbers])
        if not self._use_oxts:
            return None
        missing = [f for f in self._oxts_files if not f.is_file()]
        if missing:
            # Poses must exist for every frame; a partial OXTS folder gives none.
            self._oxts_missing = len(missing)
            return None
        packets = np.stack([self._read_oxts(f) for f in self._oxts_files])
        world_from_imu = oxts_world_from_imu(packets)
        imu_from_cam = (self._imu_from_velo @ invert(self._rect_from_velo)
                        @ self.rectcam0_from_cam)
        return anchor_first(world_from_imu @ imu_from_cam)

    @staticmethod
    def _read_oxts(path: Path) -> np.ndarray:
        try:
            vals = np.array([float(x) for x in path.read_text().split()], dtype=np.float64)
        except ValueError:
            raise SourceError(f"{path}: OXTS packet is not numbers (expected 30 separated by "
                              "spaces)") from None
        if vals.size < 6:
            raise SourceError(f"{path}: OXTS packet has {vals.size} numbers, expected 30")
        return vals[:6]

    def gt_disparity_frames(self) -> list[int]:
        """Positions of frames with ground-truth disparity (gt/disparity or a Velodyne scan)."""
        if self._has_gt_disp_dir:
            return [i for i, n in enumerate(self.frame_numbers)
                    if (self._gt_disp_dir / f"{n:06d}.png").is_file()]
        return sorted(self._velo_files)

    def __getitem__(self, index: int) -> StereoFrame:
        index, left, right = self._read_pair(index)
        n = self.frame_numbers[index]
        disp = occ = dyn = None
        if self._has_gt_disp_dir:
            f = self._gt_disp_dir / f"{n:06d}.png"
            disp = read_disparity_png(f) if f.is_file() else None
        elif index in self._velo_files:
            disp = self.velodyne_disparity(index)
        occ_f = self.gt_dir / "occlusion" / f"{n:06d}.png"
        dyn_f = self.gt_dir / "dynamic" / f"{n:06d}.png"
        if occ_f.is_file():
            occ = read_mask_png(occ_f)
        if dyn_f.is_file():
            dyn = read_mask_png(dyn_f)
        poses = self.gt_poses()
        return StereoFrame(
            index=index, timestamp_s=float(self._timestamps[index]), left=left, right=right,
            calib=self.calib, gt_world_from_cam=None if poses is None else poses[index],
            gt_disparity=disp, gt_occlusion=occ, gt_dynamic=dyn,
        )

    # ------------------------------------------------------------------------- LiDAR

    lidar_elevation_deg = HDL64_ELEVATION_DEG

    def lidar_frames(self) -> list[int]:
        """Positions of the frames that have a Velodyne scan (empty without one)."""
        return sorted(self._velo_files) if self._rect_from_velo is not None else []

    @property
    def cam_from_lidar(self) -> np.ndarray:
        """Left (reference) camera from Velodyne: rectified camera offset of P_left applied
        after R_rect_00 @ cam0_from_velo."""
        if self._rect_from_velo is None:
            raise SourceError(f"{self.path}: no Velodyne scans (velodyne_points/data/"
                              "NNNNNNNNNN.bin), so no LiDAR calibration was read")
        return invert(self.rectcam0_from_cam) @ self._rect_from_velo

    def lidar_scan(self, index: int) -> np.ndarray:
        """The Velodyne scan of frame ``index`` in the sensor frame (N x 4: x, y, z,
        reflectance; x forward, y left, z up), as recorded (not motion compensated)."""
        f = self._velo_files.get(index)
        if f is None:
            where = (f"no velodyne_points/data/{self.frame_numbers[index]:010d}.bin"
                     if 0 <= index < len(self.frame_numbers) else f"frames are 0..{len(self) - 1}")
            raise FrameError(f"{self.path}: frame {index} has no Velodyne scan ({where})")
        return read_velodyne_bin(f)

    def lidar_sweep(self, index: int) -> tuple[float, float] | None:
        """(start, end) time of frame ``index``'s Velodyne sweep, in the clock of
        :meth:`timestamps`, from ``velodyne_points/timestamps_start.txt`` and
        ``timestamps_end.txt``; None when those files (or the images' own) are absent."""
        if self._sweeps is None:
            self._sweeps = {}
            vdir = self.path / "velodyne_points"
            fs, fe = vdir / "timestamps_start.txt", vdir / "timestamps_end.txt"
            if self._time_origin is not None and fs.is_file() and fe.is_file():
                start = parse_kitti_timestamps(fs, allow_missing=True)
                end = parse_kitti_timestamps(fe, allow_missing=True)
                w0, f0 = self._time_origin
                for i in self._velo_files:
                    n = self.frame_numbers[i]
                    a = start[n] if n < len(start) else None
                    b = end[n] if n < len(end) else None
                    if a is not None and b is not None:
                        self._sweeps[i] = ((a[0] - w0) + (a[1] - f0), (b[0] - w0) + (b[1] - f0))
        return self._sweeps.get(index)

    def velodyne_disparity(self, index: int) -> np.ndarray | None:
        """Sparse disparity of frame ``index`` from its Velodyne scan (None without a scan)."""
        f = self._velo_files.get(index)
        if f is None:
            return None
        return lidar_disparity(read_velodyne_bin(f), self._rect_from_velo, self.P_left,
                               self.calib.width, self.calib.height, self.calib.fx_baseline,
                               self.config.min_lidar_depth_m)

    def info(self) -> SequenceInfo:
        poses = self.gt_poses()
        extras: dict = {}
        if poses is not None and self._use_oxts:
            extras["oxts_path_length_m"] = path_length(poses)
        if self._oxts_missing:
            extras["oxts_missing_packets"] = self._oxts_missing
        if not self._has_gt_disp_dir:
            extras["velodyne_frames"] = len(self._velo_files)
        extras["camera"] = self.camera
        ts = self._timestamps
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=poses is not None,
            gt_disparity_frames=self.gt_disparity_frames(),
            duration_s=float(ts[-1] - ts[0]) if len(ts) else 0.0, extras=extras,
        )
