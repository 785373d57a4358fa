"""Synthetic drive written in KITTI raw layout and read back (files, formats, values)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from tsmap.app.datasets.base import read_calib_txt, read_disparity_png, read_poses_txt
from tsmap.app.datasets.synth_writer import load_scene_from_gt, write_kitti_raw
from tsmap.app.datasets.synthetic import make_synthetic
from tsmap.core import OutputError, SourceError


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    seq = make_synthetic(scene="street", frames=3, height=96, width=320, seed=5)
    out = tmp_path_factory.mktemp("synth")
    drive = write_kitti_raw(seq, out, date="2011_01_01", drive=7)
    return seq, out, drive


def test_layout(written):
    seq, out, drive = written
    assert drive == out / "2011_01_01" / "2011_01_01_drive_0007_sync"
    date_dir = drive.parent
    for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        assert (date_dir / f).is_file()
    for cam in ("image_02", "image_03"):
        names = sorted(p.name for p in (drive / cam / "data").iterdir())
        assert names == [f"{i:010d}.png" for i in range(3)]
    for kind in ("disparity", "occlusion", "dynamic"):
        names = sorted(p.name for p in (drive / "gt" / kind).iterdir())
        assert names == [f"{i:06d}.png" for i in range(3)]
    for f in ("poses_kitti.txt", "mesh.ply", "scene.json"):
        assert (drive / "gt" / f).is_file()
    # nothing left behind by the atomic write
    assert sorted(p.name for p in date_dir.iterdir()) == [
        "2011_01_01_drive_0007_sync", "calib_cam_to_cam.txt", "calib_imu_to_velo.txt",
        "calib_velo_to_cam.txt"]
    assert not (drive / "oxts").exists()


def test_calibration(written):
    seq, _, drive = written
    cc = read_calib_txt(drive.parent / "calib_cam_to_cam.txt")
    for key, n in (("S_rect_02", 2), ("P_rect_00", 12), ("P_rect_01", 12), ("P_rect_02", 12),
                   ("P_rect_03", 12), ("R_rect_00", 9)):
        assert cc[key].size == n, key
    c = seq.calib
    P2, P3 = cc["P_rect_02"].reshape(3, 4), cc["P_rect_03"].reshape(3, 4)
    np.testing.assert_allclose(P2[:, :3], c.K, rtol=1e-10)
    np.testing.assert_allclose(P2[:, 3], 0.0)
    assert (P2[0, 3] - P3[0, 3]) / P2[0, 0] == pytest.approx(c.baseline_m, rel=1e-10)
    np.testing.assert_allclose(cc["S_rect_02"], [c.width, c.height])
    np.testing.assert_allclose(cc["R_rect_00"].reshape(3, 3), np.eye(3))
    for f in ("calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        rt = read_calib_txt(drive.parent / f)
        R = rt["R"].reshape(3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0) and rt["T"].size == 3


def test_images_and_ground_truth(written):
    seq, _, drive = written
    for i in range(3):
        r = seq.render(i)
        left = cv2.imread(str(drive / "image_02" / "data" / f"{i:010d}.png"))[:, :, ::-1]
        right = cv2.imread(str(drive / "image_03" / "data" / f"{i:010d}.png"))[:, :, ::-1]
        np.testing.assert_array_equal(left, r.left)
        np.testing.assert_array_equal(right, r.right)
        d = read_disparity_png(drive / "gt" / "disparity" / f"{i:06d}.png")
        assert np.abs(d - r.disparity).max() <= 0.5 / 256 + 1e-6
        occ = cv2.imread(str(drive / "gt" / "occlusion" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        dyn = cv2.imread(str(drive / "gt" / "dynamic" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert occ.dtype == np.uint8 and set(np.unique(occ)) <= {0, 255}
        np.testing.assert_array_equal(occ == 255, r.occlusion)
        np.testing.assert_array_equal(dyn == 255, r.dynamic)


def test_poses_and_timestamps(written):
    seq, _, drive = written
    lines = (drive / "gt" / "poses_kitti.txt").read_text().splitlines()
    assert len(lines) == 3 and all(len(line.split()) == 12 for line in lines)
    P = read_poses_txt(drive / "gt" / "poses_kitti.txt")
    np.testing.assert_allclose(P, seq.gt_poses(), atol=1e-9)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-12)
    for cam in ("image_02", "image_03"):
        ts = (drive / cam / "timestamps.txt").read_text().splitlines()
        assert ts == ["2011-01-01 12:00:00.000000000", "2011-01-01 12:00:00.100000000",
                      "2011-01-01 12:00:00.200000000"]
        assert all(re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{9}", t) for t in ts)


def test_mesh_ply_and_scene(written):
    seq, _, drive = written
    raw = (drive / "gt" / "mesh.ply").read_bytes()
    head = raw[:raw.index(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in head
    nv = int(re.search(r"element vertex (\d+)", head).group(1))
    nf = int(re.search(r"element face (\d+)", head).group(1))
    V, T, _ = seq.scene.mesh()
    assert (nv, nf) == (len(V), len(T))
    body = len(raw) - len(head) - len("end_header\n")
    assert body == nv * 15 + nf * 13
    scene = load_scene_from_gt(drive / "gt")
    pts = np.random.default_rng(0).uniform(-20, 40, size=(500, 3))
    np.testing.assert_array_equal(scene.surface_distance(pts), seq.scene.surface_distance(pts))
    V2, T2, C2 = scene.mesh()
    np.testing.assert_array_equal(V2, V)


def test_kitti_raw_loader_reads_it_back(written):
    seq, _, drive = written
    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    k = KittiRawSequence(drive)
    assert len(k) == 3
    c, ck = seq.calib, k.calib
    assert (ck.width, ck.height) == (c.width, c.height)
    assert ck.fx == pytest.approx(c.fx) and ck.cx == pytest.approx(c.cx)
    assert ck.baseline_m == pytest.approx(c.baseline_m)
    np.testing.assert_allclose(k.gt_poses(), seq.gt_poses(), atol=1e-9)
    np.testing.assert_allclose(k.timestamps(), seq.timestamps(), atol=1e-9)
    f, g = k[2], seq[2]
    np.testing.assert_array_equal(f.left, g.left)
    np.testing.assert_array_equal(f.right, g.right)
    assert np.abs(f.gt_disparity - g.gt_disparity).max() <= 0.5 / 256 + 1e-6
    np.testing.assert_array_equal(f.gt_occlusion, g.gt_occlusion)
    np.testing.assert_array_equal(f.gt_dynamic, g.gt_dynamic)


def test_existing_drive_and_overwrite(written, tmp_path):
    seq = make_synthetic(scene="handheld", frames=2, height=96, width=128)
    d = write_kitti_raw(seq, tmp_path)
    with pytest.raises(OutputError, match="exists"):
        write_kitti_raw(seq, tmp_path)
    d2 = write_kitti_raw(seq, tmp_path, overwrite=True)
    assert d2 == d and len(list((d / "image_02" / "data").iterdir())) == 2
    assert sorted(p.name for p in d.parent.iterdir() if p.name.startswith(".")) == []


def test_interrupted_write_leaves_no_drive(tmp_path):
    seq = make_synthetic(scene="street", frames=3, height=96, width=128)

    def boom(done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_kitti_raw(seq, tmp_path, progress=boom)
    assert list((tmp_path / "2011_01_01").iterdir()) == []


def test_bad_arguments(tmp_path):
    seq = make_synthetic(scene="street", frames=1, height=96, width=128)
    with pytest.raises(OutputError, match="2011-01-01"):
        write_kitti_raw(seq, tmp_path, date="2011-01-01")
    with pytest.raises(SourceError, match="scene.json"):
        load_scene_from_gt(tmp_path)
