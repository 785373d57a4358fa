"""Builders of tiny fake datasets on disk (KITTI raw, KITTI odometry, TartanAir, generic).

Each builder writes the layout the loader reads, with calibration chosen so tests can predict
poses and disparities by hand. Images are small random-texture PNGs.
"""

from __future__ import annotations

import math
from datetime import datetime, timedelta
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
REAL_DRIVE = SHARED_DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0009_sync"

# The fake KITTI rig: rectified pinhole, cam2 0.06 m left of cam0, baseline 0.5 m.
FX, CX, CY = 50.0, 32.0, 16.0
W, H = 64, 32
BASELINE = 0.5
CAM2_OFFSET = 0.06  # cam2 centre at x = -0.06 in rectified cam0 coordinates
# Velodyne axes (x forward, y left, z up) -> camera axes (x right, y down, z forward).
VELO_TO_CAM_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
VELO_TO_CAM_T = np.array([0.02, -0.08, -0.27])
IMU_TO_VELO_T = np.array([-0.81, 0.32, -0.80])
EARTH_R = 6378137.0
LAT0, LON0 = 49.0, 8.4


def write_image(path: Path, w: int = W, h: int = H, seed: int = 0) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)


def _fmt(values) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).ravel())


def kitti_p(offset_m: float, fx: float = FX) -> np.ndarray:
    """P_rect of a camera whose centre sits at x = offset_m in rectified cam0 coordinates."""
    return np.array([[fx, 0, CX, -fx * offset_m], [0, fx, CY, 0], [0, 0, 1, 0]], dtype=float)


STAMP_STEP_NS = 103_338_123
"""Fake frame period in nanoseconds (KITTI's is about 0.1034 s)."""


def kitti_stamp(date: str, i: int) -> str:
    """KITTI timestamp text of frame i: 13:08:24.967930880 plus i frame periods."""
    start = datetime(*(int(x) for x in date.split("_")), 13, 8, 24)
    ns = 967_930_880 + i * STAMP_STEP_NS
    t = start + timedelta(seconds=ns // 1_000_000_000)
    return f"{t:%Y-%m-%d %H:%M:%S}.{ns % 1_000_000_000:09d}"


def oxts_packet(lat, lon, alt=110.0, roll=0.0, pitch=0.0, yaw=0.0, vf=0.0) -> str:
    vals = [lat, lon, alt, roll, pitch, yaw, 0.0, 0.0, vf] + [0.0] * 16 + [4, 7, 4, 4, 0]
    return " ".join(repr(float(v)) for v in vals)


def mercator_lat_lon(east_m: float, north_m: float) -> tuple[float, float]:
    """Inverse of the devkit's Mercator projection around (LAT0, LON0): offsets in metres."""
    scale = math.cos(LAT0 * math.pi / 180)
    ty0 = scale * EARTH_R * math.log(math.tan((90 + LAT0) * math.pi / 360))
    lon = LON0 + east_m / (scale * EARTH_R) * 180 / math.pi
    lat = 2 * math.atan(math.exp((ty0 + north_m) / (scale * EARTH_R))) * 180 / math.pi - 90
    return lat, lon


def make_kitti_raw(root: Path, n: int = 3, numbers=None, *, date: str = "2011_09_26",
                   drive: str = "0001", camera: str = "color", oxts=None, velodyne=None,
                   timestamps_lines: int | None = None, r_rect=None,
                   cam_keys_skip=(), write_velo_calib: bool = True,
                   write_imu_calib: bool = True, gt: dict | None = None) -> Path:
    """A KITTI raw drive at ``root/<date>/<date>_drive_<drive>_sync``.

    numbers: frame file numbers (default 0..n-1); oxts: list of (east, north, yaw) per frame
    number or None; velodyne: {frame_number: Nx4 float32 points}; gt: synthetic-writer ``gt/``
    contents {"disparity": {k: HxW}, "occlusion": {k: HxW bool}, "dynamic": ..., "poses": Nx4x4}.
    """
    import cv2

    numbers = list(range(n)) if numbers is None else list(numbers)
    day = root / date
    path = day / f"{date}_drive_{drive}_sync"
    left, right = ("image_02", "image_03") if camera == "color" else ("image_00", "image_01")
    for k in numbers:
        write_image(path / left / "data" / f"{k:010d}.png", seed=k)
        write_image(path / right / "data" / f"{k:010d}.png", seed=1000 + k)
    lines = timestamps_lines if timestamps_lines is not None else max(numbers) + 1
    stamps = [kitti_stamp(date, i) for i in range(lines)]
    (path / left / "timestamps.txt").write_text("\n".join(stamps) + "\n")

    r_rect = np.eye(3) if r_rect is None else np.asarray(r_rect)
    keys = {
        "S_rect_00": [W, H], "S_rect_02": [W, H],
        "R_rect_00": r_rect.ravel(),
        "P_rect_00": kitti_p(0.0), "P_rect_01": kitti_p(BASELINE + 0.037),
        "P_rect_02": kitti_p(-CAM2_OFFSET), "P_rect_03": kitti_p(BASELINE - CAM2_OFFSET),
    }
    text = "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
    text += "".join(f"{k}: {_fmt(v)}\n" for k, v in keys.items() if k not in cam_keys_skip)
    day.mkdir(parents=True, exist_ok=True)
    (day / "calib_cam_to_cam.txt").write_text(text)
    if write_velo_calib:
        (day / "calib_velo_to_cam.txt").write_text(
            f"calib_time: 15-Mar-2012 11:37:16\nR: {_fmt(VELO_TO_CAM_R)}\n"
            f"T: {_fmt(VELO_TO_CAM_T)}\ndelta_f: 0 0\ndelta_c: 0 0\n")
    if write_imu_calib:
        (day / "calib_imu_to_velo.txt").write_text(
            f"calib_time: 25-May-2012 16:47:16\nR: {_fmt(np.eye(3))}\nT: {_fmt(IMU_TO_VELO_T)}\n")

    if oxts is not None:
        d = path / "oxts" / "data"
        d.mkdir(parents=True)
        for k, (east, north, yaw) in zip(numbers, oxts, strict=True):
            lat, lon = mercator_lat_lon(east, north)
            (d / f"{k:010d}.txt").write_text(oxts_packet(lat, lon, yaw=yaw) + "\n")
    if velodyne:
        d = path / "velodyne_points" / "data"
        d.mkdir(parents=True)
        for k, pts in velodyne.items():
            np.asarray(pts, dtype=np.float32).tofile(d / f"{k:010d}.bin")
    if gt:
        g = path / "gt"
        for key in ("disparity", "occlusion", "dynamic"):
            for k, img in (gt.get(key) or {}).items():
                (g / key).mkdir(parents=True, exist_ok=True)
                if key == "disparity":
                    arr = np.clip(np.round(np.asarray(img) * 256), 0, 65535).astype(np.uint16)
                else:
                    arr = np.where(np.asarray(img, dtype=bool), 255, 0).astype(np.uint8)
                assert cv2.imwrite(str(g / key / f"{k:06d}.png"), arr)
        if "poses" in gt:
            g.mkdir(parents=True, exist_ok=True)
            (g / "poses_kitti.txt").write_text(
                "".join(_fmt(T[:3, :]) + "\n" for T in gt["poses"]))
    return path


def velo_points_for_pixels(pixels_depths, rect_from_velo: np.ndarray,
                           cam_offset: float = -CAM2_OFFSET) -> np.ndarray:
    """Velodyne points that project to given (u, v, depth) in the camera at ``cam_offset``."""
    out = []
    for u, v, z in pixels_depths:
        x_cam = np.array([(u - CX) * z / FX, (v - CY) * z / FX, z])
        x_rect0 = x_cam + np.array([cam_offset, 0.0, 0.0])
        x_velo = np.linalg.inv(rect_from_velo) @ np.append(x_rect0, 1.0)
        out.append([*x_velo[:3], 0.5])
    return np.array(out, dtype=np.float32)


def fake_rect_from_velo(r_rect=None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = VELO_TO_CAM_R
    T[:3, 3] = VELO_TO_CAM_T
    R = np.eye(4)
    R[:3, :3] = np.eye(3) if r_rect is None else r_rect
    return R @ T


def make_kitti_odometry(root: Path, n: int = 3, seq: str = "00", *, camera: str = "color",
                        poses=None, times: bool = True, velodyne=None) -> Path:
    """``root/sequences/<seq>`` with calib.txt, times.txt, and ``root/poses/<seq>.txt``."""
    path = root / "sequences" / seq
    left, right = ("image_2", "image_3") if camera == "color" else ("image_0", "image_1")
    for k in range(n):
        write_image(path / left / f"{k:06d}.png", seed=k)
        write_image(path / right / f"{k:06d}.png", seed=500 + k)
    tr = np.hstack([VELO_TO_CAM_R, VELO_TO_CAM_T[:, None]])
    keys = {"P0": kitti_p(0.0), "P1": kitti_p(0.54), "P2": kitti_p(-CAM2_OFFSET),
            "P3": kitti_p(BASELINE - CAM2_OFFSET), "Tr": tr}
    path.mkdir(parents=True, exist_ok=True)
    (path / "calib.txt").write_text("".join(f"{k}: {_fmt(v)}\n" for k, v in keys.items()))
    if times:
        (path / "times.txt").write_text("".join(f"{0.103 * k:.6e}\n" for k in range(n)))
    if poses is not None:
        (root / "poses").mkdir(parents=True, exist_ok=True)
        (root / "poses" / f"{seq}.txt").write_text(
            "".join(_fmt(T[:3, :]) + "\n" for T in poses))
    if velodyne:
        (path / "velodyne").mkdir()
        for k, pts in velodyne.items():
            np.asarray(pts, dtype=np.float32).tofile(path / "velodyne" / f"{k:06d}.bin")
    return path


def make_tartanair(root: Path, n: int = 3, *, poses_ned=None, depth: float | None = 4.0,
                   w: int = 80, h: int = 60) -> Path:
    """A TartanAir trajectory folder; ``poses_ned``: list of (tx ty tz qx qy qz qw)."""
    path = root / "P001"
    for k in range(n):
        write_image(path / "image_left" / f"{k:06d}_left.png", w, h, seed=k)
        write_image(path / "image_right" / f"{k:06d}_right.png", w, h, seed=50 + k)
        if depth is not None:
            (path / "depth_left").mkdir(parents=True, exist_ok=True)
            np.save(path / "depth_left" / f"{k:06d}_left_depth.npy",
                    np.full((h, w), depth, dtype=np.float32))
    if poses_ned is not None:
        (path / "pose_left.txt").write_text(
            "".join(" ".join(f"{v:.9e}" for v in p) + "\n" for p in poses_ned))
    return path


def make_generic(root: Path, n: int = 3, *, calib: dict | None = None, poses=None,
                 timestamps=None, ext: str = ".png", w: int = 48, h: int = 32) -> Path:
    """``left/``, ``right/``, ``calib.yaml`` [+ poses.txt, timestamps.txt]."""
    import yaml

    path = root / "mystereo"
    for k in range(n):
        write_image(path / "left" / f"frame_{k:04d}{ext}", w, h, seed=k)
        write_image(path / "right" / f"frame_{k:04d}{ext}", w, h, seed=70 + k)
    calib = {"fx": 40.0, "fy": 41.0, "cx": 24.0, "cy": 16.0, "baseline": 0.12} if calib is None \
        else calib
    (path / "calib.yaml").write_text(yaml.safe_dump(calib))
    if poses is not None:
        (path / "poses.txt").write_text("".join(_fmt(T[:3, :]) + "\n" for T in poses))
    if timestamps is not None:
        (path / "timestamps.txt").write_text("".join(f"{t}\n" for t in timestamps))
    return path


@pytest.fixture
def fake() -> SimpleNamespace:
    """The builders and rig constants of this module, for tests to call."""
    return SimpleNamespace(
        make_kitti_raw=make_kitti_raw, make_kitti_odometry=make_kitti_odometry,
        make_tartanair=make_tartanair, make_generic=make_generic, write_image=write_image,
        velo_points_for_pixels=velo_points_for_pixels, fake_rect_from_velo=fake_rect_from_velo,
        mercator_lat_lon=mercator_lat_lon, kitti_p=kitti_p, FX=FX, CX=CX, CY=CY, W=W, H=H,
        BASELINE=BASELINE, CAM2_OFFSET=CAM2_OFFSET, STAMP_STEP_S=STAMP_STEP_NS * 1e-9,
    )


@pytest.fixture
def real_drive() -> Path:
    if not REAL_DRIVE.is_dir():
        pytest.skip(f"real KITTI drive not available at {REAL_DRIVE} (../shared/data absent)")
    return REAL_DRIVE


@pytest.fixture(autouse=True)
def _frame_cache_in_tmp(tmp_path_factory, monkeypatch):
    """Training tests cache rendered synthetic frames in a per-session temporary folder,
    never in the user's ~/.cache."""
    monkeypatch.setenv("TSMAP_CACHE", str(tmp_path_factory.getbasetemp() / "tsmap-cache"))
