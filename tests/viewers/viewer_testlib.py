"""Helpers of the viewer tests: synthetic frames built by hand, an .rrd reader, and a headless
Chromium for the browser tests."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
from tsmap.core import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.core.geometry import make_pose, rotation_from_axis_angle


def make_calib(width: int = 96, height: int = 32) -> StereoCalib:
    """A KITTI-like calibration scaled to a small image."""
    s = width / 1242.0
    return StereoCalib(fx=721.5 * s, fy=721.5 * s, cx=609.6 * s, cy=172.9 * s,
                       baseline_m=0.54, width=width, height=height)


def make_frame(index: int, calib: StereoCalib, color=(255, 0, 255), with_gt: bool = False
               ) -> tuple[StereoFrame, DepthFrame, PoseEstimate]:
    """Frame ``index``: a flat-coloured pair, a ramp disparity, a camera moving 1 m/frame in z
    with a growing yaw, and (optionally) a ground truth offset by 0.1 m in x."""
    h, w = calib.height, calib.width
    left = np.empty((h, w, 3), np.uint8)
    left[:] = color
    right = left.copy()
    disparity = np.tile(np.linspace(1.0, 40.0, w, dtype=np.float32), (h, 1))
    valid = np.ones((h, w), bool)
    valid[:, : w // 8] = False
    depth_m = np.where(valid, calib.fx_baseline / disparity, 0.0).astype(np.float32)
    rot = rotation_from_axis_angle(np.array([0.0, 1.0, 0.0]) * 0.05 * index)
    world_from_cam = make_pose(rot, np.array([0.0, 0.0, float(index)]))
    gt = None
    if with_gt:
        gt = world_from_cam.copy()
        gt[0, 3] += 0.1
    frame = StereoFrame(index=index, timestamp_s=0.1 * index, left=left, right=right, calib=calib,
                        gt_world_from_cam=gt)
    depth = DepthFrame(disparity=disparity, depth_m=depth_m, valid=valid)
    pose = PoseEstimate(world_from_cam=world_from_cam, valid=index != 1, source="test")
    return frame, depth, pose


def read_rrd(path) -> dict[str, list[dict]]:
    """Every row of the first recording in ``path``, read back with Rerun's own reader:
    {entity path without the leading '/': [row dict, ...]} sorted by the "frame" timeline
    (static rows first)."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(str(path)).stream():
        table = chunk.to_record_batch().to_pylist()
        entity = chunk.entity_path.lstrip("/")
        for row in table:
            row["_static"] = chunk.is_static
        rows.setdefault(entity, []).extend(table)
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: (not r["_static"], r.get("frame") or -1))
    return rows


@contextlib.contextmanager
def served_demo(frames: int = 5, startup_timeout_s: float = 60.0):
    """Run serve_demo.py in its own process on free ports; yield its {"web_url", "grpc_url"}.

    The process (and its process group) is always ended on exit.
    """
    from tsmap.viewers.rerun_viewer import free_port

    here = Path(__file__).resolve().parent
    cmd = [sys.executable, str(here / "serve_demo.py"), "--grpc-port", str(free_port()),
           "--web-port", str(free_port()), "--frames", str(frames)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(here), *filter(None, [os.environ.get("PYTHONPATH")])]))
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        line = _readline(proc, startup_timeout_s)
        if not line:
            raise RuntimeError(f"serve_demo.py did not start: {proc.stderr.read()[-2000:]}")
        yield json.loads(line)
    finally:
        _end(proc)


def _readline(proc: subprocess.Popen, timeout_s: float) -> str:
    result: list[str] = []
    reader = threading.Thread(target=lambda: result.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return result[0] if result else ""


def _end(proc: subprocess.Popen) -> None:
    with contextlib.suppress(OSError):
        proc.stdin.close()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
    for stream in (proc.stdout, proc.stderr):
        with contextlib.suppress(OSError):
            stream.close()


CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # No GPU here: WebGL2 on Chromium's software renderer (SwiftShader).
    "--use-angle=swiftshader", "--use-gl=angle", "--enable-unsafe-swiftshader",
    "--window-size=1400,900")


def require_chromium() -> None:
    """Skip the calling test when Chromium, its driver or selenium is not installed."""
    import pytest

    for binary in (CHROMIUM, CHROMEDRIVER):
        if not os.access(binary, os.X_OK):
            pytest.skip(f"{binary} is missing (apt-get install chromium chromium-driver)")
    pytest.importorskip("selenium", reason="selenium is not installed")


@contextlib.contextmanager
def headless_chromium(profile: Path, renderer_timeout_s: float = 60.0):
    """A selenium driver of a headless Chromium with a fresh profile in ``profile``; the
    browser and its driver are always ended on exit. ``renderer_timeout_s`` bounds a page
    load and every command the page's renderer answers (a screenshot among them)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    service = Service(executable_path=CHROMEDRIVER)
    driver = None
    try:
        driver = webdriver.Chrome(service=service, options=options)
        driver.set_page_load_timeout(renderer_timeout_s)
        yield driver
    finally:
        if driver is not None:
            driver.quit()
        if service.process is not None and service.process.poll() is None:
            service.process.kill()
        shutil.rmtree(profile, ignore_errors=True)


def screenshot_dir() -> Path:
    """Where the browser tests leave their last screenshot (``TSMAP_SCREENSHOT_DIR``)."""
    import tempfile

    out = Path(os.environ.get("TSMAP_SCREENSHOT_DIR", tempfile.gettempdir()))
    out.mkdir(parents=True, exist_ok=True)
    return out
