import numpy as np
import pytest
from tsmap.core import (
    CalibrationError,
    DepthFrame,
    FrameError,
    PoseEstimate,
    StereoCalib,
    StereoFrame,
    TsmapError,
)


def test_errors_are_tsmap_errors_with_exit_code_2():
    for cls in (CalibrationError, FrameError):
        err = cls("calib.txt: key P_rect_02 missing")
        assert isinstance(err, TsmapError) and err.exit_code == 2
        assert str(err) == "calib.txt: key P_rect_02 missing"


def test_calib_is_frozen_and_K():
    c = StereoCalib(fx=2.0, fy=3.0, cx=4.0, cy=5.0, baseline_m=0.5, width=10, height=8)
    np.testing.assert_array_equal(c.K, [[2, 0, 4], [0, 3, 5], [0, 0, 1]])
    assert c.fx_baseline == 1.0
    with pytest.raises(AttributeError):
        c.fx = 1.0  # type: ignore[misc]


def test_frame_shape_and_defaults():
    c = StereoCalib(fx=1, fy=1, cx=0, cy=0, baseline_m=1, width=4, height=3)
    img = np.zeros((3, 4, 3), np.uint8)
    f = StereoFrame(index=0, timestamp_s=0.0, left=img, right=img, calib=c)
    assert f.shape == (3, 4) and f.gt_disparity is None and f.gt_world_from_cam is None
    d = DepthFrame(np.zeros((3, 4)), np.zeros((3, 4)), np.zeros((3, 4), bool))
    assert d.valid.dtype == bool
    p = PoseEstimate(np.eye(4), True, "gt")
    assert p.valid and p.source == "gt"
