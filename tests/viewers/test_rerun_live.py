"""Live modes: connect, spawn and serve, and the fallback to save mode."""

from __future__ import annotations

import socket
import sys
import urllib.request
from urllib.parse import parse_qs, urlsplit

import pytest
from tsmap.core import ViewerError
from tsmap.viewers import NullViewer, RerunConfig, paths
from tsmap.viewers.rerun_viewer import RerunViewer, free_port, open_viewer
from viewer_testlib import make_frame, read_rrd, served_demo


def test_connect_unreachable_fails_after_one_probe_of_its_timeout(calib, monkeypatch):
    """Connect mode asks the port once, with the configured timeout, and gives up: it does
    not hang on a viewer that is not there (the fallback to save mode depends on it)."""
    import tsmap.viewers.rerun_viewer as rv

    probes = []
    probe_port = free_port()
    monkeypatch.setattr(rv, "port_answers", _wrapped(rv.port_answers, probes))
    url = f"rerun+http://127.0.0.1:{probe_port}/proxy"
    with pytest.raises(ViewerError, match="no Rerun viewer answers"):
        RerunViewer(RerunConfig(mode="connect", url=url, connect_timeout_s=0.5), calib)
    assert probes == [("127.0.0.1", probe_port, 0.5)]


def _wrapped(real, calls: list):
    def probe(host, port, timeout_s):
        calls.append((host, port, timeout_s))
        return real(host, port, timeout_s)

    return probe


@pytest.mark.parametrize("url", ["http://127.0.0.1:9876/proxy", "rerun+http://:9876/proxy",
                                 "rerun+http://127.0.0.1:notaport/proxy"])
def test_connect_bad_url(calib, url):
    with pytest.raises(ViewerError, match="URL"):
        RerunViewer(RerunConfig(mode="connect", url=url), calib)


def test_connect_to_a_running_server(calib):
    import rerun as rr

    server = rr.RecordingStream("tsmap-test-server")
    uri = server.serve_grpc(grpc_port=free_port())
    try:
        viewer = RerunViewer(RerunConfig(mode="connect", url=uri), calib)
        assert viewer.grpc_url == uri
        viewer.log_frame(*make_frame(0, calib), {"depth": 1.0})
        viewer.close()
    finally:
        server.disconnect()


def test_connect_falls_back_to_save(tmp_path, calib):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    fallback = tmp_path / "recording.rrd"
    viewer, note = open_viewer(RerunConfig(mode="connect", url=url, connect_timeout_s=0.3),
                               calib, fallback_path=str(fallback))
    assert note is not None and str(fallback) in note and url in note
    assert viewer.config.mode == "save"
    viewer.log_frame(*make_frame(0, calib), {})
    viewer.close()
    assert [r["frame"] for r in read_rrd(fallback)[paths.CAMERA]] == [0]
    with pytest.raises(ViewerError):
        open_viewer(RerunConfig(mode="connect", url=url, connect_timeout_s=0.3), calib)
    null, note = open_viewer(None, calib)
    assert isinstance(null, NullViewer) and note is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="display detection is Linux's")
def test_spawn_without_display_raises(monkeypatch, calib):
    # Without a display the desktop viewer cannot open a window: refuse before starting it,
    # so no process is left behind.
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ViewerError, match="no display"):
        RerunViewer(RerunConfig(mode="spawn", grpc_port=free_port()), calib)


def test_serve_port_in_use(calib):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ViewerError, match=f"port {port}"):
            RerunViewer(RerunConfig(mode="serve", grpc_port=port, web_port=free_port()), calib)


def test_serve_exposes_web_viewer_and_grpc():
    with served_demo(frames=2) as info:
        web = urlsplit(info["web_url"])
        assert web.scheme == "http" and web.hostname == "127.0.0.1"
        assert parse_qs(web.query)["url"] == [info["grpc_url"]]
        grpc = urlsplit(info["grpc_url"])
        assert grpc.scheme == "rerun+http" and grpc.path == "/proxy"
        with urllib.request.urlopen(f"http://127.0.0.1:{web.port}/", timeout=10) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read(4096).lower()
        with socket.create_connection(("127.0.0.1", grpc.port), timeout=5):
            pass


_SPAWN_PROBE = """
import ctypes, os, sys, time
# Become the subreaper of our descendants: the viewer rr.spawn detaches is re-parented to us
# when it dies, so we can reap it instead of leaving a zombie with a PID 1 that never reaps.
ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER
os.environ["DISPLAY"] = ":917"
os.environ.pop("WAYLAND_DISPLAY", None)
sys.path.insert(0, sys.argv[1])
from viewer_testlib import make_calib
from tsmap.core import ViewerError
from tsmap.viewers.rerun_viewer import RerunConfig, RerunViewer, free_port
try:
    RerunViewer(RerunConfig(mode="spawn", grpc_port=free_port(), connect_timeout_s=1.0),
                make_calib())
    print("STARTED")
except ViewerError as exc:
    print("VIEWERERROR", exc)
deadline = time.monotonic() + 10
while time.monotonic() < deadline:
    try:
        pid, _ = os.waitpid(-1, os.WNOHANG)
    except ChildProcessError:
        break
    if pid == 0:
        time.sleep(0.1)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="X11 display and prctl")
def test_spawn_with_unusable_display_raises():
    # A display that does not exist: the viewer process starts, cannot open a window and
    # exits; its port never answers, so spawn mode must say so instead of buffering silently.
    import subprocess
    from pathlib import Path

    here = str(Path(__file__).resolve().parent)
    proc = subprocess.run([sys.executable, "-c", _SPAWN_PROBE, here], capture_output=True,
                          text=True, timeout=60)
    assert "VIEWERERROR" in proc.stdout, proc.stdout + proc.stderr[-2000:]
    assert "did not start listening" in proc.stdout


def test_package_import_is_light():
    import subprocess

    code = ("import sys, tsmap.viewers, tsmap.viewers.rerun_viewer; "
            "print(sorted(m for m in ('rerun', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()
    assert out == "[]"
