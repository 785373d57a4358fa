"""Live modes: connect, spawn and serve, and the fallback to save mode."""

from __future__ import annotations

import socket
import sys
import time
import urllib.request
from urllib.parse import parse_qs, urlsplit

import pytest
from tsmap.core import ViewerError
from tsmap.viewers import NullViewer, RerunConfig, paths
from tsmap.viewers.rerun_viewer import RerunViewer, free_port, open_viewer
from viewer_testlib import make_frame, read_rrd, served_demo


def test_connect_unreachable_fails_fast(calib):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    t0 = time.monotonic()
    with pytest.raises(ViewerError, match="no Rerun viewer answers"):
        RerunViewer(RerunConfig(mode="connect", url=url, connect_timeout_s=0.5), calib)
    assert time.monotonic() - t0 < 3.0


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
