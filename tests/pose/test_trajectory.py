"""KITTI and TUM trajectory files: exact round trips, format detection, error messages."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.core.errors import TsmapError
from tsmap.core.geometry import make_pose, rotation_from_axis_angle
from tsmap.pose.trajectory import read_kitti, read_trajectory, read_tum, write_kitti, write_tum


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([make_pose(rotation_from_axis_angle(rng.normal(size=3)),
                               rng.normal(scale=50.0, size=3)) for _ in range(n)])


def test_kitti_round_trip_is_bit_exact(tmp_path):
    poses = _random_poses(25)
    write_kitti(tmp_path / "p.txt", poses)
    back = read_kitti(tmp_path / "p.txt")
    np.testing.assert_array_equal(back, poses)
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert len(lines) == 25 and all(len(line.split()) == 12 for line in lines)
    # Row-major 3x4: the 4th number is tx.
    assert float(lines[3].split()[3]) == poses[3, 0, 3]


def test_tum_round_trip(tmp_path):
    poses = _random_poses(30, seed=1)
    ts = 1_317_000_000.0 + np.cumsum(np.full(30, 0.1037))
    write_tum(tmp_path / "p.tum", ts, poses)
    ts2, back = read_tum(tmp_path / "p.tum")
    np.testing.assert_array_equal(ts2, ts)
    np.testing.assert_allclose(back, poses, atol=1e-12)
    for line in (tmp_path / "p.tum").read_text().splitlines():
        q = np.array([float(v) for v in line.split()[4:]])
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12


def test_detects_format_by_columns(tmp_path):
    poses = _random_poses(4)
    write_kitti(tmp_path / "a.txt", poses)
    write_tum(tmp_path / "b.txt", np.arange(4.0), poses)
    ts, p = read_trajectory(tmp_path / "a.txt")
    assert ts is None and np.allclose(p, poses)
    ts, p = read_trajectory(tmp_path / "b.txt")
    assert np.allclose(ts, np.arange(4.0)) and np.allclose(p, poses)


def test_comments_and_blank_lines_are_skipped(tmp_path):
    poses = _random_poses(2)
    write_kitti(tmp_path / "p.txt", poses)
    text = "# header\n\n" + (tmp_path / "p.txt").read_text()
    (tmp_path / "p.txt").write_text(text)
    np.testing.assert_array_equal(read_kitti(tmp_path / "p.txt"), poses)


@pytest.mark.parametrize("bad, lineno, what", [
    ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", 2, "found 11"),
    ("1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 x 0 0 1 0\n", 3, "not a number"),
    ("1 0 0 0 0 1 0 0 0 0 1 nan\n", 1, "non-finite"),
])
def test_malformed_kitti_line_names_file_and_line(tmp_path, bad, lineno, what):
    path = tmp_path / "bad.txt"
    path.write_text(bad)
    with pytest.raises(TsmapError) as err:
        read_kitti(path)
    assert f"{path}:{lineno}:" in str(err.value) and what in str(err.value)


def test_malformed_tum_line(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 0\n")
    with pytest.raises(TsmapError, match=r"bad.tum:2: zero quaternion"):
        read_tum(path)
    path.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 1\n")
    with pytest.raises(TsmapError, match=r"bad.tum:2: expected 8 numbers"):
        read_tum(path)


def test_missing_file_is_tsmap_error(tmp_path):
    with pytest.raises(TsmapError, match="missing.txt"):
        read_kitti(tmp_path / "missing.txt")


def test_write_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "sub" / "p.txt"
    write_kitti(path, _random_poses(3))
    write_kitti(path, _random_poses(5, seed=3))
    assert len(read_kitti(path)) == 5
    assert sorted(p.name for p in path.parent.iterdir()) == ["p.txt"]
    with pytest.raises(ValueError):
        write_tum(path, np.arange(2.0), _random_poses(3))
