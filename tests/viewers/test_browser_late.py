"""A served run watched by a browser opened late: after ``tsmap run --viewer serve`` has
ended (its folder complete, its summary printed) and from ``tsmap view RUN_DIR`` on a run
saved with ``--viewer save``. Both must show the fused map and the estimated trajectory;
the page is judged by the colour counts of test_browser_run.py (see its docstring).

Slow: each page downloads the viewer's ~43 MB wasm bundle and renders on the CPU.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_browser_run import (
    MIN_MAP_PIXELS,
    MIN_PATH_PIXELS,
    _child_setup,
    _end,
    page_content,
)
from viewer_testlib import require_chromium, screenshot_dir

pytestmark = [pytest.mark.browser, pytest.mark.slow]

FRAMES = 40  # enough path on screen: 125 path pixels were seen 1.4 s (14 frames) into the drive
SIZE = (96, 320)
RUN_TIMEOUT_S = 180.0
TIMEOUT_S = 240.0  # content after 37-50 s (late run), 31 s (view) on this 2-core machine
_KEEPS_SERVING = re.compile(r"the viewer keeps serving (\S+) ")
_VIEW_URL = re.compile(r"Rerun web viewer: open (\S+)")


def _run_cmd(run_dir: Path, viewer: str, *extra: str) -> list[str]:
    h, w = SIZE
    return [sys.executable, "-m", "tsmap.app.cli", "run", "synthetic", "--out", str(run_dir),
            "--frames", str(FRAMES), "--viewer", viewer,
            "--set", f"source.synthetic.frames={FRAMES}",
            "--set", f"source.synthetic.height={h}", "--set", f"source.synthetic.width={w}",
            # A small map keeps the page's intake small (see test_browser_run.py).
            "--set", "viewer.rerun.max_map_points=20000", *extra]


def _start(cmd: list[str], tmp_path: Path, name: str) -> tuple[subprocess.Popen, Path, Path]:
    out_path, err_path = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                cwd=tmp_path, start_new_session=True,
                                preexec_fn=_child_setup)
    return proc, out_path, err_path


def _wait_for(pattern: re.Pattern, path: Path, proc: subprocess.Popen, timeout_s: float
              ) -> str:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        match = pattern.search(path.read_text(errors="replace"))
        if match:
            return match.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    raise AssertionError(f"no {pattern.pattern!r} in {path.name} (exit {proc.poll()}): "
                         f"{path.read_text(errors='replace')[-2000:]}")


def _assert_shown(elapsed: float, est: int, gt: int, grey: int, shot_path: Path) -> None:
    seen = f"{est} estimated-path, {gt} ground-truth-path, {grey} map pixels"
    print(f"time to content {elapsed:.1f} s: {seen}; {shot_path}")
    assert est + gt >= MIN_PATH_PIXELS and grey >= MIN_MAP_PIXELS, (
        f"map or trajectory not on screen after {elapsed:.0f} s ({seen}); "
        f"screenshot: {shot_path}")


def test_browser_opened_after_the_run_still_shows_it(tmp_path):
    require_chromium()
    from tsmap.viewers.rerun_viewer import free_port

    shot_path = screenshot_dir() / "late_viewer.png"
    run_dir = tmp_path / "run"
    # stdin and stdout are not terminals here, so the default would not wait: a bound, not
    # forever, in case the test dies before its Ctrl-C.
    cmd = _run_cmd(run_dir, "serve", "--set", f"viewer.rerun.grpc_port={free_port()}",
                   "--set", f"viewer.rerun.web_port={free_port()}",
                   "--set", "viewer.rerun.serve_after_s=900")
    t_start = time.monotonic()
    proc, out_path, err_path = _start(cmd, tmp_path, "run")
    try:
        url = _wait_for(_KEEPS_SERVING, err_path, proc, RUN_TIMEOUT_S)
        # Only now, the run over: its folder is complete and its summary printed.
        assert json.loads((run_dir / "run.json").read_text())["status"] == "complete"
        assert (run_dir / "cloud.ply").is_file()
        assert "run folder" in out_path.read_text() + err_path.read_text()
        print(f"run ended after {time.monotonic() - t_start:.1f} s")
        content = page_content(url, tmp_path / "profile", shot_path, proc, TIMEOUT_S)
        _assert_shown(*content, shot_path)
        assert proc.poll() is None, "the viewer stopped serving while the page loaded"
        proc.send_signal(signal.SIGINT)  # the run was complete: Ctrl-C is a normal exit
        assert proc.wait(timeout=60) == 0, err_path.read_text()[-2000:]
        print(f"whole test {time.monotonic() - t_start:.1f} s")
    finally:
        _end(proc)


def test_view_serves_a_saved_run(tmp_path):
    require_chromium()
    from tsmap.viewers.rerun_viewer import free_port

    shot_path = screenshot_dir() / "tsmap_view_screenshot.png"
    run_dir = tmp_path / "run"
    t_start = time.monotonic()
    saved = subprocess.run(_run_cmd(run_dir, "save"), capture_output=True, text=True,
                           stdin=subprocess.DEVNULL, cwd=tmp_path, timeout=RUN_TIMEOUT_S)
    assert saved.returncode == 0, saved.stderr[-2000:]
    assert (run_dir / "recording.rrd").is_file()
    print(f"saved run {time.monotonic() - t_start:.1f} s")
    cmd = [sys.executable, "-m", "tsmap.app.cli", "view", str(run_dir),
           "--web-port", str(free_port()), "--grpc-port", str(free_port())]
    proc, out_path, err_path = _start(cmd, tmp_path, "view")
    try:
        url = _wait_for(_VIEW_URL, out_path, proc, 60.0)
        content = page_content(url, tmp_path / "profile", shot_path, proc, TIMEOUT_S)
        _assert_shown(*content, shot_path)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0, err_path.read_text()[-2000:]
        print(f"whole test {time.monotonic() - t_start:.1f} s")
    finally:
        _end(proc)
