"""Ground-truth, file and identity pose sources; keyframe selection."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.core.errors import ConfigError, SourceError
from tsmap.core.geometry import invert, make_pose, rotation_from_axis_angle
from tsmap.core.types import StereoCalib, StereoFrame
from tsmap.pose.keyframes import KeyframeConfig, KeyframeSelector
from tsmap.pose.sources import FilePoses, GroundTruthPoses, IdentityPoses
from tsmap.pose.trajectory import write_kitti, write_tum

CALIB = StereoCalib(fx=100.0, fy=100.0, cx=15.5, cy=11.5, baseline_m=0.5, width=32, height=24)
IMG = np.zeros((24, 32, 3), np.uint8)


def _frame(i: int, t: float | None = None, gt=None) -> StereoFrame:
    return StereoFrame(index=i, timestamp_s=0.1 * i if t is None else t, left=IMG, right=IMG,
                       calib=CALIB, gt_world_from_cam=gt)


def _poses(n: int) -> np.ndarray:
    return np.array([make_pose(rotation_from_axis_angle([0, 0.05 * i, 0]), [0.2 * i, 0, i])
                     for i in range(n)])


class _Seq:
    format = "test"

    def __init__(self, poses):
        self._p = poses

    def gt_poses(self):
        return self._p


def test_gt_is_anchored_at_first_frame_used():
    world = make_pose(rotation_from_axis_angle([0.3, 0.1, 0]), [10, -3, 2])
    poses = world[None] @ _poses(8)
    src = GroundTruthPoses(_Seq(poses))
    out = [src.update(_frame(i), None) for i in range(3, 8)]
    np.testing.assert_allclose(out[0].world_from_cam, np.eye(4), atol=1e-12)
    for k, est in enumerate(out):
        np.testing.assert_allclose(est.world_from_cam, invert(poses[3]) @ poses[3 + k],
                                   atol=1e-12)
        assert est.valid and est.source == "gt"
    # The prior is the last motion, cur_from_prev = inv(T_7) @ T_6.
    np.testing.assert_allclose(src.prior(8), invert(poses[7]) @ poses[6], atol=1e-12)
    assert src.stats["frames"] == 5


def test_gt_prefers_the_frames_own_pose_and_errors_when_none():
    src = GroundTruthPoses()
    T = make_pose(translation=[1, 2, 3])
    assert np.allclose(src.update(_frame(0, gt=T), None).world_from_cam, np.eye(4))
    with pytest.raises(SourceError, match="frame 1"):
        src.update(_frame(1), None)
    with pytest.raises(ConfigError):
        GroundTruthPoses(_Seq(None))


def test_identity_every_frame():
    src = IdentityPoses()
    for i in range(3):
        e = src.update(_frame(i), None)
        assert e.valid and np.array_equal(e.world_from_cam, np.eye(4))
    assert src.before_depth and not src.needs_depth


def test_file_kitti_by_index_and_uncovered_frames(tmp_path):
    poses = _poses(5)
    write_kitti(tmp_path / "p.txt", poses)
    src = FilePoses(tmp_path / "p.txt")
    assert src.format == "kitti" and len(src) == 5
    e1 = src.update(_frame(1), None)
    np.testing.assert_allclose(e1.world_from_cam, np.eye(4), atol=1e-12)
    e4 = src.update(_frame(4), None)
    np.testing.assert_allclose(e4.world_from_cam, invert(poses[1]) @ poses[4], atol=1e-12)
    # Past the end: the nearest (last) pose, marked invalid.
    e9 = src.update(_frame(9), None)
    assert not e9.valid
    np.testing.assert_allclose(e9.world_from_cam, e4.world_from_cam, atol=1e-12)
    assert src.stats["invalid"] == 1


def test_file_tum_by_timestamp_with_tolerance(tmp_path):
    poses = _poses(6)
    stamps = 100.0 + np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    order = [3, 0, 5, 1, 2, 4]  # unsorted on disk
    write_tum(tmp_path / "p.tum", stamps[order], poses[order])
    src = FilePoses(tmp_path / "p.tum", tolerance_s=0.02)
    e = src.update(_frame(0, t=100.105), None)  # nearest: stamp 100.1
    assert e.valid and np.allclose(e.world_from_cam, np.eye(4))
    e = src.update(_frame(1, t=100.39), None)  # nearest: 100.4
    assert e.valid
    np.testing.assert_allclose(e.world_from_cam, invert(poses[1]) @ poses[4], atol=1e-9)
    e = src.update(_frame(2, t=100.45), None)  # 0.05 s from any line: nearest, invalid
    assert not e.valid
    # Sequence timestamps, when given, replace the frames' own.
    src2 = FilePoses(tmp_path / "p.tum", timestamps=stamps)
    e = src2.update(_frame(2, t=-1.0), None)
    assert e.valid and np.allclose(e.world_from_cam, np.eye(4))


def test_keyframes_by_motion():
    ks = KeyframeSelector(translation_m=0.5, rotation_deg=10.0)
    assert ks.is_keyframe(np.eye(4))
    assert not ks.is_keyframe(make_pose(translation=[0, 0, 0.3]))
    assert ks.is_keyframe(make_pose(translation=[0, 0, 0.6]))
    assert not ks.is_keyframe(make_pose(translation=[0, 0, 0.9]))  # 0.3 from the last one
    turn = make_pose(rotation_from_axis_angle([0, np.radians(11), 0]), [0, 0, 0.6])
    assert ks.is_keyframe(turn)
    assert ks.count == 3
    ks.reset()
    assert ks.is_keyframe(turn)


def test_keyframes_zero_thresholds_take_every_frame():
    ks = KeyframeSelector.from_config(KeyframeConfig(translation_m=0.0, rotation_deg=0.0))
    assert all(ks.is_keyframe(np.eye(4)) for _ in range(4))
    with pytest.raises(ConfigError):
        KeyframeSelector(translation_m=-1)


def _pipeline_rule(translation_m: float, rotation_deg: float, poses) -> list[bool]:
    """The keyframe rule the pipeline's fusion kept, written out from its definition: the
    first pose, then every pose whose motion since the last keyframe reaches either bound."""
    from tsmap.core.geometry import relative_pose, rotation_angle

    last, out = None, []
    for T in poses:
        if last is None:
            take = True
        else:
            rel = relative_pose(last, T)
            take = (np.linalg.norm(rel[:3, 3]) >= translation_m
                    or rotation_angle(rel) >= np.radians(rotation_deg))
        if take:
            last = T
        out.append(bool(take))
    return out


def test_keyframes_decide_as_the_fusion_rule_did():
    rng = np.random.default_rng(5)
    poses, T = [], np.eye(4)
    for _ in range(300):
        # Steps around the thresholds, so both bounds decide some frames.
        step = make_pose(rotation_from_axis_angle(rng.normal(0.0, np.radians(3.0), 3)),
                         rng.normal(0.0, 0.04, 3))
        T = T @ step
        poses.append(T.copy())
    for translation_m, rotation_deg in ((0.1, 15.0), (0.0, 0.0), (0.05, 4.0), (1e9, 5.0)):
        ks = KeyframeSelector(translation_m, rotation_deg)
        got = [ks.is_keyframe(T) for T in poses]
        assert got == _pipeline_rule(translation_m, rotation_deg, poses)
        assert 0 < sum(got) and ks.count == sum(got)
    assert sum(_pipeline_rule(0.05, 4.0, poses)) < len(poses)


def test_keyframes_snapshot_and_restore_continue_the_decisions():
    poses = [make_pose(translation=[0, 0, 0.04 * k]) for k in range(12)]
    ks = KeyframeSelector(0.1, 15.0)
    assert ks.snapshot().shape == (0, 4)
    decided = [ks.is_keyframe(T) for T in poses[:7]]
    assert decided == [True, False, False, True, False, False, True]  # every 0.12 m
    saved = ks.snapshot()
    np.testing.assert_array_equal(saved, poses[6])
    resumed = KeyframeSelector(0.1, 15.0)
    resumed.restore(saved)
    assert [resumed.is_keyframe(T) for T in poses[7:]] == [ks.is_keyframe(T) for T in poses[7:]]
    empty = KeyframeSelector(0.1, 15.0)
    empty.restore(np.zeros((0, 4)))
    assert empty.last is None and empty.is_keyframe(poses[3])
