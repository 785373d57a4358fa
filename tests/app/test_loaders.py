"""KITTI odometry, TartanAir and generic-folder loaders on tiny fixtures."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.app.datasets.generic import GenericSequence
from tsmap.app.datasets.kitti_odometry import KittiOdometryConfig, KittiOdometrySequence
from tsmap.app.datasets.tartanair import TartanAirSequence, ned_to_camera_poses
from tsmap.core import CalibrationError, FrameError, SourceError
from tsmap.core.geometry import make_pose, quaternion_from_rotation, rotation_from_axis_angle


def _ry(angle: float) -> np.ndarray:
    return rotation_from_axis_angle([0.0, angle, 0.0])


# ------------------------------------------------------------------------ KITTI odometry


def test_odometry_calib_counts_times(tmp_path, fake):
    seq = KittiOdometrySequence(fake.make_kitti_odometry(tmp_path, n=4))
    assert seq.camera == "color" and len(seq) == 4
    c = seq.calib
    assert (c.fx, c.cx, c.cy, c.width, c.height) == (fake.FX, fake.CX, fake.CY, fake.W, fake.H)
    assert c.baseline_m == pytest.approx(fake.BASELINE, abs=1e-9)
    assert np.allclose(seq.timestamps(), 0.103 * np.arange(4))
    assert seq.gt_poses() is None and not seq.info().gt_poses
    f = seq[3]
    assert f.left.shape == (fake.H, fake.W, 3) and f.timestamp_s == pytest.approx(0.309)


def test_odometry_gray_auto(tmp_path, fake):
    seq = KittiOdometrySequence(fake.make_kitti_odometry(tmp_path, n=2, camera="gray"))
    assert seq.camera == "gray"
    assert seq.calib.baseline_m == pytest.approx(0.54, abs=1e-9)
    assert np.allclose(seq.cam0_from_cam, np.eye(4))
    with pytest.raises(SourceError, match="image_0/ exists: choose camera gray"):
        KittiOdometrySequence(seq.path, KittiOdometryConfig(camera="color"))


def test_odometry_poses_converted_to_cam2(tmp_path, fake):
    # cam0 starts somewhere arbitrary, then turns 90 degrees about its y axis in place.
    start = make_pose(_ry(0.3), [4.0, -1.0, 7.0])
    turned = start @ make_pose(_ry(np.pi / 2))
    ahead = start @ make_pose(translation=[0.0, 0.0, 2.0])
    seq = KittiOdometrySequence(
        fake.make_kitti_odometry(tmp_path, n=3, poses=[start, turned, ahead]))
    poses = seq.gt_poses()
    assert np.allclose(poses[0], np.eye(4), atol=1e-12)
    # cam2 sits at x = -0.06 in cam0: turning cam0 in place swings cam2 by R_y(90) (-0.06,0,0)
    # = (0, 0, +0.06), so cam2 moves by (+0.06, 0, +0.06) seen from its start.
    assert np.allclose(poses[1][:3, 3], [fake.CAM2_OFFSET, 0.0, fake.CAM2_OFFSET], atol=1e-9)
    assert np.allclose(poses[1][:3, :3], _ry(np.pi / 2), atol=1e-9)
    assert np.allclose(poses[2][:3, 3], [0.0, 0.0, 2.0], atol=1e-9)  # translation is shared
    assert seq.info().extras["gt_path_length_m"] > 0


def test_odometry_grey_poses_are_cam0(tmp_path, fake):
    start = make_pose(_ry(0.3), [4.0, -1.0, 7.0])
    turned = start @ make_pose(_ry(np.pi / 2))
    seq = KittiOdometrySequence(
        fake.make_kitti_odometry(tmp_path, n=2, camera="gray", poses=[start, turned]))
    assert np.allclose(seq.gt_poses()[1][:3, 3], 0.0, atol=1e-9)


def test_odometry_velodyne_disparity(tmp_path, fake):
    # Odometry's Tr maps velo straight into rectified cam0 (no R_rect), the fixture's
    # fake_rect_from_velo with identity R_rect.
    pts = fake.velo_points_for_pixels([(10, 5, 4.0), (50, 25, 20.0)], fake.fake_rect_from_velo())
    seq = KittiOdometrySequence(fake.make_kitti_odometry(tmp_path, n=2, velodyne={1: pts}))
    assert seq.info().gt_disparity_frames == [1]
    d = seq[1].gt_disparity
    fb = fake.FX * fake.BASELINE
    assert d[5, 10] == pytest.approx(fb / 4.0, rel=1e-5)
    assert d[25, 50] == pytest.approx(fb / 20.0, rel=1e-5)
    assert np.count_nonzero(d) == 2 and seq[0].gt_disparity is None
    off = KittiOdometrySequence(seq.path, KittiOdometryConfig(velodyne_disparity=False))
    assert off[1].gt_disparity is None


def test_odometry_errors(tmp_path, fake):
    path = fake.make_kitti_odometry(tmp_path, n=2, poses=[np.eye(4)])
    with pytest.raises(SourceError, match=r"00\.txt.*1 poses"):
        KittiOdometrySequence(path)
    (path.parent.parent / "poses" / "00.txt").unlink()
    text = (path / "calib.txt").read_text().splitlines()
    (path / "calib.txt").write_text("\n".join(x for x in text if not x.startswith("P3")))
    with pytest.raises(CalibrationError, match=r"calib\.txt: key P3 missing"):
        KittiOdometrySequence(path)
    (path / "calib.txt").unlink()
    with pytest.raises(CalibrationError, match=r"calib\.txt"):
        KittiOdometrySequence(path)


def test_odometry_count_mismatch(tmp_path, fake):
    path = fake.make_kitti_odometry(tmp_path, n=3)
    (path / "image_3" / "000000.png").unlink()
    with pytest.raises(SourceError, match=r"3 left images.*2 right images"):
        KittiOdometrySequence(path)


# ---------------------------------------------------------------------------- TartanAir


def test_ned_forward_right_down_map_to_camera_z_x_y():
    moves = {(1.0, 0.0, 0.0): [0.0, 0.0, 1.0],  # NED forward -> camera +z
             (0.0, 1.0, 0.0): [1.0, 0.0, 0.0],  # NED right   -> camera +x
             (0.0, 0.0, 1.0): [0.0, 1.0, 0.0]}  # NED down    -> camera +y
    for ned, cam in moves.items():
        T = np.stack([np.eye(4), make_pose(translation=ned)])
        out = ned_to_camera_poses(T)
        assert np.allclose(out[0], np.eye(4)) and np.allclose(out[1][:3, 3], cam)


def test_tartanair_loader(tmp_path, fake):
    # Body yawed 90 degrees right (about NED z, down) then moving along NED x and y.
    yaw_right = rotation_from_axis_angle([0.0, 0.0, np.pi / 2])
    q0 = quaternion_from_rotation(np.eye(3))
    q1 = quaternion_from_rotation(yaw_right)
    poses_ned = [[10.0, 5.0, -2.0, *q0], [12.0, 5.0, -2.0, *q0], [12.0, 5.0, -2.0, *q1]]
    seq = TartanAirSequence(fake.make_tartanair(tmp_path, n=3, poses_ned=poses_ned))
    c = seq.calib
    assert (c.fx, c.fy, c.cx, c.cy, c.baseline_m) == (320.0, 320.0, 320.0, 240.0, 0.25)
    assert (c.width, c.height) == (80, 60) and len(seq) == 3
    poses = seq.gt_poses()
    assert np.allclose(poses[0], np.eye(4), atol=1e-12)
    assert np.allclose(poses[1][:3, 3], [0.0, 0.0, 2.0], atol=1e-9)  # 2 m NED-forward
    # After the right turn the camera's forward axis points along the old camera +x.
    assert np.allclose(poses[2][:3, :3][:, 2], [1.0, 0.0, 0.0], atol=1e-9)
    assert np.allclose(poses[2][:3, :3][:, 1], [0.0, 1.0, 0.0], atol=1e-9)
    f = seq[1]
    assert f.gt_disparity.shape == (60, 80)
    assert np.allclose(f.gt_disparity, 80.0 / 4.0)  # fx * b = 80, depth 4 m
    assert np.allclose(seq.timestamps(), [0.0, 0.1, 0.2])
    info = seq.info()
    assert info.gt_poses and info.gt_disparity_frames == [0, 1, 2]


def test_tartanair_without_pose_or_depth(tmp_path, fake):
    seq = TartanAirSequence(fake.make_tartanair(tmp_path, n=2, depth=None))
    assert seq.gt_poses() is None and seq[0].gt_disparity is None
    assert seq.info().gt_disparity_frames == []


def test_tartanair_errors(tmp_path, fake):
    path = fake.make_tartanair(tmp_path, n=3, poses_ned=[[0, 0, 0, 0, 0, 0, 1]] * 2)
    with pytest.raises(SourceError, match=r"pose_left\.txt: 2 poses"):
        TartanAirSequence(path)
    (path / "pose_left.txt").write_text("1 2 3\n")
    with pytest.raises(SourceError, match=r"pose_left\.txt: line 1 has 3 numbers"):
        TartanAirSequence(path)
    (path / "pose_left.txt").unlink()
    np.save(path / "depth_left" / "000001_left_depth.npy", np.ones((5, 5), np.float32))
    with pytest.raises(FrameError, match="000001_left_depth.npy"):
        TartanAirSequence(path)[1]
    (path / "image_right" / "000002_right.png").unlink()
    with pytest.raises(SourceError, match=r"3 left images.*2 right images"):
        TartanAirSequence(path)


# ----------------------------------------------------------------------------- generic


def test_generic_calib_poses_timestamps(tmp_path, fake):
    world = [make_pose(_ry(0.5), [5.0, 0.0, 0.0]),
             make_pose(_ry(0.5), [5.0, 0.0, 0.0]) @ make_pose(translation=[0.0, 0.0, 1.0])]
    world.append(world[1])
    seq = GenericSequence(fake.make_generic(tmp_path, n=3, poses=world,
                                            timestamps=[100.0, 100.5, 101.25]))
    c = seq.calib
    assert (c.fx, c.fy, c.cx, c.cy, c.baseline_m, c.width, c.height) == (
        40.0, 41.0, 24.0, 16.0, 0.12, 48, 32)
    assert len(seq) == 3
    poses = seq.gt_poses()
    assert np.allclose(poses[0], np.eye(4), atol=1e-12)
    assert np.allclose(poses[1][:3, 3], [0.0, 0.0, 1.0], atol=1e-9)
    assert np.allclose(seq.timestamps(), [0.0, 0.5, 1.25])
    f = seq[2]
    assert f.timestamp_s == pytest.approx(1.25) and np.allclose(f.gt_world_from_cam, poses[2])
    assert seq.info().gt_poses


def test_generic_fps_default_and_key(tmp_path, fake):
    seq = GenericSequence(fake.make_generic(tmp_path, n=3, ext=".jpg"))
    assert np.allclose(seq.timestamps(), [0.0, 0.1, 0.2]) and seq.gt_poses() is None
    calib = {"fx": 40, "fy": 40, "cx": 24, "cy": 16, "baseline": 0.1, "fps": 4,
             "width": 48, "height": 32}
    seq = GenericSequence(fake.make_generic(tmp_path / "b", n=3, calib=calib))
    assert np.allclose(seq.timestamps(), [0.0, 0.25, 0.5])


@pytest.mark.parametrize("key", ["fx", "fy", "cx", "cy", "baseline"])
def test_generic_missing_key(tmp_path, fake, key):
    calib = {"fx": 40.0, "fy": 40.0, "cx": 24.0, "cy": 16.0, "baseline": 0.12}
    del calib[key]
    with pytest.raises(CalibrationError, match=rf"calib\.yaml: key {key} missing"):
        GenericSequence(fake.make_generic(tmp_path, calib=calib))


def test_generic_size_and_count_errors(tmp_path, fake):
    calib = {"fx": 40, "fy": 40, "cx": 24, "cy": 16, "baseline": 0.1, "width": 640,
             "height": 480}
    with pytest.raises(CalibrationError, match=r"calib\.yaml: width x height 640x480.*48x32"):
        GenericSequence(fake.make_generic(tmp_path, calib=calib))
    path = fake.make_generic(tmp_path / "b", n=3)
    fake.write_image(path / "right" / "frame_0001.png", 40, 32)
    seq = GenericSequence(path)
    with pytest.raises(FrameError, match=r"frame 1 \(frame_0001\.png\)"):
        seq[1]
    (path / "right" / "frame_0002.png").unlink()
    with pytest.raises(SourceError, match=r"3 left images.*2 right images"):
        GenericSequence(path)
    (path / "calib.yaml").unlink()
    (path / "left" / "frame_0002.png").unlink()
    with pytest.raises(CalibrationError, match=r"calib\.yaml: calibration file is missing"):
        GenericSequence(path)


def test_prefetched_pairs_are_the_pairs_and_keep_their_errors(tmp_path, fake):
    path = fake.make_generic(tmp_path, n=4)
    fake.write_image(path / "right" / "frame_0002.png", 40, 32)  # the wrong size
    seq, plain = GenericSequence(path), GenericSequence(path)
    seq.prefetch(1)
    a, b = seq[1], plain[1]
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert "_ahead" not in vars(seq)  # taken: the next read of 1 reads the files again
    seq.prefetch(3)
    c = seq[0]  # another frame than the one read ahead: read as without prefetching
    assert np.array_equal(c.left, plain[0].left) and "_ahead" not in vars(seq)
    seq.prefetch(2)
    with pytest.raises(FrameError, match=r"frame 2 \(frame_0002\.png\)"):
        seq[2]  # the background read's error, raised where the frame is asked for
    seq.prefetch(99)  # out of range: nothing read ahead, and no error until asked
    assert "_ahead" not in vars(seq)
    with pytest.raises(IndexError, match="out of range"):
        seq[99]
