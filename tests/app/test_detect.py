"""Source detection, drive-name lookup, option passing and ``describe``."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import tsmap.app.datasets as datasets
from tsmap.app.datasets import describe, detect_layout, open_sequence
from tsmap.core import ConfigError, SourceError


def test_each_layout_is_detected(tmp_path, fake):
    cases = {
        "kitti_raw": fake.make_kitti_raw(tmp_path / "raw", n=2),
        "kitti_odometry": fake.make_kitti_odometry(tmp_path / "odo", n=2),
        "tartanair": fake.make_tartanair(tmp_path / "tartan", n=2),
        "generic": fake.make_generic(tmp_path / "gen", n=2),
    }
    for fmt, path in cases.items():
        assert detect_layout(path) == fmt
        seq = open_sequence(path)
        assert seq.format == fmt and len(seq) == 2 and seq.info().format == fmt
        assert seq[1].left.ndim == 3


def test_kitti_raw_detected_by_parent_calibration(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=1)
    renamed = drive.with_name("my_drive")
    drive.rename(renamed)
    assert detect_layout(renamed) == "kitti_raw"


def test_odometry_detected_by_sequences_folder_without_calib(tmp_path, fake):
    seq = fake.make_kitti_odometry(tmp_path, n=1)
    (seq / "calib.txt").unlink()
    assert detect_layout(seq) == "kitti_odometry"
    with pytest.raises(Exception, match=r"calib\.txt"):
        open_sequence(seq)


def test_folder_holding_one_drive_opens_it(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=2)
    seq = open_sequence(tmp_path)
    assert seq.format == "kitti_raw" and seq.path == drive
    fake.make_kitti_raw(tmp_path, n=1, drive="0002")
    with pytest.raises(SourceError, match="holds 2 KITTI raw drives"):
        open_sequence(tmp_path)


def test_drive_name_lookup_via_data_roots(tmp_path, fake, monkeypatch):
    monkeypatch.delenv("TSMAP_DATA", raising=False)
    drive = fake.make_kitti_raw(tmp_path / "data", n=2, drive="0009")
    for name in ("2011_09_26_drive_0009_sync", "2011_09_26_drive_0009"):
        seq = open_sequence(name, data_roots=[tmp_path / "nowhere", tmp_path / "data"])
        assert seq.path == drive and len(seq) == 2


def test_drive_name_lookup_via_env_and_kitti_raw_subfolder(tmp_path, fake, monkeypatch):
    drive = fake.make_kitti_raw(tmp_path / "data" / "kitti_raw", n=1, drive="0009")
    monkeypatch.setenv("TSMAP_DATA", f"{tmp_path / 'empty'}:{tmp_path / 'data'}")
    monkeypatch.chdir(tmp_path)
    assert open_sequence("2011_09_26_drive_0009").path == drive
    # Roots given come first, TSMAP_DATA's are still searched after them.
    assert open_sequence("2011_09_26_drive_0009", data_roots=[tmp_path / "x"]).path == drive


def test_drive_name_not_found_names_roots(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TSMAP_DATA", raising=False)
    with pytest.raises(SourceError, match=r"no data roots.*TSMAP_DATA"):
        open_sequence("2011_09_26_drive_0042")
    with pytest.raises(SourceError, match=rf"not found.*{tmp_path / 'a'}, {tmp_path / 'b'}"):
        open_sequence("2011_09_26_drive_0042_sync", data_roots=[tmp_path / "a", tmp_path / "b"])


def test_unknown_layout_lists_the_layouts(tmp_path):
    (tmp_path / "stuff").mkdir()
    with pytest.raises(SourceError) as err:
        open_sequence(tmp_path / "stuff")
    msg = str(err.value)
    assert "not a known stereo layout" in msg and "\n" not in msg
    for layout in ("kitti_raw", "kitti_odometry", "tartanair", "generic", "image_02/",
                   "calib.txt", "image_left/", "calib.yaml"):
        assert layout in msg


def test_nonexistent_path_and_file(tmp_path):
    with pytest.raises(SourceError, match=r"no such file or folder"):
        open_sequence(tmp_path / "missing")
    f = tmp_path / "a.txt"
    f.write_text("x")
    with pytest.raises(SourceError, match=r"a\.txt: is a file"):
        open_sequence(f)


def test_options_reach_the_loader(tmp_path, fake):
    drive = fake.make_kitti_raw(tmp_path, n=1, camera="gray")
    seq = open_sequence(drive, camera="gray", velodyne_disparity=False, fps=5.0,
                        baseline_m=9.0)  # baseline_m belongs to TartanAir: ignored here
    assert seq.config.camera == "gray" and seq.config.fps == 5.0
    assert seq.calib.baseline_m == pytest.approx(fake.BASELINE + 0.037)
    with pytest.raises(ConfigError, match="bogus"):
        open_sequence(drive, bogus=1)
    from tsmap.app.datasets import GenericConfig

    with pytest.raises(ConfigError, match="KittiRawConfig"):
        open_sequence(drive, config=GenericConfig())


def test_synthetic_passes_options(monkeypatch):
    calls = []

    import dataclasses

    @dataclasses.dataclass
    class SyntheticConfig:
        frames: int = 60
        seed: int = 0
        height: int | None = None

    def make_synthetic(config=None, **overrides):
        calls.append((config, overrides))
        return "the-sequence"

    mod = types.ModuleType("tsmap.app.datasets.synthetic")
    mod.SyntheticConfig, mod.make_synthetic = SyntheticConfig, make_synthetic
    monkeypatch.setitem(sys.modules, "tsmap.app.datasets.synthetic", mod)
    monkeypatch.setattr(datasets, "synthetic", mod, raising=False)
    out = open_sequence("synthetic", frames=4, synthetic={"seed": 3}, camera="gray")
    assert out == "the-sequence"
    assert calls == [(None, {"seed": 3, "frames": 4})]
    with pytest.raises(ConfigError, match="colour"):
        open_sequence("synthetic", synthetic={"colour": 1})


def test_real_synthetic_world_opens():
    pytest.importorskip("tsmap.app.datasets.synthetic")
    seq = open_sequence("synthetic", frames=2, height=96, width=160, seed=1)
    assert len(seq) == 2 and seq.calib.width == 160 and seq.calib.height == 96
    assert "synthetic" in describe(seq)
    # the world's own check, named under the synthetic options
    with pytest.raises(ConfigError, match=r"^synthetic\.height=50: expected an integer >= 96"):
        open_sequence("synthetic", frames=2, height=50)


def test_describe_fake_drive(tmp_path, fake):
    pts = fake.velo_points_for_pixels([(20, 10, 5.0)], fake.fake_rect_from_velo())
    drive = fake.make_kitti_raw(tmp_path, n=3, oxts=[(2.0 * i, 0.0, 0.0) for i in range(3)],
                                velodyne={0: pts, 2: pts})
    text = describe(open_sequence(drive))
    lines = dict(line.split(None, 1) if " " in line else (line, "") for line in
                 (x.replace("GT ", "GT_").replace("OXTS path", "OXTS_path")
                  .replace("Velodyne scans", "Velodyne_scans") for x in text.splitlines()))
    assert lines["format"].strip() == "kitti_raw"
    assert lines["frames"].strip() == "3"
    assert lines["size"].strip() == f"{fake.W}x{fake.H}"
    assert lines["baseline"].strip() == "0.5000 m"
    assert lines["GT_poses"].strip() == "yes"
    assert lines["GT_disparity"].strip() == "2 frames (0, 2)"
    assert lines["OXTS_path"].strip() == "4.0 m over the 3 frames"
    assert lines["Velodyne_scans"].strip() == "2"
    assert f"{2 * fake.STAMP_STEP_S:.2f} s" in lines["duration"]


def test_describe_real_drive(real_drive):
    text = describe(open_sequence(real_drive))
    for expected in ("kitti_raw", "frames          51", "1242x375", "fx 721.5377",
                     "0.5327 m", "GT poses        yes", "11 frames (0, 5, 10,",
                     "Velodyne scans  11"):
        assert expected in text, (expected, text)
    length = float(text.split("OXTS path")[1].split()[0])
    assert 50.0 < length < 60.0
    assert np.isfinite(length)
