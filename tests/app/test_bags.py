"""ROS 1 bags, ROS 2 bags (sqlite3, mcap) and MCAP files as a stereo source.

A short synthetic drive is written as a folder and as each bag (rosbags' writers), and the
bag must give the folder's frames, timestamps and poses."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rosbags")

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("bag_read", ROOT / "bench" / "bag_read.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)  # the one writer of bags
T0, PERIOD, image_msg = bench.T0, bench.PERIOD, bench.image_msg
write_bag, write_folder = bench.write_bag, bench.write_folder

from rosbags.typesys import Stores, get_typestore  # noqa: E402
from tsmap.app.cli import main  # noqa: E402
from tsmap.app.datasets import open_sequence  # noqa: E402
from tsmap.app.datasets.bag import (  # noqa: E402
    BagConfig,
    BagSequence,
    _choose_pair,
    decode_image,
    pair_stamps,
)
from tsmap.app.datasets.bag_reader import BagReader  # noqa: E402
from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic  # noqa: E402
from tsmap.core import CalibrationError, FrameError, SourceError  # noqa: E402

FRAMES, H, W = 6, 128, 384
SMALL = ["--voxel", "0.2", "--depth", "sgbm", "--pose", "vo", "--viewer", "none"]


@pytest.fixture(scope="module")
def drive():
    return make_synthetic(SyntheticConfig(frames=FRAMES, height=H, width=W, seed=3))


def bag_name(tmp_path: Path, kind: str) -> Path:
    return tmp_path / {"ros1": "drive.bag", "sqlite3": "drive_sqlite", "mcap": "drive_mcap",
                       "mcapfile": "drive.mcap"}[kind]


@contextlib.contextmanager
def one_line(error: type[Exception], names, *expected: str):
    with pytest.raises(error) as info:
        yield
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert str(names) in msg, msg
    for text in expected:
        assert text in msg, msg


def run_poses(tmp_path: Path, source: Path, name: str, *extra: str) -> tuple[np.ndarray, list]:
    out = tmp_path / name
    assert main(["run", str(source), "--frames", "4", "--out", str(out), *SMALL, *extra]) == 0
    stamps = [line.split(",")[2] for line in (out / "frames.csv").read_text().splitlines()[1:]]
    return np.loadtxt(out / "poses_kitti.txt"), stamps


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory, drive):
    tmp = tmp_path_factory.mktemp("folder")
    return run_poses(tmp, write_folder(tmp / "drive", drive), "run")


@pytest.mark.parametrize("kind,encoding", [("ros1", "rgb8"), ("sqlite3", "rgb8"),
                                           ("mcap", "png"), ("mcapfile", "rgb8")])
def test_same_poses_as_the_folder(tmp_path, drive, folder_run, kind, encoding):
    """Raw and png images are lossless and the camera_info pair is the folder's rectified
    pair (identity R, no distortion: the remap samples every pixel at itself), so the run
    sees the folder's very frames, stamps and calibration: the poses are equal, not close."""
    bag = write_bag(bag_name(tmp_path, kind), kind, drive, encoding=encoding)
    seq = open_sequence(bag)
    assert seq.format == "bag" and len(seq) == FRAMES
    assert seq.calib == drive.calib
    poses, stamps = run_poses(tmp_path, bag, "run")
    assert np.array_equal(poses, folder_run[0])
    assert stamps == folder_run[1]
    facts = yaml.safe_load((tmp_path / "run" / "bag_source.yaml").read_text())
    assert facts["unpaired_left"] == 0 and facts["dropped_frames"] == 0
    assert facts["left topic"].startswith("/stereo/left/image_raw")
    assert (tmp_path / "run" / "rectified_calib.yaml").is_file()
    assert seq._identity  # no distortion, R = I, P = K: the remap is skipped


@pytest.mark.parametrize("encoding", ["bgr8", "mono8", "mono16", "png"])
def test_encodings(tmp_path, drive, encoding):
    bag = write_bag(tmp_path / "e.bag", "ros1", drive, encoding=encoding, frames=range(2))
    seq = BagSequence(bag)
    f, want = seq[1], drive[1]
    if encoding in ("bgr8", "png"):
        assert np.array_equal(f.left, want.left) and np.array_equal(f.right, want.right)
    else:
        # grey: the green channel in all three (mono16 holds it x257, read back /257)
        assert np.array_equal(f.left, np.repeat(want.left[:, :, 1:2], 3, axis=2))


def test_random_access_and_prefetch(tmp_path, drive):
    """Frames come back in any order and from the read-ahead thread (sqlite3 connections
    belong to their thread: each thread opens its own reader)."""
    seq = BagSequence(write_bag(tmp_path / "b", "sqlite3", drive))
    last = seq[FRAMES - 1]
    assert np.array_equal(seq[1].left, drive[1].left)
    seq.prefetch(3)
    assert np.array_equal(seq[3].right, drive[3].right)
    assert np.array_equal(seq[FRAMES - 1].left, last.left)
    assert seq.timestamps().tolist() == [i * PERIOD / 1e9 for i in range(FRAMES)]


def test_info_counts_unpaired_and_dropped(tmp_path, drive, capsys):
    ts = get_typestore(Stores.ROS1_NOETIC)
    _, depth = image_msg(ts, drive[0].left, T0, "mono8")
    bag = write_bag(tmp_path / "d.bag", "ros1", drive, frames=[0, 1, 2, 4, 5],
                    drop_right=(1,), right_offset_ns=2_000_000,
                    extra=[("/stereo/left/image_rect", "sensor_msgs/msg/Image", depth)])
    assert main(["info", str(bag), "--left-topic", "/stereo/left/image_raw"]) == 0
    text = capsys.readouterr().out
    for line in (r"format +bag", r"frames +4", r"bag +ROS 1 bag", r"rate +10\.00 Hz",
                 r"size +384x128", r"unpaired +1 left, 0 right",
                 r"dropped +1 frames missing from the left stream",
                 r"other image topics +/stereo/left/image_rect",
                 r"pairing +within 5 ms of header stamps, largest offset 2\.000 ms",
                 r"calibration +camera_info topics /stereo/left/camera_info, "
                 r"/stereo/right/camera_info", r"rectified +ROS camera_info pair in d\.bag"):
        assert re.search(r"(^|\n)" + line, text), (line, text)


@pytest.mark.parametrize("topics", [("/cam0/image_raw", "/cam1/image_raw"),
                                    ("/camera/infra1/image_rect_raw",
                                     "/camera/infra2/image_rect_raw"),
                                    ("/a/image", "/b/image")])
def test_topic_pairs_found_by_name(tmp_path, drive, topics):
    bag = write_bag(tmp_path / "t.bag", "ros1", drive, topics=topics, frames=range(2))
    seq = BagSequence(bag)
    assert (seq.left_topic, seq.right_topic) == topics


def test_rectified_topics_take_the_camera_info_projections(tmp_path, drive):
    """image_rect topics are already rectified: their camera_info's K and D (the raw camera's)
    are not applied again, P gives the pair."""
    topics = ("/s/left/image_rect", "/s/right/image_rect")
    bag = write_bag(tmp_path / "r.bag", "ros1", drive, topics=topics, frames=range(2),
                    distortion=[-0.3, 0.1, 0.0, 0.0, 0.0])
    seq = BagSequence(bag)
    assert seq.rectification is None and seq.calib == drive.calib
    assert np.array_equal(seq[1].left, drive[1].left)
    raw = write_bag(tmp_path / "raw.bag", "ros1", drive, frames=range(2),
                    distortion=[-0.3, 0.1, 0.0, 0.0, 0.0])
    moved = BagSequence(raw)  # the same camera_info on raw topics: undistorted
    assert moved.rectification is not None and not moved._identity
    assert not np.array_equal(moved[1].left, drive[1].left)


def test_calib_yaml_beside_the_bag_wins(tmp_path, drive):
    bag = write_bag(tmp_path / "c.bag", "ros1", drive, frames=range(2))
    c = drive.calib
    (tmp_path / "calib.yaml").write_text(yaml.safe_dump(
        {"fx": c.fx * 2, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baseline": 0.3}))
    seq = BagSequence(bag)
    assert seq.calib.fx == c.fx * 2 and seq.calib.baseline_m == 0.3
    assert seq.rectification is None and str(tmp_path / "calib.yaml") in seq.calib_source


def test_stamp_pairing():
    left = np.array([0, 100, 200, 300]) * 10**6
    right = np.array([1, 98, 150, 204, 400]) * 10**6
    assert pair_stamps(left, right, 5 * 10**6) == [(0, 0), (1, 1), (2, 3)]
    # A right stamp between two left ones goes to the nearer.
    assert pair_stamps(np.array([0, 6]), np.array([4]), 5) == [(1, 0)]


def test_decode_rejects_unknown_encoding(drive):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    _, msg = image_msg(ts, drive[0].left, T0)
    msg = dataclasses.replace(msg, encoding="yuv422")
    with one_line(FrameError, "here", "image encoding 'yuv422' is not supported", "rgb8"):
        decode_image(msg, "sensor_msgs/msg/Image", "here")


# ------------------------------------------------------------------------ bad input


def _bad_bags(tmp_path: Path, drive):
    ts = get_typestore(Stores.ROS1_NOETIC)
    _, yuv = image_msg(ts, drive[0].left, T0)
    yuv = dataclasses.replace(yuv, encoding="yuv422")
    return {
        "one camera": (lambda p: write_bag(p, "ros1", drive, frames=(), camera_info=False,
                                           extra=[("/mono/image", "sensor_msgs/msg/Image",
                                                   yuv)]), [],
                       SourceError, ["no stereo pair of image topics", "/mono/image (Image, 1)"]),
        "named topic": (lambda p: write_bag(p, "ros1", drive, frames=range(2)),
                        ["--left-topic", "/nope"], SourceError,
                        ["--left-topic /nope is not in the bag", "/stereo/left/image_raw"]),
        "never pair": (lambda p: write_bag(p, "ros1", drive, frames=range(2),
                                           right_offset_ns=40_000_000), [], SourceError,
                       ["within 5 ms of its header stamp", "expected one clock"]),
        "encoding": (lambda p: write_bag(p, "ros1", drive, frames=range(2), extra=[
            ("/x/left/image", "sensor_msgs/msg/Image", yuv),
            ("/x/right/image", "sensor_msgs/msg/Image", yuv)]),
            ["--left-topic", "/x/left/image", "--right-topic", "/x/right/image"], FrameError,
            ["/x/left/image frame 0: image encoding 'yuv422' is not supported"]),
        "no calibration": (lambda p: write_bag(p, "ros1", drive, frames=range(2),
                                               camera_info=False), [], CalibrationError,
                           ["no calibration: no calib.yaml beside it",
                            "CameraInfo topics: none"]),
    }


@pytest.mark.parametrize("case", ["one camera", "named topic", "never pair", "encoding",
                                  "no calibration"])
def test_bad_input(tmp_path, drive, capsys, case):
    write, flags, error, expected = _bad_bags(tmp_path, drive)[case]
    bag = write(tmp_path / "bad.bag")
    topics = dict(zip(flags[::2], flags[1::2], strict=True))
    with one_line(error, bag, *expected):
        BagSequence(bag, BagConfig(left_topic=topics.get("--left-topic", ""),
                                   right_topic=topics.get("--right-topic", "")))
    out = tmp_path / "run"
    for args in (["info", str(bag), *flags], ["run", str(bag), "--out", str(out), *flags]):
        capsys.readouterr()
        assert main(args) == 2, args
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("tsmap: error: "), lines
        assert expected[0] in lines[0]
    assert not out.exists()  # nothing half-written


def test_several_pairs_need_a_choice(tmp_path, drive):
    ts = get_typestore(Stores.ROS1_NOETIC)
    _, img = image_msg(ts, drive[0].left, T0)
    bag = write_bag(tmp_path / "s.bag", "ros1", drive, frames=range(1), extra=[
        ("/stereo/left/image_rect", "sensor_msgs/msg/Image", img),
        ("/stereo/right/image_rect", "sensor_msgs/msg/Image", img)])
    with one_line(SourceError, bag, "several stereo pairs",
                  "/stereo/left/image_raw + /stereo/right/image_raw",
                  "/stereo/left/image_rect + /stereo/right/image_rect",
                  "--left-topic and --right-topic"):
        _choose_pair(BagReader(bag), BagConfig())
    # naming one side settles it
    assert _choose_pair(BagReader(bag), BagConfig(left_topic="/stereo/left/image_rect")) == (
        "/stereo/left/image_rect", "/stereo/right/image_rect")


def test_an_interrupted_bag_run_resumes_to_the_uninterrupted_one(tmp_path, drive, monkeypatch,
                                                                 capsys):
    """The resume opens the bag again from config.yaml (the named topics with it: this bag has
    two pairs) and reads its frames from the index: VO's poses are the uninterrupted run's."""
    from tsmap.fusion.tsdf import TsdfMap

    ts = get_typestore(Stores.ROS1_NOETIC)
    _, img = image_msg(ts, drive[0].left, T0)
    bag = write_bag(tmp_path / "r.bag", "ros1", drive, extra=[
        ("/stereo/left/image_rect", "sensor_msgs/msg/Image", img),
        ("/stereo/right/image_rect", "sensor_msgs/msg/Image", img)])
    args = [*SMALL, "--left-topic", "/stereo/left/image_raw", "--right-topic",
            "/stereo/right/image_raw", "--set", "pipeline.checkpoint_every=2"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(["run", str(bag), "--out", str(whole), *args]) == 0
    real = TsdfMap.integrate

    def integrate(self, *a, **kw):
        if self.num_integrated == 3:
            raise RuntimeError("injected fusion failure")
        return real(self, *a, **kw)

    monkeypatch.setattr(TsdfMap, "integrate", integrate)
    assert main(["run", str(bag), "--out", str(cut), *args]) == 1
    monkeypatch.undo()
    capsys.readouterr()
    assert main(["run", "--resume", str(cut)]) == 0
    config = yaml.safe_load((cut / "config.yaml").read_text())
    assert config["source"]["bag"]["left_topic"] == "/stereo/left/image_raw"
    assert (cut / "poses_kitti.txt").read_text() == (whole / "poses_kitti.txt").read_text()
    assert len((cut / "poses_kitti.txt").read_text().splitlines()) == FRAMES


def test_batch_takes_bag_files_as_drives(tmp_path, drive):
    """A .bag or .mcap among batch SOURCES (or in a list file) is a drive, not a list file."""
    from tsmap.app.batch.sources import collect_drives

    bag = write_bag(tmp_path / "one.bag", "ros1", drive, frames=range(1))
    mcap = write_bag(tmp_path / "two.mcap", "mcapfile", drive, frames=range(1))
    listing = tmp_path / "list.txt"
    listing.write_text(f"{mcap}\n")
    drives = collect_drives([str(bag), str(listing)])
    assert [(d.name, d.source) for d in drives] == [("one", str(bag)), ("two", str(mcap))]
