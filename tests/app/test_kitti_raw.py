"""KITTI raw loader: fake drives with hand-predictable ground truth, and the real drive."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.app.datasets.kitti_raw import KittiRawConfig, KittiRawSequence
from tsmap.core import CalibrationError, FrameError, SourceError
from tsmap.core.geometry import rotation_angle

# ------------------------------------------------------------------------- fake drives


def test_calibration_and_frames(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3)
    seq = KittiRawSequence(drive)
    c = seq.calib
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (fake.FX, fake.FX, fake.CX, fake.CY,
                                                             fake.W, fake.H)
    assert c.baseline_m == pytest.approx(fake.BASELINE, abs=1e-9)
    assert len(seq) == 3
    f = seq[2]
    assert f.index == 2 and f.left.shape == (fake.H, fake.W, 3) and f.left.dtype == np.uint8
    assert f.gt_world_from_cam is None and f.gt_disparity is None
    assert seq.gt_poses() is None  # no oxts, no gt/
    info = seq.info()
    assert info.frames == 3 and not info.gt_poses and info.gt_disparity_frames == []
    assert info.extras["velodyne_frames"] == 0 and "oxts_path_length_m" not in info.extras
    with pytest.raises(IndexError):
        seq[3]


def test_gray_camera_uses_p_rect_00_01(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=2, camera="gray")
    seq = KittiRawSequence(drive, KittiRawConfig(camera="gray"))
    assert seq.calib.baseline_m == pytest.approx(fake.BASELINE + 0.037, abs=1e-9)
    assert np.allclose(seq.rectcam0_from_cam, np.eye(4))
    assert seq[1].left.shape == (fake.H, fake.W, 3)


def test_camera_auto_and_hint_for_the_other_pair(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=2, camera="gray")
    with pytest.raises(SourceError, match="image_00/ exists: choose camera gray"):
        KittiRawSequence(drive)
    seq = KittiRawSequence(drive, KittiRawConfig(camera="auto"))
    assert seq.camera == "gray" and seq.info().extras["camera"] == "gray"
    colour = fake.make_kitti_raw(tmp_path / "c", n=1)
    assert KittiRawSequence(colour, KittiRawConfig(camera="auto")).camera == "color"


def test_timestamps_follow_file_numbers_when_file_lists_more(tmp_path, fake):
    # Images 3, 4, 6 exist; the timestamp file lists 20 lines: frame k takes line k.
    drive = fake.make_kitti_raw(tmp_path, numbers=[3, 4, 6], timestamps_lines=20)
    seq = KittiRawSequence(drive)
    assert seq.frame_numbers == [3, 4, 6]
    step = fake.STAMP_STEP_S
    assert np.allclose(seq.timestamps(), [0.0, step, 3 * step], atol=1e-9)
    assert seq[2].timestamp_s == pytest.approx(3 * step, abs=1e-9)
    assert seq.info().duration_s == pytest.approx(3 * step, abs=1e-9)


def test_timestamps_file_too_short(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, numbers=[0, 1, 5], timestamps_lines=4)
    with pytest.raises(SourceError, match=r"timestamps\.txt.*0000000005"):
        KittiRawSequence(drive)


def test_oxts_forward_east_is_camera_plus_z(tmp_path, fake):
    # Heading east (yaw 0), driving 1.5 m east per frame: the camera moves along +z only.
    drive = fake.make_kitti_raw(tmp_path, n=4, oxts=[(1.5 * i, 0.0, 0.0) for i in range(4)])
    poses = KittiRawSequence(drive).gt_poses()
    assert poses.shape == (4, 4, 4)
    assert np.allclose(poses[0], np.eye(4), atol=1e-12)
    for i in range(4):
        assert np.allclose(poses[i][:3, 3], [0.0, 0.0, 1.5 * i], atol=1e-6)
        assert np.allclose(poses[i][:3, :3], np.eye(3), atol=1e-9)
    info = KittiRawSequence(drive).info()
    assert info.gt_poses and info.extras["oxts_path_length_m"] == pytest.approx(4.5, abs=1e-5)


def test_oxts_north_heading_and_left_turn(tmp_path, fake):
    # Frame 0 heads east, frame 1 heads north (a 90 degree left turn) after moving 2 m north.
    # Seen from camera 0 (x right = south, z forward = east), north is -x and the new
    # forward axis is -x too; the camera centre is offset from the IMU so the turn also moves
    # it, which the expected position accounts for through the fixture's lever arm.
    drive = fake.make_kitti_raw(tmp_path, n=2, oxts=[(0.0, 0.0, 0.0), (0.0, 2.0, np.pi / 2)])
    poses = KittiRawSequence(drive).gt_poses()
    R1 = poses[1][:3, :3]
    assert np.allclose(R1[:, 2], [-1.0, 0.0, 0.0], atol=1e-9)  # forward now points north
    assert np.allclose(R1[:, 1], [0.0, 1.0, 0.0], atol=1e-9)  # still level: y down
    assert rotation_angle(poses[1]) == pytest.approx(np.pi / 2, abs=1e-9)
    # Independent prediction: camera centre in IMU axes (x fwd, y left, z up).
    cam_in_velo = -fake.fake_rect_from_velo()[:3, :3].T @ fake.fake_rect_from_velo()[:3, 3]
    cam2_in_velo = cam_in_velo + np.array([0.0, fake.CAM2_OFFSET, 0.0])  # 6 cm further left
    cam_in_imu = cam2_in_velo + np.array([0.81, -0.32, 0.80])  # imu_from_velo = -T(imu->velo)
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    world0 = np.array([0.0, 0.0, 0.0]) + cam_in_imu  # world axes: x east, y north, z up
    world1 = np.array([0.0, 2.0, 0.0]) + rz @ cam_in_imu
    d_enu = world1 - world0
    # Camera 0 axes in ENU (heading east): x right = -north, y down = -up, z forward = east.
    expected = np.array([-d_enu[1], -d_enu[2], d_enu[0]])
    assert np.allclose(poses[1][:3, 3], expected, atol=1e-6)


def test_partial_oxts_gives_no_poses(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3, oxts=[(i, 0.0, 0.0) for i in range(3)])
    (drive / "oxts" / "data" / "0000000001.txt").unlink()
    seq = KittiRawSequence(drive)
    assert seq.gt_poses() is None
    assert seq.info().extras["oxts_missing_packets"] == 1


def test_velodyne_disparity_projection_and_zbuffer(tmp_path, fake):
    rect_from_velo = fake.fake_rect_from_velo()
    pts = fake.velo_points_for_pixels([(20, 10, 5.0), (20, 10, 8.0), (40, 20, 12.5)],
                                      rect_from_velo)
    behind = np.array([[-5.0, 0.0, 0.0, 1.0]], dtype=np.float32)  # behind the car
    drive = fake.make_kitti_raw(tmp_path, n=3, velodyne={0: np.vstack([pts, behind])})
    seq = KittiRawSequence(drive)
    assert seq.info().gt_disparity_frames == [0]
    assert seq.info().extras["velodyne_frames"] == 1
    d = seq[0].gt_disparity
    fb = fake.FX * fake.BASELINE
    assert d.dtype == np.float32 and d.shape == (fake.H, fake.W)
    assert d[10, 20] == pytest.approx(fb / 5.0, rel=1e-5)  # the nearer of the two points
    assert d[20, 40] == pytest.approx(fb / 12.5, rel=1e-5)
    assert np.count_nonzero(d) == 2
    assert seq[1].gt_disparity is None


def test_velodyne_with_rectification_rotation(tmp_path, fake):
    a = 0.02
    r_rect = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rect_from_velo = fake.fake_rect_from_velo(r_rect)
    pts = fake.velo_points_for_pixels([(30, 12, 6.0)], rect_from_velo)
    drive = fake.make_kitti_raw(tmp_path, n=1, velodyne={0: pts}, r_rect=r_rect)
    d = KittiRawSequence(drive)[0].gt_disparity
    assert d[12, 30] == pytest.approx(fake.FX * fake.BASELINE / 6.0, rel=1e-5)


def test_velodyne_can_be_turned_off(tmp_path, fake):
    pts = fake.velo_points_for_pixels([(20, 10, 5.0)], fake.fake_rect_from_velo())
    drive = fake.make_kitti_raw(tmp_path, n=1, velodyne={0: pts})
    seq = KittiRawSequence(drive, KittiRawConfig(velodyne_disparity=False))
    assert seq[0].gt_disparity is None and seq.info().gt_disparity_frames == []


def test_synthetic_gt_layout_takes_precedence(tmp_path, fake):
    rng = np.random.default_rng(3)
    disp = {k: rng.uniform(0.5, 30, size=(fake.H, fake.W)).astype(np.float32) for k in (0, 2)}
    occ = {0: rng.random((fake.H, fake.W)) > 0.7}
    dyn = {0: rng.random((fake.H, fake.W)) > 0.9}
    world_from_cam = np.tile(np.eye(4), (3, 1, 1))
    world_from_cam[:, :3, 3] = [[5.0, 1.0, 2.0], [5.0, 1.0, 3.0], [6.0, 1.0, 4.0]]
    pts = fake.velo_points_for_pixels([(20, 10, 5.0)], fake.fake_rect_from_velo())
    drive = fake.make_kitti_raw(
        tmp_path, n=3, oxts=[(10.0 * i, 0.0, 0.0) for i in range(3)], velodyne={1: pts},
        gt={"disparity": disp, "occlusion": occ, "dynamic": dyn, "poses": world_from_cam})
    seq = KittiRawSequence(drive)
    poses = seq.gt_poses()
    assert np.allclose(poses[:, :3, 3], [[0, 0, 0], [0, 0, 1], [1, 0, 2]], atol=1e-9)
    info = seq.info()
    assert info.gt_disparity_frames == [0, 2] and "oxts_path_length_m" not in info.extras
    f0 = seq[0]
    assert np.allclose(f0.gt_disparity, np.round(disp[0] * 256) / 256, atol=1e-6)
    assert f0.gt_occlusion.dtype == bool and np.array_equal(f0.gt_occlusion, occ[0])
    assert np.array_equal(f0.gt_dynamic, dyn[0])
    assert np.allclose(f0.gt_world_from_cam, np.eye(4))
    assert seq[1].gt_disparity is None and seq[1].gt_occlusion is None


def test_gt_layout_without_oxts_or_velodyne_calibration(tmp_path, fake):
    # The synthetic writer's drives need only calib_cam_to_cam.txt.
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 2, 3] = 0.7
    drive = fake.make_kitti_raw(tmp_path, n=2, write_velo_calib=False, write_imu_calib=False,
                                gt={"poses": poses})
    seq = KittiRawSequence(drive)
    assert np.allclose(seq.gt_poses()[1][:3, 3], [0, 0, 0.7])


# ----------------------------------------------------------------------------- errors


def test_missing_calibration_file_is_named(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=1)
    (drive.parent / "calib_cam_to_cam.txt").unlink()
    with pytest.raises(CalibrationError, match="calib_cam_to_cam.txt"):
        KittiRawSequence(drive)


def test_missing_key_names_file_and_key(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=1, cam_keys_skip=("P_rect_03",))
    with pytest.raises(CalibrationError, match=r"calib_cam_to_cam\.txt: key P_rect_03 missing"):
        KittiRawSequence(drive)


def test_missing_velo_calibration_when_scans_exist(tmp_path, fake):
    pts = fake.velo_points_for_pixels([(20, 10, 5.0)], fake.fake_rect_from_velo())
    drive = fake.make_kitti_raw(tmp_path, n=1, velodyne={0: pts}, write_velo_calib=False)
    with pytest.raises(CalibrationError, match="calib_velo_to_cam.txt"):
        KittiRawSequence(drive)


def test_missing_imu_calibration_when_oxts_exists(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=2, oxts=[(0, 0, 0), (1, 0, 0)],
                                write_imu_calib=False)
    with pytest.raises(CalibrationError, match="calib_imu_to_velo.txt"):
        KittiRawSequence(drive)


def test_no_images(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=1)
    for f in (drive / "image_02" / "data").iterdir():
        f.unlink()
    with pytest.raises(SourceError, match="image_02.*no images"):
        KittiRawSequence(drive)


def test_left_right_count_mismatch_says_both_counts(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3)
    (drive / "image_03" / "data" / "0000000002.png").unlink()
    with pytest.raises(SourceError, match=r"3 left images.* 2 right images"):
        KittiRawSequence(drive)


def test_size_mismatch_names_the_frame(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=3)
    fake.write_image(drive / "image_03" / "data" / "0000000001.png", w=fake.W - 2)
    seq = KittiRawSequence(drive)
    seq[0]
    with pytest.raises(FrameError, match=r"frame 1 \(0000000001\.png\)"):
        seq[1]


def test_calibration_size_disagreeing_with_images(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=2)
    for side in ("image_02", "image_03"):
        for k in range(2):
            fake.write_image(drive / side / "data" / f"{k:010d}.png", w=2 * fake.W, h=fake.H)
    with pytest.raises(CalibrationError, match=rf"S_rect_02 says {fake.W}x{fake.H} but .*"
                                               rf"0000000000.png is {2 * fake.W}x{fake.H}"):
        KittiRawSequence(drive)


def test_truncated_image_raises_frame_error_naming_file(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=2)
    f = drive / "image_02" / "data" / "0000000001.png"
    f.write_bytes(f.read_bytes()[:60])
    seq = KittiRawSequence(drive)
    assert seq[0].left.shape[0] == fake.H
    with pytest.raises(FrameError, match="0000000001.png"):
        seq[1]
    # A broken first frame does not stop the drive from opening (S_rect_02 gives the size).
    first = drive / "image_02" / "data" / "0000000000.png"
    first.write_bytes(b"")
    seq = KittiRawSequence(drive)
    assert (seq.calib.width, seq.calib.height) == (fake.W, fake.H)
    with pytest.raises(FrameError, match="0000000000.png"):
        seq[0]


def test_unknown_camera_option(tmp_path, fake):
    from tsmap.core import ConfigError

    drive = fake.make_kitti_raw(tmp_path, n=1)
    with pytest.raises(ConfigError, match="ir"):
        KittiRawSequence(drive, KittiRawConfig(camera="ir"))


# ---------------------------------------------------------------------------- real drive


def _stereo_sgbm(frame) -> np.ndarray:
    import cv2

    grey = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (frame.left, frame.right)]
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=192, blockSize=5,
                                 P1=8 * 25, P2=32 * 25, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    return sgbm.compute(*grey).astype(np.float32) / 16.0


def test_real_drive_summary(real_drive):
    seq = KittiRawSequence(real_drive)
    info = seq.info()
    assert info.frames == 51 == len(seq)
    assert (info.width, info.height) == (1242, 375)
    assert seq.calib.fx == pytest.approx(721.5377, abs=1e-4)
    assert round(seq.calib.baseline_m, 4) == 0.5327
    assert info.gt_poses
    assert info.gt_disparity_frames == list(range(0, 51, 5))
    assert info.extras["velodyne_frames"] == 11
    assert 50.0 < info.extras["oxts_path_length_m"] < 60.0
    f = seq[0]
    assert f.left.shape == (375, 1242, 3) and f.right.shape == (375, 1242, 3)


def test_real_drive_timestamps_match_the_file(real_drive):
    seq = KittiRawSequence(real_drive)
    lines = (real_drive / "image_02" / "timestamps.txt").read_text().split("\n")
    stamps = np.array([np.datetime64(s.replace(" ", "T")) for s in lines[:51]])
    expected = (stamps - stamps[0]).astype("timedelta64[ns]").astype(np.float64) * 1e-9
    assert np.allclose(seq.timestamps(), expected, atol=1e-6)
    assert np.all(np.diff(seq.timestamps()) > 0.09)


def test_real_drive_poses_forward_and_match_oxts_speed(real_drive):
    seq = KittiRawSequence(real_drive)
    poses = seq.gt_poses()
    assert poses.shape == (51, 4, 4)
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)
    x, y, z = poses[50][:3, 3]
    assert z > 45.0 and abs(x) < 0.1 * z and abs(y) < 0.05 * z
    # Every step, seen from the camera that takes it, goes forward (+z): the IMU -> camera
    # rotation is right, not just the overall heading.
    steps_cam = np.array([np.linalg.inv(poses[i]) @ poses[i + 1] for i in range(50)])[:, :3, 3]
    assert np.all(steps_cam[:, 2] > 0.9)
    assert np.all(np.abs(steps_cam[:, 0]) < 0.1) and np.all(np.abs(steps_cam[:, 1]) < 0.05)
    for T in poses:  # rotations stay orthonormal through the calibration chain
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    # Independent: the step lengths agree with the OXTS forward speed (vf, field 9) x dt.
    vf = np.array([float((real_drive / "oxts" / "data" / f"{k:010d}.txt").read_text().split()[8])
                   for k in range(51)])
    dt = np.diff(seq.timestamps())
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.sum() == pytest.approx(float((0.5 * (vf[1:] + vf[:-1]) * dt).sum()), rel=0.03)


def test_real_drive_cam2_offset_from_cam0(real_drive):
    seq = KittiRawSequence(real_drive)
    P2 = seq.P_left
    # P_rect_02 = K [I | t]: cam2_from_rectcam0 translates by t, with t_x close to
    # +P2[0,3]/fx = +0.0622; so rectified cam2 sits about 6 cm to the LEFT of cam0 (negative x
    # in cam0 coordinates). The full t = K^-1 P[:, 3] also carries t_z = 2.7 mm, which moves
    # t_x to 0.0598.
    assert P2[0, 3] / P2[0, 0] == pytest.approx(0.06217, abs=2e-5)
    cam0_from_cam2 = seq.rectcam0_from_cam
    assert np.allclose(cam0_from_cam2[:3, :3], np.eye(3))
    assert cam0_from_cam2[0, 3] == pytest.approx(-0.0598, abs=3e-4)
    assert np.linalg.inv(cam0_from_cam2)[0, 3] == pytest.approx(+0.0598, abs=3e-4)
    # Independent: the unrectified extrinsics (x_cam2 = R_02 x_cam0 + T_02) put cam2's centre
    # at R_rect_00 (-R_02^T T_02) in rectified cam0.
    from tsmap.app.datasets.base import read_calib_txt

    cc = read_calib_txt(real_drive.parent / "calib_cam_to_cam.txt")
    R02, T02 = cc["R_02"].reshape(3, 3), cc["T_02"]
    centre = cc["R_rect_00"].reshape(3, 3) @ (-R02.T @ T02)
    assert np.allclose(centre, cam0_from_cam2[:3, 3], atol=1e-3)
    # Projecting a rectified-cam0 point through P2 equals moving it into cam2 and applying K.
    for X in ([1.0, -0.5, 12.0], [-4.0, 1.0, 3.0]):
        uvw = P2 @ np.append(X, 1.0)
        X_cam2 = np.linalg.inv(cam0_from_cam2) @ np.append(X, 1.0)
        uv = seq.calib.K @ X_cam2[:3]
        assert np.allclose(uvw / uvw[2], uv / uv[2], atol=1e-6)


def test_real_drive_velodyne_disparity_agrees_with_sgbm(real_drive):
    seq = KittiRawSequence(real_drive)
    frame = seq[0]
    lidar = frame.gt_disparity
    assert lidar is not None and lidar.shape == (375, 1242)
    assert np.count_nonzero(lidar) > 10_000
    assert 0.0 < lidar[lidar > 0].min() and lidar.max() < 192
    sgbm = _stereo_sgbm(frame)
    both = (sgbm > 0) & (lidar > 0)
    assert both.sum() > 0.6 * np.count_nonzero(lidar)
    err = sgbm[both] - lidar[both]
    assert np.median(np.abs(err)) < 1.5
    # No systematic scale error (a wrong baseline or offset would bias the signed error).
    assert abs(np.median(err)) < 0.5
    assert seq[1].gt_disparity is None


def test_synthetic_writer_round_trip(tmp_path):
    """A drive written by the synthetic writer reads back with its exact ground truth."""
    writer = pytest.importorskip("tsmap.app.datasets.synth_writer")
    from tsmap.app.datasets.detect import open_sequence
    from tsmap.app.datasets.synthetic import make_synthetic

    src = make_synthetic(frames=3, height=96, width=128, seed=2)
    drive = writer.write_kitti_raw(src, tmp_path / "out")
    seq = open_sequence(tmp_path / "out")  # the folder holding the one drive
    assert seq.format == "kitti_raw" and seq.path == drive and len(seq) == 3
    c, s = seq.calib, src.calib
    assert (c.width, c.height) == (s.width, s.height)
    assert np.allclose([c.fx, c.fy, c.cx, c.cy, c.baseline_m],
                       [s.fx, s.fy, s.cx, s.cy, s.baseline_m], rtol=1e-9)
    assert np.allclose(seq.gt_poses(), src.gt_poses(), atol=1e-9)
    assert np.allclose(seq.timestamps(), src.timestamps(), atol=1e-6)
    info = seq.info()
    assert info.gt_poses and info.gt_disparity_frames == [0, 1, 2]
    r = src.render(1)
    f = seq[1]
    assert np.array_equal(f.left, r.left) and np.array_equal(f.right, r.right)
    assert np.allclose(f.gt_disparity, r.disparity, atol=0.5 / 256 + 1e-6)
    assert np.array_equal(f.gt_occlusion, r.occlusion)
    assert np.array_equal(f.gt_dynamic, r.dynamic)
