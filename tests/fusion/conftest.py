"""Fixtures of the fusion tests (the analytic worlds live in fusion_testlib)."""

from __future__ import annotations

import pytest
from fusion_testlib import PlaneWorld
from tsmap.core import StereoCalib


@pytest.fixture
def small_calib() -> StereoCalib:
    # KITTI-like focal and baseline at a small size.
    return StereoCalib(fx=180.0, fy=180.0, cx=79.5, cy=47.5, baseline_m=0.54, width=160,
                       height=96)


@pytest.fixture
def wall_world() -> PlaneWorld:
    # A wall 6.03 m ahead and a floor 1.23 m below the first camera (off the voxel grid).
    return PlaneWorld([((0, 0, -1), -6.03), ((0, -1, 0), -1.23)])
