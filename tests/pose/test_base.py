"""The pose protocol and its defaults, the constant-velocity prior, the factory, lightness of
the package."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import make_pose, relative_pose, rotation_from_axis_angle
from tsmap.core.types import PoseEstimate
from tsmap.pose import (
    ConstantVelocityPrior,
    PoseConfig,
    PoseSource,
    PoseSourceBase,
    make_pose_source,
)
from tsmap.pose.trajectory import write_kitti


def _constant_motion(n: int) -> np.ndarray:
    step = make_pose(rotation_from_axis_angle([0.01, -0.03, 0.002]), [0.1, -0.02, 1.2])
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return np.array(poses)


def test_prior_identity_before_two_poses():
    p = ConstantVelocityPrior()
    np.testing.assert_array_equal(p.predict(), np.eye(4))
    np.testing.assert_array_equal(p.predict_world_from_cam(), np.eye(4))
    p.push(make_pose(translation=[1, 2, 3]))
    np.testing.assert_array_equal(p.predict(), np.eye(4))
    np.testing.assert_allclose(p.predict_world_from_cam()[:3, 3], [1, 2, 3])


def test_prior_exact_on_constant_motion():
    poses = _constant_motion(6)
    p = ConstantVelocityPrior()
    for k in range(5):
        p.push(poses[k])
        if k >= 1:
            # cur_from_prev of the next frame, by the convention inv(T_t) @ T_{t-1}.
            np.testing.assert_allclose(p.predict(), relative_pose(poses[k + 1], poses[k]),
                                       atol=1e-12)
            np.testing.assert_allclose(p.predict_world_from_cam(), poses[k + 1], atol=1e-12)
    assert p.count == 5
    p.reset()
    assert p.last is None and p.count == 0
    np.testing.assert_array_equal(p.predict(), np.eye(4))


def test_unknown_spec_names_value_and_choices():
    with pytest.raises(ConfigError) as err:
        make_pose_source("lidar")
    msg = str(err.value)
    assert "'lidar'" in msg
    for name in ("vo", "kiss", "vo+kiss", "gt", "identity", "file:PATH"):
        assert name in msg


def test_gt_without_ground_truth_is_config_error():
    with pytest.raises(ConfigError, match="gt"):
        make_pose_source("gt")

    class NoGt:
        format = "generic"

        def gt_poses(self):
            return None

    with pytest.raises(ConfigError, match="no ground-truth poses"):
        make_pose_source("gt", sequence=NoGt())


def test_file_spec_errors(tmp_path):
    with pytest.raises(ConfigError, match="needs a path"):
        make_pose_source("file:")
    with pytest.raises(ConfigError, match="no such file"):
        make_pose_source(f"file:{tmp_path / 'missing.txt'}")


def test_factory_builds_every_source(tmp_path):
    path = tmp_path / "poses.txt"
    write_kitti(path, _constant_motion(3))

    class Seq:
        format = "synthetic"

        def gt_poses(self):
            return _constant_motion(3)

        def timestamps(self):
            return np.arange(3) * 0.1

    expected = {"identity": "identity", "gt": "gt", f"file:{path}": "file", "kiss": "kiss",
                "vo": "vo", "vo+kiss": "vo+kiss"}
    offsets = {}
    for spec, name in expected.items():
        src = make_pose_source(spec, sequence=Seq())
        assert isinstance(src, PoseSource) and isinstance(src, PoseSourceBase)
        assert src.name == name
        assert isinstance(src.before_depth, bool) and isinstance(src.needs_depth, bool)
        assert isinstance(src.offset_pending, bool)
        np.testing.assert_array_equal(src.prior(0), np.eye(4))
        assert src.take_revised_poses() == {}
        offsets[name] = src.disparity_offset_px
    assert make_pose_source("VO+KISS").name == "vo+kiss"
    # The sources that estimate the pair's disparity offset hold a float, the others None.
    assert {k: type(v) for k, v in offsets.items()} == {
        "identity": type(None), "gt": type(None), "file": type(None), "kiss": float,
        "vo": float, "vo+kiss": float}
    # Only KISS-ICP, estimating its own offset, makes the pipeline wait for it.
    assert make_pose_source("kiss").offset_pending
    assert not make_pose_source("vo").offset_pending


def test_base_defaults_cover_the_optional_capabilities():
    src = make_pose_source("identity")
    est = PoseEstimate(world_from_cam=np.eye(4), valid=True, source="file")
    assert src.frame_label(est) == "file"  # the estimate's own source
    assert src.snapshot() == {}
    src.restore({})  # nothing saved, nothing to restore
    with pytest.raises(ValueError, match="no state"):
        src.restore({"stats": np.zeros(1)})
    src.continue_with_offset(0.5)
    assert src.disparity_offset_px is None
    with pytest.raises(TypeError):
        PoseSourceBase()  # prior, update and reset have no default


def test_pose_config_checks_its_fields():
    assert PoseConfig().file_tolerance_s == 0.02
    with pytest.raises(ConfigError, match="file_tolerance_s") as err:
        PoseConfig(file_tolerance_s=-1.0)
    assert err.value.key == "file_tolerance_s"


def test_package_import_is_light():
    code = ("import sys, tsmap.pose, tsmap.pose.base, tsmap.pose.factory; "
            "heavy = [m for m in ('kiss_icp', 'cv2', 'scipy', 'torch', 'open3d') "
            "if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""


def test_lazy_exports_resolve():
    import tsmap.pose as pose

    assert pose.read_kitti.__module__ == "tsmap.pose.trajectory"
    assert pose.KeyframeSelector.__module__ == "tsmap.pose.keyframes"
    with pytest.raises(AttributeError):
        _ = pose.does_not_exist
