"""Fixtures of the viewer tests (helpers live in viewer_testlib.py)."""

from __future__ import annotations

import pytest
from tsmap.core import StereoCalib
from viewer_testlib import make_calib


@pytest.fixture
def calib() -> StereoCalib:
    """A KITTI-like calibration scaled to 96x32."""
    return make_calib()
