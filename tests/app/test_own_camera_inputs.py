"""EuRoC MAV folders and stereo videos: a synthetic drive written in each gives the poses its
generic folder gives, ``tsmap info`` says what it found, and the bad inputs (one line naming
the file and what was expected, exit 2, no run folder)."""

from __future__ import annotations

import contextlib
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from tsmap.app.cli import main
from tsmap.app.datasets import open_sequence
from tsmap.app.datasets.base import read_poses_txt
from tsmap.app.datasets.euroc import EurocSequence, groundtruth_lines, interpolate_poses
from tsmap.app.datasets.synth_writer import poses_text
from tsmap.app.datasets.video import VideoSequence
from tsmap.core import CalibrationError, SourceError
from tsmap.core.geometry import invert, quaternion_from_rotation

FRAMES = 6
H, W = 240, 320  # even: OpenCV's video writer drops an odd last row
T0_NS = 1_403_636_579_763_555_584  # a EuRoC-like start stamp (MH_01's first image)
RUN = ["--frames", str(FRAMES), "--depth", "sgbm", "--pose", "vo", "--viewer", "none"]


@contextlib.contextmanager
def one_line(error: type[Exception], names: Path | str, *expected: str):
    with pytest.raises(error) as info:
        yield
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert str(names) in msg, msg
    for text in expected:
        assert text in msg, msg


# ------------------------------------------------------------------------------ writers


def body_from_cam0() -> np.ndarray:
    """A T_BS of cam0 like EuRoC's: camera axes turned from the body's, offset some cm."""
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.radians(np.array([[3.0], [-88.0], [2.0]])))[0]
    T[:3, 3] = (-0.0216, -0.0647, 0.0098)
    return T


def sensor_yaml(c, T_BS: np.ndarray) -> str:
    return yaml.safe_dump({
        "sensor_type": "camera", "comment": "written by the test", "rate_hz": 10,
        "T_BS": {"cols": 4, "rows": 4, "data": T_BS.ravel().tolist()},
        "resolution": [c.width, c.height], "camera_model": "pinhole",
        "intrinsics": [c.fx, c.fy, c.cx, c.cy], "distortion_model": "radial-tangential",
        "distortion_coefficients": [0.0, 0.0, 0.0, 0.0]})


def write_euroc(frames, calib, poses, out: Path) -> Path:
    """The frames as a EuRoC MAV sequence (zero distortion, cam1 ``baseline`` to the right
    of cam0) with the poses as the body's ground truth; returns the sequence folder."""
    import cv2

    T_BS0 = body_from_cam0()
    right_from_left = np.eye(4)
    right_from_left[0, 3] = -calib.baseline_m
    T_BS1 = T_BS0 @ invert(right_from_left)
    stamps = [T0_NS + 100_000_000 * i for i in range(len(frames))]
    for name, T_BS, side in (("cam0", T_BS0, "left"), ("cam1", T_BS1, "right")):
        data = out / "mav0" / name / "data"
        data.mkdir(parents=True)
        lines = ["#timestamp [ns],filename\n"]
        for t, f in zip(stamps, frames, strict=True):
            cv2.imwrite(str(data / f"{t}.png"), getattr(f, side)[:, :, ::-1])
            lines.append(f"{t},{t}.png\n")
        (out / "mav0" / name / "data.csv").write_text("".join(lines))
        (out / "mav0" / name / "sensor.yaml").write_text(sensor_yaml(calib, T_BS))
    gt = out / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir(parents=True)
    (gt / "data.csv").write_text(groundtruth_lines(stamps, poses @ invert(T_BS0)[None]))
    return out


def write_video(frames, calib, out: Path, side_by_side: bool = True,
                codec: str = "FFV1", suffix: str = ".mkv") -> Path:
    """The frames as a stereo video folder with a rectified calib.yaml."""
    import cv2

    out.mkdir(parents=True)
    h, w = frames[0].left.shape[:2]
    streams = {"video": (2 * w, h)} if side_by_side else {"left": (w, h), "right": (w, h)}
    for name, size in streams.items():
        writer = cv2.VideoWriter(str(out / (name + suffix)), cv2.VideoWriter_fourcc(*codec),
                                 10.0, size)
        assert writer.isOpened(), codec
        for f in frames:
            img = np.hstack([f.left, f.right]) if name == "video" else getattr(f, name)
            writer.write(np.ascontiguousarray(img[:, :, ::-1]))
        writer.release()
    (out / "calib.yaml").write_text(yaml.safe_dump({
        "fx": calib.fx, "fy": calib.fy, "cx": calib.cx, "cy": calib.cy,
        "baseline": calib.baseline_m}))
    return out


def write_generic(frames, calib, poses, out: Path) -> Path:
    import cv2

    for side in ("left", "right"):
        (out / side).mkdir(parents=True)
        for i, f in enumerate(frames):
            cv2.imwrite(str(out / side / f"{i:06d}.png"), getattr(f, side)[:, :, ::-1])
    (out / "calib.yaml").write_text(yaml.safe_dump({
        "fx": calib.fx, "fy": calib.fy, "cx": calib.cx, "cy": calib.cy,
        "baseline": calib.baseline_m, "fps": 10.0}))
    (out / "poses.txt").write_text(poses_text(poses))
    return out


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """One small synthetic street drive written as a generic folder, EuRoC and videos."""
    # The handheld room at half size keeps fx = fy, so rectifying the EuRoC pair of two
    # identical pinhole cameras side by side is the identity.
    seq = open_sequence("synthetic", scene="handheld", frames=FRAMES, height=H, width=W)
    frames = [seq[i] for i in range(FRAMES)]
    poses = seq.gt_poses()
    root = tmp_path_factory.mktemp("own_camera")
    return {
        "frames": frames, "calib": seq.calib, "poses": poses, "root": root,
        "generic": write_generic(frames, seq.calib, poses, root / "generic"),
        "euroc": write_euroc(frames, seq.calib, poses, root / "euroc"),
        "video": write_video(frames, seq.calib, root / "video"),
        "pair": write_video(frames, seq.calib, root / "pair", side_by_side=False),
    }


def run_poses(source: Path, out: Path) -> np.ndarray:
    assert main(["run", str(source), "--out", str(out), *RUN]) == 0
    return read_poses_txt(out / "poses_kitti.txt")


# ------------------------------------------------------------------------------- EuRoC


def test_euroc_reads_the_drive_back(drive):
    seq = open_sequence(drive["euroc"])
    assert isinstance(seq, EurocSequence) and len(seq) == FRAMES
    c, ref = seq.calib, drive["calib"]
    # Two identical pinhole cameras side by side rectify to themselves.
    assert (c.width, c.height) == (ref.width, ref.height)
    assert c.fx == pytest.approx(ref.fx, rel=1e-9) and c.fy == pytest.approx(c.fx, rel=1e-12)
    assert abs(c.cx - ref.cx) < 0.5 and abs(c.cy - ref.cy) < 0.5
    assert c.baseline_m == pytest.approx(ref.baseline_m, rel=1e-12)
    assert np.allclose(seq.rectification.R1, np.eye(3), atol=1e-12)
    assert np.allclose(seq.timestamps(), np.arange(FRAMES) * 0.1, atol=1e-12)
    # The body's ground truth moved back into the left camera: the drive's own poses
    # (the csv prints 12-15 digits).
    assert np.abs(seq.gt_poses() - drive["poses"]).max() < 1e-9
    f = seq[2]
    # The rectified frame is the drive's resampled by that zoom: close on average.
    diff = np.abs(f.left[:, :ref.width].astype(int) - drive["frames"][2].left.astype(int))
    assert diff.mean() < 8, diff.mean()


def test_euroc_gives_the_folder_poses(drive, tmp_path):
    ref = run_poses(drive["generic"], tmp_path / "generic")
    got = run_poses(drive["euroc"], tmp_path / "euroc")
    assert got.shape == ref.shape == (FRAMES, 4, 4)
    # The EuRoC pair rectifies to the folder's own pinhole pair, up to OpenCV's rounding of
    # the maps (measured 2.6e-6 at most over the 6 frames); bound 4x that.
    assert np.abs(got - ref).max() < 1e-5, np.abs(got - ref).max()
    assert (tmp_path / "euroc" / "rectified_calib.yaml").is_file()
    assert main(["eval", str(tmp_path / "euroc")]) == 0  # ATE against the moved GT


def test_euroc_interpolates_between_ground_truth_stamps():
    import cv2

    t = np.array([0, 1_000_000_000], dtype=np.int64)
    R1 = cv2.Rodrigues(np.array([[0.0], [0.0], [0.8]]))[0]
    q = np.array([[0, 0, 0, 1.0], quaternion_from_rotation(R1)])
    p = np.array([[0.0, 0, 0], [2.0, 4.0, -6.0]])
    T = interpolate_poses(t, p, q, np.array([250_000_000], dtype=np.int64))[0]
    assert np.allclose(T[:3, 3], (0.5, 1.0, -1.5), atol=1e-12)
    want = cv2.Rodrigues(np.array([[0.0], [0.0], [0.2]]))[0]
    assert np.abs(T[:3, :3] - want).max() < 1e-12


def test_euroc_trims_frames_outside_the_ground_truth(drive, tmp_path):
    src = tmp_path / "euroc"
    shutil.copytree(drive["euroc"], src)
    gt = src / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = gt.read_text().splitlines(keepends=True)
    gt.write_text("".join(lines[:1] + lines[2:]))  # starts at the second frame
    seq = EurocSequence(src)
    assert len(seq) == FRAMES - 1 and seq.dropped_outside_gt == 1
    assert np.allclose(seq.gt_poses()[0], np.eye(4))


# ------------------------------------------------------------------------------- video


@pytest.mark.parametrize("kind", ["video", "pair"])
def test_video_reads_the_frames_losslessly(drive, kind):
    seq = open_sequence(drive[kind])
    assert isinstance(seq, VideoSequence) and len(seq) == FRAMES
    assert np.allclose(seq.timestamps(), np.arange(FRAMES) * 0.1, atol=1e-9)
    order = (0, 3, 1, 5, 4)  # jumps forward and back: a resumed run starts mid-file
    for i in order:
        f = seq[i]
        assert np.array_equal(f.left, drive["frames"][i].left), i  # FFV1 is lossless
        assert np.array_equal(f.right, drive["frames"][i].right), i
    assert all(s.seeks == 4 and s.fallbacks == 0 for s in seq._streams)
    # A seek that lands on a frame of another time is not taken: the file is decoded
    # forward from its start instead.
    again = open_sequence(drive[kind])
    for s in again._streams:
        s.times = [t + 10.0 for t in s.times]
    for i in order:
        assert np.array_equal(again[i].left, drive["frames"][i].left), i
    assert all(s.seeks == 0 and s.fallbacks == 4 for s in again._streams)


def test_unrectified_video_rectifies_as_the_generic_folder(drive, tmp_path):
    from tsmap.app.datasets import GenericSequence

    c = drive["calib"]
    K = [[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]]
    calib = yaml.safe_dump({"K1": K, "D1": [0.01, -0.002, 0.0, 0.0, 0.0], "K2": K,
                            "D2": [0.01, -0.002, 0.0, 0.0, 0.0],
                            "R": np.eye(3).tolist(), "T": [-c.baseline_m, 0.0, 0.0],
                            "image_width": c.width, "image_height": c.height})
    folders = {}
    for kind in ("generic", "video"):
        folders[kind] = tmp_path / kind
        shutil.copytree(drive[kind], folders[kind])
        (folders[kind] / "calib.yaml").write_text(calib)
    folder, video = GenericSequence(folders["generic"]), open_sequence(folders["video"])
    assert video.rectification is not None and video.calib == folder.calib
    for i in (0, 4):
        # FFV1 and PNG hold the same pixels; the one rectification remaps both alike.
        assert np.array_equal(video[i].left, folder[i].left), i
        assert np.array_equal(video[i].right, folder[i].right), i
    assert "rectified_calib.yaml" in video.run_files()


def test_video_gives_the_folder_poses(drive, tmp_path):
    ref = run_poses(drive["generic"], tmp_path / "generic")
    got = run_poses(drive["video"], tmp_path / "video")
    # The decoded pixels are the folder's bit for bit, so the poses are too.
    assert np.array_equal(got, ref)


def test_info_of_each_layout(drive, capsys):
    assert main(["info", str(drive["euroc"])]) == 0
    text = capsys.readouterr().out
    for pattern in (r"format +euroc\n", rf"frames +{FRAMES}\n", rf"size +{W}x{H}\n",
                    r"rate +10\.000 Hz from data\.csv\n",
                    r"rectified +EuRoC sensor\.yaml pair in sensor\.yaml \(radial-tangential\)"
                    rf", raw {W}x{H}, alpha 0", r"GT poses +yes\n"):
        assert re.search(pattern, text), (pattern, text)
    assert main(["info", str(drive["video"])]) == 0
    text = capsys.readouterr().out
    for pattern in (r"format +stereo_video\n", rf"frames +{FRAMES}\n", rf"size +{W}x{H}\n",
                    r"rate +10\.000 Hz from the container\n",
                    rf"video +side by side in video\.mkv, raw {W}x{H}\n",
                    r"rectified +no: calib\.yaml is the rectified pair\n"):
        assert re.search(pattern, text), (pattern, text)


# --------------------------------------------------------------------------- bad input


def test_bad_videos(drive, tmp_path):
    bad = tmp_path / "unreadable"
    bad.mkdir()
    (bad / "video.mp4").write_bytes(b"not a video at all" * 100)
    shutil.copy(drive["video"] / "calib.yaml", bad / "calib.yaml")
    with one_line(SourceError, bad / "video.mp4", "cannot open the video"):
        VideoSequence(bad)

    empty = tmp_path / "empty"
    empty.mkdir()
    import cv2

    # An .avi with no frames opens (an .mkv or .mp4 without frames does not: "cannot open").
    writer = cv2.VideoWriter(str(empty / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10.0,
                             (2 * W, H))
    writer.release()
    shutil.copy(drive["video"] / "calib.yaml", empty / "calib.yaml")
    with one_line(SourceError, empty / "video.avi", "the video has no frames (expected at "
                  "least one)"):
        VideoSequence(empty)

    short = tmp_path / "short"
    shutil.copytree(drive["pair"], short)
    frames = drive["frames"][:FRAMES - 2]
    writer = cv2.VideoWriter(str(short / "right.mkv"), cv2.VideoWriter_fourcc(*"FFV1"), 10.0,
                             (W, H))
    for f in frames:
        writer.write(np.ascontiguousarray(f.right[:, :, ::-1]))
    writer.release()
    with one_line(SourceError, short / "left.mkv", f"{FRAMES} frames", str(short / "right.mkv"),
                  f"has {FRAMES - 2}"):
        VideoSequence(short)


def test_bad_euroc(drive, tmp_path):
    apart = tmp_path / "apart"
    shutil.copytree(drive["euroc"], apart)
    csv = apart / "mav0" / "cam1" / "data.csv"
    # Every right stamp 5 ms off its left one: beyond the 1 ms pairing tolerance.
    lines = csv.read_text().splitlines()
    moved = [lines[0]] + [f"{int(ln.split(',')[0]) + 5_000_000},{ln.split(',')[1]}"
                          for ln in lines[1:]]
    csv.write_text("\n".join(moved) + "\n")
    with one_line(SourceError, apart / "mav0" / "cam0" / "data.csv", str(csv),
                  "no timestamp pairs"):
        EurocSequence(apart)

    nosensor = tmp_path / "nosensor"
    shutil.copytree(drive["euroc"], nosensor)
    (nosensor / "mav0" / "cam1" / "sensor.yaml").unlink()
    with one_line(CalibrationError, nosensor / "mav0" / "cam1" / "sensor.yaml",
                  "sensor.yaml is missing", "T_BS"):
        EurocSequence(nosensor)


def test_cli_exit_code_and_no_run_folder(drive, tmp_path, capsys):
    nosensor = tmp_path / "nosensor"
    shutil.copytree(drive["euroc"], nosensor)
    (nosensor / "mav0" / "cam0" / "sensor.yaml").unlink()
    unreadable = tmp_path / "unreadable"
    unreadable.mkdir()
    (unreadable / "left.mp4").write_bytes(b"\x00" * 4096)
    (unreadable / "right.mp4").write_bytes(b"\x00" * 4096)
    shutil.copy(drive["video"] / "calib.yaml", unreadable / "calib.yaml")
    capsys.readouterr()
    for folder, named in ((nosensor, nosensor / "mav0" / "cam0" / "sensor.yaml"),
                          (unreadable, unreadable / "left.mp4")):
        out = tmp_path / f"run_{folder.name}"
        for args in (["info", str(folder)], ["run", str(folder), "--out", str(out)]):
            assert main(args) == 2, args
            lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
            assert len(lines) == 1 and lines[0].startswith("tsmap: error: "), lines
            assert str(named) in lines[0], lines
        assert not out.exists()  # nothing half-written


def test_resumed_video_run_seeks_and_matches(drive, tmp_path, monkeypatch, capsys):
    """A run of a video that stops mid-file resumes with one jump (a checked seek) and ends
    with the poses of the run that did not stop."""
    from tsmap.app.datasets import video
    from tsmap.fusion.tsdf import TsdfMap

    whole = run_poses(drive["video"], tmp_path / "whole")
    real, jumps = TsdfMap.integrate, []

    def integrate(self, *args, **kwargs):
        if self.num_integrated == 3:
            raise RuntimeError("injected fusion failure")
        return real(self, *args, **kwargs)

    out = tmp_path / "run"
    monkeypatch.setattr(TsdfMap, "integrate", integrate)
    assert main(["run", str(drive["video"]), "--out", str(out), *RUN]) == 1
    monkeypatch.undo()
    seek = video._Stream._seek

    def counted(self, index):
        jumps.append(index)
        return seek(self, index)

    monkeypatch.setattr(video._Stream, "_seek", counted)
    capsys.readouterr()
    assert main(["run", "--resume", str(out)]) == 0
    assert jumps == [3]  # the first frame not fused; in order from there
    assert np.array_equal(read_poses_txt(out / "poses_kitti.txt"), whole)


# EuRoC MH_01's own calibration: each camera's sensor.yaml, and the Kalibr camchain of the
# same rig (docs/data-formats.md), whose T_cn_cnm1 is cam1 from cam0.
EUROC_T_BS = {
    "cam0": [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
             0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
             -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
             0.0, 0.0, 0.0, 1.0],
    "cam1": [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
             0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
             -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
             0.0, 0.0, 0.0, 1.0]}
EUROC_CAMS = {"cam0": ([458.654, 457.296, 367.215, 248.375],
                       [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]),
              "cam1": ([457.587, 456.134, 379.999, 255.238],
                       [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05])}
KALIBR_T_CN_CNM1 = [
    [0.9999972564779, 0.002312067192424, 0.000376008102415, -0.110073808127187],
    [-0.002317135723281, 0.999898048506644, 0.014089835846648, 0.000399121547014],
    [-0.000343393120525, -0.014090668452714, 0.999900662637729, -0.000853702503357],
    [0.0, 0.0, 0.0, 1.0]]


def test_euroc_rig_is_its_kalibr_camchain(tmp_path):
    """MH_01's two sensor.yaml give the rig of its Kalibr camchain: a generic folder of the
    same images with that camchain rectifies to the same pair, pixel for pixel."""
    import cv2
    from tsmap.app.datasets import GenericSequence

    rng = np.random.default_rng(3)
    images = [rng.integers(0, 255, (480, 752), dtype=np.uint8) for _ in range(2)]
    stamps = [T0_NS, T0_NS + 50_000_000]
    chain = {}
    for name, (intr, dist) in EUROC_CAMS.items():
        cam = tmp_path / "euroc" / "mav0" / name
        (cam / "data").mkdir(parents=True)
        for t, img in zip(stamps, images, strict=True):
            cv2.imwrite(str(cam / "data" / f"{t}.png"), img)
        (cam / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(
            f"{t},{t}.png\n" for t in stamps))
        (cam / "sensor.yaml").write_text(yaml.safe_dump({
            "T_BS": {"cols": 4, "rows": 4, "data": EUROC_T_BS[name]}, "rate_hz": 20,
            "resolution": [752, 480], "camera_model": "pinhole", "intrinsics": intr,
            "distortion_model": "radial-tangential", "distortion_coefficients": dist}))
        chain[name] = {"camera_model": "pinhole", "intrinsics": intr,
                       "distortion_model": "radtan", "distortion_coeffs": dist,
                       "resolution": [752, 480]}
        side = tmp_path / "generic" / ("left" if name == "cam0" else "right")
        side.mkdir(parents=True)
        for i, img in enumerate(images):
            cv2.imwrite(str(side / f"{i:06d}.png"), img)
    chain["cam1"]["T_cn_cnm1"] = KALIBR_T_CN_CNM1
    (tmp_path / "generic" / "calib.yaml").write_text(yaml.safe_dump(chain))
    euroc, generic = EurocSequence(tmp_path / "euroc"), GenericSequence(tmp_path / "generic")
    rig = euroc.rectification.rig
    # inv(T_BS_cam1) T_BS_cam0 against the camchain's 15 printed digits: 1.9e-14 apart.
    assert np.abs(rig.R - np.array(KALIBR_T_CN_CNM1)[:3, :3]).max() < 1e-9
    assert np.abs(rig.T - np.array(KALIBR_T_CN_CNM1)[:3, 3]).max() < 1e-9
    assert euroc.calib.baseline_m == pytest.approx(generic.calib.baseline_m, rel=1e-9)
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        assert getattr(euroc.calib, key) == pytest.approx(getattr(generic.calib, key),
                                                          rel=1e-9), key
    assert np.allclose(euroc.timestamps(), [0.0, 0.05], atol=1e-12)
    for i in range(2):
        assert np.array_equal(euroc[i].left, generic[i].left), i
        assert np.array_equal(euroc[i].right, generic[i].right), i
