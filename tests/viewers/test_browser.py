"""The served web viewer in a real (headless) Chromium shows what was logged.

Slow: the page downloads the viewer's ~43 MB wasm bundle and renders on the CPU
(SwiftShader). The left image is pure magenta, a colour nothing in Rerun's own UI uses, so
finding enough magenta pixels on a screenshot proves the logged data reached the screen.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from viewer_testlib import served_demo

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
TIMEOUT_S = 120.0  # 19-28 s on an idle 2-core machine, over 60 s on a loaded one
MIN_MAGENTA_PIXELS = 400

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _magenta_pixels(png: bytes) -> int:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    b, g, r = (bgr[..., i].astype(np.int16) for i in range(3))
    return int(((r > 200) & (b > 200) & (g < 70)).sum())


def test_web_viewer_shows_logged_image(tmp_path):
    for binary in (CHROMIUM, CHROMEDRIVER):
        if not os.access(binary, os.X_OK):
            pytest.skip(f"{binary} is missing (apt-get install chromium chromium-driver)")
    selenium = pytest.importorskip("selenium", reason="selenium is not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    out_dir = Path(os.environ.get("TSMAP_SCREENSHOT_DIR", tempfile.gettempdir()))
    out_dir.mkdir(parents=True, exist_ok=True)
    shot_path = out_dir / "rerun_browser_screenshot.png"
    profile = tmp_path / "chromium-profile"

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--use-angle=swiftshader",
                 "--use-gl=angle", "--enable-unsafe-swiftshader", "--window-size=1400,900",
                 f"--user-data-dir={profile}"):
        options.add_argument(flag)
    assert selenium.__version__

    with served_demo(frames=5) as info:
        service = Service(executable_path=CHROMEDRIVER)
        driver = None
        try:
            driver = webdriver.Chrome(service=service, options=options)
            driver.set_page_load_timeout(60)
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
        finally:
            if driver is not None:
                driver.quit()
            if service.process is not None and service.process.poll() is None:
                service.process.kill()
            shutil.rmtree(profile, ignore_errors=True)
