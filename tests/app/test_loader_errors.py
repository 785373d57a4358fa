"""Every user-facing error of the loaders: its class, and one line naming the file (or the
folder, the key, the value) and what was expected. Bad inputs are built in tmp_path from the
fake-dataset builders of conftest.py and then broken the way real files break (cut short,
garbled, missing lines). The errors the other loader tests already reach are not repeated."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from tsmap.app.datasets.base import (
    calib_from_projections,
    calib_value,
    check_pair,
    check_range,
    pair_frame_numbers,
    read_disparity_png,
    read_mask_png,
    read_poses_txt,
    read_rgb,
)
from tsmap.app.datasets.detect import find_drive
from tsmap.app.datasets.generic import GenericSequence
from tsmap.app.datasets.kitti_odometry import KittiOdometryConfig, KittiOdometrySequence
from tsmap.app.datasets.kitti_raw import KittiRawSequence, parse_kitti_timestamps
from tsmap.app.datasets.sceneflow import SceneFlowSequence, mirror_path, read_pfm
from tsmap.app.datasets.tartanair import TartanAirSequence
from tsmap.core import (
    CalibrationError,
    ConfigError,
    FrameError,
    RangeError,
    SourceError,
    StereoCalib,
)


@contextlib.contextmanager
def one_line(error: type[Exception], names: Path | str, *expected: str):
    """The block raises ``error`` (exactly that class or a subclass) with a one-line message
    that names ``names`` and holds every ``expected`` text."""
    with pytest.raises(error) as info:
        yield
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert str(names) in msg, msg
    for text in expected:
        assert text in msg, msg


# ----------------------------------------------------------------------------- KITTI raw


def test_kitti_raw_missing_folder(tmp_path):
    missing = tmp_path / "2011_09_26_drive_0001_sync"
    with one_line(SourceError, missing, "KITTI raw drive folder does not exist"):
        KittiRawSequence(missing)


def test_truncated_velodyne_scan(tmp_path, fake):
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    drive = fake.make_kitti_raw(tmp_path, n=2, velodyne={1: pts})
    scan = drive / "velodyne_points" / "data" / "0000000001.bin"
    scan.write_bytes(scan.read_bytes()[:-6])  # a copy cut short mid-point
    seq = KittiRawSequence(drive)
    with one_line(FrameError, scan, "38 float32 values", "4 each: x, y, z, reflectance"):
        seq[1]
    with one_line(FrameError, scan, "not a whole number of points"):
        seq.lidar_scan(1)


def test_lidar_parts_of_a_drive_without_scans(tmp_path, fake):
    pts = np.arange(8, dtype=np.float32).reshape(2, 4)
    seq = KittiRawSequence(fake.make_kitti_raw(tmp_path / "a", n=2))
    with one_line(SourceError, seq.path, "no Velodyne scans", "velodyne_points/data/"):
        _ = seq.cam_from_lidar
    seq = KittiRawSequence(fake.make_kitti_raw(tmp_path / "b", n=2, velodyne={1: pts}))
    with one_line(FrameError, seq.path, "frame 0 has no Velodyne scan",
                  "no velodyne_points/data/0000000000.bin"):
        seq.lidar_scan(0)
    with one_line(FrameError, seq.path, "frame 5 has no Velodyne scan", "frames are 0..1"):
        seq.lidar_scan(5)


def _oxts_drive(tmp_path, fake):
    return fake.make_kitti_raw(tmp_path, n=3, oxts=[(0.0, 0.0, 0.0), (1.0, 0.0, 0.0),
                                                    (2.0, 0.0, 0.0)])


def test_oxts_packet_cut_short(tmp_path, fake):
    drive = _oxts_drive(tmp_path, fake)
    packet = drive / "oxts" / "data" / "0000000001.txt"
    packet.write_text(" ".join(packet.read_text().split()[:4]) + "\n")
    with one_line(SourceError, packet, "OXTS packet has 4 numbers, expected 30"):
        KittiRawSequence(drive).gt_poses()


def test_oxts_packet_not_numbers(tmp_path, fake):
    drive = _oxts_drive(tmp_path, fake)
    packet = drive / "oxts" / "data" / "0000000002.txt"
    values = packet.read_text().split()
    values[3] = "0.0.1"  # a garbled field
    packet.write_text(" ".join(values) + "\n")
    with one_line(SourceError, packet, "OXTS packet is not numbers", "expected 30"):
        KittiRawSequence(drive).gt_poses()


def test_bad_timestamp_line(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3)
    stamps = drive / "image_02" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    lines[1] = lines[1].replace(" ", "T")  # ISO style: not KITTI's date, space, time
    stamps.write_text("\n".join(lines) + "\n")
    with one_line(SourceError, stamps, "line 2 is not a KITTI timestamp",
                  "YYYY-MM-DD HH:MM:SS.fff", repr(lines[1])):
        KittiRawSequence(drive)
    # The same rule reads the Velodyne sweep times, where a blank line is a dropped sweep.
    sweep = tmp_path / "timestamps_start.txt"
    sweep.write_text(f"{lines[0]}\n\n13:08:25\n")
    with one_line(SourceError, sweep, "line 3 is not a KITTI timestamp"):
        parse_kitti_timestamps(sweep, allow_missing=True)


def test_gt_poses_file_too_short(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3, gt={"poses": [np.eye(4)] * 2})
    poses = drive / "gt" / "poses_kitti.txt"
    with one_line(SourceError, poses, "2 poses but frame 2 needs line 3"):
        KittiRawSequence(drive).gt_poses()


# ------------------------------------------------------------------------ KITTI odometry


def test_odometry_missing_folder_and_unknown_camera(tmp_path, fake):
    missing = tmp_path / "sequences" / "07"
    with one_line(SourceError, missing, "KITTI odometry sequence folder does not exist"):
        KittiOdometrySequence(missing)
    path = fake.make_kitti_odometry(tmp_path, n=2)
    with one_line(ConfigError, "camera='infrared'", "expected one of auto, color, gray"):
        KittiOdometrySequence(path, KittiOdometryConfig(camera="infrared"))


def test_odometry_times_file(tmp_path, fake):
    path = fake.make_kitti_odometry(tmp_path, n=3)
    times = path / "times.txt"
    times.write_text("0.0\n0.103\n")
    with one_line(SourceError, times, "lists 2 times but frame 2 needs line 3"):
        KittiOdometrySequence(path)
    times.write_text("0.0\n0.103 s\n0.206\n")
    with one_line(SourceError, times, "expected one number (seconds) a line"):
        KittiOdometrySequence(path)


def test_odometry_lidar_parts_without_scans(tmp_path, fake):
    pts = np.arange(8, dtype=np.float32).reshape(2, 4)
    seq = KittiOdometrySequence(fake.make_kitti_odometry(tmp_path / "a", n=2))
    with one_line(SourceError, seq.path, "no Velodyne scans", "no Tr was read"):
        _ = seq.cam_from_lidar
    seq = KittiOdometrySequence(fake.make_kitti_odometry(tmp_path / "b", n=2, velodyne={0: pts}))
    with one_line(FrameError, seq.path, "frame 1 has no Velodyne scan", "no velodyne/000001.bin"):
        seq.lidar_scan(1)


# ------------------------------------------------------------------------------- generic


def test_generic_missing_folder_and_no_images(tmp_path):
    missing = tmp_path / "stereo"
    with one_line(SourceError, missing, "stereo folder does not exist"):
        GenericSequence(missing)
    (missing / "left").mkdir(parents=True)
    (missing / "right").mkdir()
    with one_line(SourceError, missing / "left", "no images (expected png/jpg)"):
        GenericSequence(missing)


def test_generic_invalid_yaml(tmp_path, fake):
    path = fake.make_generic(tmp_path)
    calib = path / "calib.yaml"
    calib.write_text("fx: 40\nfy: [41\ncx: 24\n")  # an unclosed list
    with one_line(CalibrationError, calib, "not valid YAML"):
        GenericSequence(path)
    calib.write_text("- 40\n- 41\n")
    with one_line(CalibrationError, calib, "expected a mapping with fx, fy, cx, cy, baseline",
                  "got list"):
        GenericSequence(path)


@pytest.mark.parametrize(("values", "expected"), [
    ({"fx": "forty"}, "key fx is 'forty', expected a number"),
    ({"baseline": [0.1, 0.2]}, "key baseline is [0.1, 0.2], expected a number"),
    ({"fy": 0.0}, "fx, fy and baseline must be > 0 (got fx=40.0, fy=0.0, baseline=0.12)"),
    ({"baseline": -0.12}, "must be > 0 (got fx=40.0, fy=41.0, baseline=-0.12)"),
    ({"fps": 0}, "key fps is 0.0, expected > 0"),
])
def test_generic_bad_calibration_values(tmp_path, fake, values, expected):
    calib = {"fx": 40.0, "fy": 41.0, "cx": 24.0, "cy": 16.0, "baseline": 0.12, **values}
    path = fake.make_generic(tmp_path, calib=calib)
    with one_line(CalibrationError, path / "calib.yaml", expected):
        GenericSequence(path)


def test_generic_short_timestamps_and_poses(tmp_path, fake):
    path = fake.make_generic(tmp_path, n=3, timestamps=[0.0, 0.1])
    with one_line(SourceError, path / "timestamps.txt", "2 timestamps for 3 frames",
                  "expected one a frame"):
        GenericSequence(path)
    (path / "timestamps.txt").write_text("0.0\n0.1\nlater\n")
    with one_line(SourceError, path / "timestamps.txt", "expected one number (seconds) a line"):
        GenericSequence(path)
    (path / "timestamps.txt").unlink()
    path = fake.make_generic(tmp_path / "b", n=3, poses=[np.eye(4)] * 2)
    with one_line(SourceError, path / "poses.txt", "2 poses for 3 frames",
                  "expected one a frame"):
        GenericSequence(path)


@pytest.mark.parametrize(("line", "expected"), [
    ("1 0 0 0 0 1 0 0 0 0 1", "line 2 has 11 numbers, expected 12 (3x4 pose)"),
    ("1 0 0 0 0 1 0 0 0 0 1 x", "line 2 is not numbers"),
])
def test_pose_file_lines(tmp_path, fake, line, expected):
    path = fake.make_generic(tmp_path, n=2, poses=[np.eye(4)] * 2)
    poses = path / "poses.txt"
    poses.write_text(poses.read_text().splitlines()[0] + "\n" + line + "\n")
    with one_line(SourceError, poses, expected, "expected 12"):
        GenericSequence(path)
    with one_line(SourceError, poses, expected):
        read_poses_txt(poses)


# ----------------------------------------------------------------------------- TartanAir


def test_tartanair_missing_folder_and_no_images(tmp_path):
    missing = tmp_path / "P002"
    with one_line(SourceError, missing, "TartanAir trajectory folder does not exist"):
        TartanAirSequence(missing)
    (missing / "image_left").mkdir(parents=True)
    with one_line(SourceError, missing / "image_left", "no images (expected NNNNNN_left.png)"):
        TartanAirSequence(missing)


def test_tartanair_pose_line_not_numbers(tmp_path, fake):
    path = fake.make_tartanair(tmp_path, n=2, poses_ned=[[0, 0, 0, 0, 0, 0, 1]] * 2)
    poses = path / "pose_left.txt"
    poses.write_text(poses.read_text().replace("1.000000000e+00", "one", 1))
    with one_line(SourceError, poses, "line 1 is not numbers", "expected 7: tx ty tz qx qy qz qw"):
        TartanAirSequence(path)


def test_tartanair_right_image_of_another_frame(tmp_path, fake):
    path = fake.make_tartanair(tmp_path, n=3)
    (path / "image_right" / "000001_right.png").rename(path / "image_right" / "000005_right.png")
    with one_line(SourceError, path / "image_left" / "000001_left.png",
                  f"no right image with the same frame number in {path / 'image_right'}"):
        TartanAirSequence(path)


def test_tartanair_unreadable_depth(tmp_path, fake):
    path = fake.make_tartanair(tmp_path, n=2)
    depth = path / "depth_left" / "000001_left_depth.npy"
    depth.write_bytes(depth.read_bytes()[:40])  # cut inside the header
    with one_line(FrameError, depth, "cannot read depth"):
        TartanAirSequence(path)[1]


# ----------------------------------------------------------------------------- SceneFlow


def _sceneflow(root: Path, fake, frames=(6, 7)) -> Path:
    """The smallest SceneFlow-like sequence: frames_cleanpass/TRAIN/A/0000/{left,right}."""
    seq = root / "frames_cleanpass" / "TRAIN" / "A" / "0000"
    for k in frames:
        fake.write_image(seq / "left" / f"{k:04d}.png", seed=k)
        fake.write_image(seq / "right" / f"{k:04d}.png", seed=50 + k)
    return seq


def test_sceneflow_folders(tmp_path, fake):
    missing = tmp_path / "frames_cleanpass" / "TRAIN" / "A" / "0001"
    with one_line(SourceError, missing, "SceneFlow sequence folder does not exist"):
        SceneFlowSequence(missing)
    outside = tmp_path / "renders" / "0000"
    outside.mkdir(parents=True)
    with one_line(SourceError, outside, "must lie below a frames_cleanpass or frames_finalpass "
                  "folder"):
        SceneFlowSequence(outside)
    with one_line(SourceError, outside, "not below a frames_cleanpass or frames_finalpass"):
        mirror_path(outside, "disparity")
    missing.mkdir(parents=True)
    with one_line(SourceError, missing / "left", "no images (expected NNNN.png)"):
        SceneFlowSequence(missing)


def test_sceneflow_image_names(tmp_path, fake):
    seq = _sceneflow(tmp_path, fake)
    fake.write_image(seq / "left" / "cover.png")
    with one_line(SourceError, seq / "left" / "cover.png",
                  "file name is not a frame number (expected NNNN.png)"):
        SceneFlowSequence(seq)
    (seq / "left" / "cover.png").rename(seq / "left" / "7.png")
    with one_line(SourceError, seq / "left", "a second image of frame 7", "also"):
        SceneFlowSequence(seq)
    (seq / "left" / "7.png").unlink()
    (seq / "left" / "0007.png").unlink()
    with one_line(SourceError, seq / "left" / "0007.png", "left image of frame 7 is missing",
                  str(seq / "right" / "0007.png")):
        SceneFlowSequence(seq)


@pytest.mark.parametrize(("text", "expected"), [
    ("Frame six\nL " + "1 " * 16, "line 1 is 'Frame six', expected 'Frame N'"),
    ("Frame 6\nC " + "1 " * 16, "line 2 starts with 'C', expected Frame, L or R"),
    ("L " + "1 " * 16 + "\nFrame 6", "line 1 has a camera before any 'Frame N' line"),
    ("Frame 6\nL " + "1 " * 15 + "one", "line 2 is not numbers after L"),
])
def test_sceneflow_camera_data_lines(tmp_path, fake, text, expected):
    seq = _sceneflow(tmp_path, fake)
    cams = tmp_path / "camera_data" / "TRAIN" / "A" / "0000" / "camera_data.txt"
    cams.parent.mkdir(parents=True)
    cams.write_text(text + "\n")
    with one_line(SourceError, cams, expected):
        SceneFlowSequence(seq)


def test_unreadable_pfm(tmp_path):
    with one_line(FrameError, tmp_path / "0006.pfm", "cannot read PFM file"):
        read_pfm(tmp_path / "0006.pfm")


# ------------------------------------------------------------------ shared file formats


def test_empty_sequence_range():
    with one_line(RangeError, "drive_0001", "the sequence has no frames"):
        check_range(0, 0, None, "drive_0001")


def test_missing_and_mismatched_images(tmp_path, fake):
    with one_line(FrameError, tmp_path / "0001.png", "right image file is missing"):
        read_rgb(tmp_path / "0001.png", "right image")
    img = np.zeros((fake.H, fake.W, 3), np.uint8)
    calib = StereoCalib(fx=50.0, fy=50.0, cx=32.0, cy=16.0, baseline_m=0.5, width=fake.W + 2,
                        height=fake.H)
    with one_line(FrameError, "frame 3 (0003.png)",
                  f"image is {fake.W}x{fake.H} but the calibration expects "
                  f"{fake.W + 2}x{fake.H}"):
        check_pair(img, img, calib, "frame 3 (0003.png)")
    # Through a loader: every pair of a generic folder at another size than its calibration.
    path = fake.make_generic(tmp_path, n=2)
    seq = GenericSequence(path)
    fake.write_image(path / "left" / "frame_0001.png", 40, 30)
    fake.write_image(path / "right" / "frame_0001.png", 40, 30)
    with one_line(FrameError, "frame 1 (frame_0001.png)", "image is 40x30 but the calibration "
                  "expects 48x32"):
        seq[1]


def test_disparity_and_mask_pngs_of_the_wrong_kind(tmp_path, fake):
    rgb = tmp_path / "000000.png"
    fake.write_image(rgb)
    with one_line(FrameError, rgb, "expected a single-channel uint16 disparity PNG"):
        read_disparity_png(rgb)
    with one_line(FrameError, rgb, "expected a single-channel 0/255 mask PNG"):
        read_mask_png(rgb)
    # Through the loader: a ground-truth disparity saved as a colour image.
    drive = fake.make_kitti_raw(tmp_path / "d", n=2, gt={"disparity": {
        1: np.ones((fake.H, fake.W))}})
    disp = drive / "gt" / "disparity" / "000001.png"
    fake.write_image(disp)
    with one_line(FrameError, disp, "expected a single-channel uint16 disparity PNG"):
        KittiRawSequence(drive)[1]


def test_calibration_keys_and_projections(tmp_path, fake):
    f = tmp_path / "calib_cam_to_cam.txt"
    with one_line(CalibrationError, f, "key P_rect_02 has 11 numbers, expected 12"):
        calib_value({"P_rect_02": np.zeros(11)}, "P_rect_02", 12, f)
    P = fake.kitti_p(0.0)
    with one_line(CalibrationError, f, "key P_rect_02 has fx -50, expected > 0"):
        calib_from_projections(P * [[-1], [1], [1]], fake.kitti_p(0.5), f,
                               ("P_rect_02", "P_rect_03"), 64, 32)
    with one_line(CalibrationError, f, "P_rect_02/P_rect_03 give baseline -0.5000 m",
                  "expected the right camera to the right of the left (> 0)"):
        calib_from_projections(fake.kitti_p(0.5), P, f, ("P_rect_02", "P_rect_03"), 64, 32)
    # Through a loader: P_rect_03 swapped with P_rect_02.
    drive = fake.make_kitti_raw(tmp_path, n=1)
    cc = drive.parent / "calib_cam_to_cam.txt"
    text = cc.read_text().replace("P_rect_02", "P_tmp").replace("P_rect_03", "P_rect_02")
    cc.write_text(text.replace("P_tmp", "P_rect_03"))
    with one_line(CalibrationError, cc, "give baseline", "expected the right camera"):
        KittiRawSequence(drive)


def test_image_names_of_a_pair(tmp_path, fake):
    left = [tmp_path / "left" / n for n in ("000000.png", "000001.png")]
    right = [tmp_path / "right" / n for n in ("000000.png", "000002.png")]
    with one_line(SourceError, left[1], f"no right image of the same name in {tmp_path}"):
        pair_frame_numbers(left, right, tmp_path, "left", "right", tmp_path, "NNNNNN.png")
    named = [tmp_path / "left" / "start.png"]
    with one_line(SourceError, named[0], "file name is not a frame number (NNNNNN.png)"):
        pair_frame_numbers(named, [tmp_path / "right" / "start.png"], tmp_path, "left",
                           "right", tmp_path, "NNNNNN.png")
    # Through a loader: a KITTI raw pair whose right image is numbered differently.
    drive = fake.make_kitti_raw(tmp_path / "d", n=2)
    src = drive / "image_03" / "data" / "0000000001.png"
    src.rename(src.with_name("0000000007.png"))
    with one_line(SourceError, drive / "image_02" / "data" / "0000000001.png",
                  "no right image of the same name"):
        KittiRawSequence(drive)


def test_a_source_without_lidar(tmp_path, fake):
    seq = GenericSequence(fake.make_generic(tmp_path, n=1))
    with one_line(SourceError, seq.path, "has no LiDAR scans"):
        seq.lidar_scan(0)


def test_drive_name_that_is_not_one():
    with one_line(SourceError, "2011_09_26_0009", "not a KITTI raw drive name",
                  "YYYY_MM_DD_drive_NNNN[_sync]"):
        find_drive("2011_09_26_0009", [Path("/nonexistent")])
