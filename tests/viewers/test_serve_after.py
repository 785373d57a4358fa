"""How long serve mode keeps serving after a complete run: the setting, its default by
terminal, and the wait that Ctrl-C ends."""

from __future__ import annotations

import math
import os
import signal
import threading
import time

import pytest
from tsmap.core import ConfigError
from tsmap.viewers.base import RerunConfig
from tsmap.viewers.serve import serve_after_run_s, wait_for_interrupt


class _Stream:
    def __init__(self, tty: bool):
        self._tty = tty

    def isatty(self) -> bool:
        return self._tty


@pytest.mark.parametrize(("stdin_tty", "stdout_tty", "expected"),
                         [(True, True, math.inf), (False, True, 0.0), (True, False, 0.0),
                          (False, False, 0.0)])
def test_default_waits_only_on_a_terminal(monkeypatch, stdin_tty, stdout_tty, expected):
    monkeypatch.setattr("sys.stdin", _Stream(stdin_tty))
    monkeypatch.setattr("sys.stdout", _Stream(stdout_tty))
    assert serve_after_run_s(RerunConfig()) == expected


def test_a_set_value_wins_over_the_terminal(monkeypatch):
    monkeypatch.setattr("sys.stdin", _Stream(False))
    assert serve_after_run_s(RerunConfig(serve_after_s=12.5)) == 12.5
    assert serve_after_run_s(RerunConfig(serve_after_s=math.inf)) == math.inf
    monkeypatch.setattr("sys.stdin", _Stream(True))
    monkeypatch.setattr("sys.stdout", _Stream(True))
    assert serve_after_run_s(RerunConfig(serve_after_s=0)) == 0.0


@pytest.mark.parametrize("value", [-1.0, math.nan])
def test_bad_values_are_refused(value):
    with pytest.raises(ConfigError, match="serve_after_s"):
        RerunConfig(serve_after_s=value)


def test_wait_ends_at_its_deadline():
    t0 = time.monotonic()
    assert wait_for_interrupt(0.3) is False
    assert 0.3 <= time.monotonic() - t0 < 2.0  # the wait polls every 0.5 s at most


def test_ctrl_c_ends_the_wait_and_the_handler_comes_back():
    before = signal.getsignal(signal.SIGINT)
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    t0 = time.monotonic()
    try:
        assert wait_for_interrupt(30.0) is True
    finally:
        timer.cancel()
    assert time.monotonic() - t0 < 5.0
    assert signal.getsignal(signal.SIGINT) is before
