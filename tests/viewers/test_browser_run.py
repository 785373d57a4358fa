"""``tsmap run synthetic --viewer serve``, the real command in its own process, watched in a
headless Chromium: the served page draws the fused map and the estimated trajectory while
the run is still mapping.

What is on screen is told by colour, inside the 3D view (the left three fifths of the page):

* the estimated path is logged orange (255, 140, 0), the ground truth's green (40, 200, 80)
  and drawn over it where the two agree (within centimetres on this street), so the pixels
  of both colours count as the trajectory; no pixel of the synthetic street's images or of
  its fused map comes near either colour, nor does any colour of the turbo map the depth
  cloud is drawn in (:data:`PATH_TOLERANCE` stays below all those distances);
* the street's map is mostly grey (asphalt, walls, window frames), while every turbo colour
  spans at least 41 levels across its channels and the light theme's background and grid lie
  above 200, so dark grey pixels there are map points.

Slow: the page downloads the viewer's ~43 MB wasm bundle and renders on the CPU, while the
run maps on the same cores (at a lower priority, so the page is not starved).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from viewer_testlib import headless_chromium, require_chromium, screenshot_dir

pytestmark = [pytest.mark.browser, pytest.mark.slow]

FRAMES = 1000
"""Far more than the page needs to show the run, so the run is still mapping when it does;
the test then stops it with Ctrl-C."""
SIZE = (96, 320)
STARTUP_TIMEOUT_S = 90.0
# Below selenium's own 120 s read timeout, so a busy page answers with TimeoutException.
RENDERER_TIMEOUT_S = 90.0
TIMEOUT_S = 300.0  # content after 31-200 s on this 2-core machine, with other jobs on it
ESTIMATED_COLOR = (255, 140, 0)  # RerunViewer's trajectory colours
GROUND_TRUTH_COLOR = (40, 200, 80)
PATH_TOLERANCE = 12  # per channel; the street's images and map stay > 30 away, turbo >= 28
MIN_PATH_PIXELS = 100  # both paths; measured 125 at 1.4 s into the drive, then 576-1,689
MIN_MAP_PIXELS = 1000  # measured 1,561-9,426 live; 8 on the magenta demo page (no street)
_URL_LINE = re.compile(r"Rerun web viewer: open (\S+)")


def _counts(png: bytes) -> tuple[int, int, int]:
    """(estimated-path, ground-truth-path, grey map) pixels in the 3D view of a screenshot."""
    import cv2

    rgb = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    h, w = rgb.shape[:2]
    # The 3D view: left of the 3:2 split, below its title bar, above the time panel.
    view = rgb[int(0.09 * h): int(0.95 * h), : int(0.59 * w)].astype(np.int16)
    est, gt = ((np.abs(view - np.array(c)).max(axis=2) <= PATH_TOLERANCE).sum()
               for c in (ESTIMATED_COLOR, GROUND_TRUTH_COLOR))
    top, spread = view.max(axis=2), view.max(axis=2) - view.min(axis=2)
    grey = ((top < 160) & (spread < 30)).sum()
    return int(est), int(gt), int(grey)


def _wait_for_url(proc: subprocess.Popen, stderr_path: Path, timeout_s: float) -> str:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        match = _URL_LINE.search(stderr_path.read_text(errors="replace"))
        if match:
            return match.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    raise AssertionError(f"tsmap run printed no web viewer address (exit {proc.poll()}): "
                         f"{stderr_path.read_text(errors='replace')[-2000:]}")


def _child_setup() -> None:
    """In the child: yield the CPU to the browser, and on Linux be killed when the test process
    dies (a CI timeout kills pytest without running its ``finally``)."""
    os.nice(10)
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _end(proc: subprocess.Popen) -> None:
    """Kill what is left of the run (its whole process group)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


def page_content(url: str, profile: Path, shot_path: Path, proc: subprocess.Popen,
                 timeout_s: float) -> tuple[float, int, int, int]:
    """Open ``url`` and take screenshots until the map and the path are on screen, ``proc``
    ends or ``timeout_s`` is up; the last one is left at ``shot_path``. (seconds, est, gt,
    grey)."""
    from selenium.common.exceptions import TimeoutException

    with headless_chromium(profile, RENDERER_TIMEOUT_S) as driver:
        t0 = time.monotonic()
        driver.get(url)
        est = gt = grey = 0
        png = b""
        while time.monotonic() - t0 < timeout_s and proc.poll() is None:
            try:
                png = driver.get_screenshot_as_png()
            except TimeoutException:  # the page is busy taking in the stream: ask again
                continue
            est, gt, grey = _counts(png)
            if est + gt >= MIN_PATH_PIXELS and grey >= MIN_MAP_PIXELS:
                break
            time.sleep(2.0)
        shot_path.write_bytes(png)
        return time.monotonic() - t0, est, gt, grey


def test_serve_run_shows_map_and_trajectory_live(tmp_path):
    require_chromium()
    from tsmap.viewers.rerun_viewer import free_port

    shot_path = screenshot_dir() / "tsmap_serve_screenshot.png"
    run_dir = tmp_path / "run"
    grpc_port, web_port = free_port(), free_port()
    h, w = SIZE
    cmd = [sys.executable, "-m", "tsmap.app.cli", "run", "synthetic", "--out", str(run_dir),
           "--frames", str(FRAMES), "--viewer", "serve",
           "--set", f"source.synthetic.frames={FRAMES}",
           "--set", f"source.synthetic.height={h}", "--set", f"source.synthetic.width={w}",
           "--set", f"viewer.rerun.grpc_port={grpc_port}",
           "--set", f"viewer.rerun.web_port={web_port}",
           # A map of at most 20k points every 10 frames keeps the page's intake small (the
           # full 300k every 2 frames made a screenshot wait over 60 s for the renderer).
           "--set", "viewer.rerun.max_map_points=20000",
           "--set", "viewer.rerun.announce=true"]  # the address on stderr, unwrapped
    stderr_path = tmp_path / "stderr.txt"
    t_start = time.monotonic()
    with open(tmp_path / "stdout.txt", "w") as out, open(stderr_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                cwd=tmp_path, start_new_session=True,
                                preexec_fn=_child_setup)
    try:
        url = _wait_for_url(proc, stderr_path, STARTUP_TIMEOUT_S)
        assert f"127.0.0.1:{web_port}/" in url and f"%3A{grpc_port}%2Fproxy" in url, url
        elapsed, est, gt, grey = page_content(url, tmp_path / "profile", shot_path, proc,
                                              TIMEOUT_S)
        running = proc.poll() is None
        seen = f"{est} estimated-path, {gt} ground-truth-path, {grey} map pixels"
        print(f"time to content {elapsed:.1f} s: {seen}, run "
              f"{'still mapping' if running else 'ended'}; {shot_path}")
        assert est + gt >= MIN_PATH_PIXELS and grey >= MIN_MAP_PIXELS, (
            f"map or trajectory not on screen after {elapsed:.0f} s ({seen}); "
            f"screenshot: {shot_path}")
        # Seen while the run was still mapping: live, not a finished recording played back.
        assert running, f"the run ended before the page showed it; screenshot: {shot_path}"

        # Ctrl-C with a browser attached: the run saves what it mapped and exits as
        # interrupted, taking the servers down with it.
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 130, (tmp_path / "stdout.txt").read_text()[-2000:]
        assert (run_dir / "cloud.ply").is_file()
        print(f"whole test {time.monotonic() - t_start:.1f} s")
    finally:
        _end(proc)
