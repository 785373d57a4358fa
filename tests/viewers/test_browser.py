"""The served web viewer in a real (headless) Chromium shows what was logged.

Slow: the page downloads the viewer's ~43 MB wasm bundle and renders on the CPU
(SwiftShader). The left image is pure magenta, a colour nothing in Rerun's own UI uses, so
finding enough magenta pixels on a screenshot proves the logged data reached the screen.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from viewer_testlib import headless_chromium, require_chromium, screenshot_dir, served_demo

TIMEOUT_S = 120.0  # 19-28 s on an idle 2-core machine, over 60 s on a loaded one
MIN_MAGENTA_PIXELS = 400

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _magenta_pixels(png: bytes) -> int:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    b, g, r = (bgr[..., i].astype(np.int16) for i in range(3))
    return int(((r > 200) & (b > 200) & (g < 70)).sum())


def test_web_viewer_shows_logged_image(tmp_path):
    require_chromium()
    shot_path = screenshot_dir() / "rerun_browser_screenshot.png"

    with served_demo(frames=5) as info, headless_chromium(tmp_path / "profile") as driver:
        t0 = time.monotonic()
        driver.get(info["web_url"])
        found, png = 0, b""
        while time.monotonic() - t0 < TIMEOUT_S:
            png = driver.get_screenshot_as_png()
            found = _magenta_pixels(png)
            if found >= MIN_MAGENTA_PIXELS:
                break
            time.sleep(2.0)
        elapsed = time.monotonic() - t0
        # One more frame after a pause so the saved picture shows the settled layout.
        time.sleep(3.0)
        png = driver.get_screenshot_as_png()
        shot_path.write_bytes(png)
        print(f"time to content {elapsed:.1f} s, {found} magenta pixels; {shot_path}")
        assert found >= MIN_MAGENTA_PIXELS, (
            f"logged magenta image not on screen after {TIMEOUT_S:.0f} s "
            f"({found} pixels); screenshot: {shot_path}")
