"""The depth worker: one frame ahead, in its own thread, errors in their frame's turn."""

from __future__ import annotations

import threading

import cv2
import pytest
from tsmap.app.pipeline.depth_ahead import DepthAhead
from tsmap.core import FrameError


class _Sequence:
    def __init__(self, unreadable=()):
        self.unreadable = set(unreadable)
        self.read = []

    def __getitem__(self, position):
        self.read.append(position)
        if position in self.unreadable:
            raise FrameError(f"frame {position}: truncated PNG")
        return f"frame {position}"


class _Estimator:
    def __init__(self, fail_at=None):
        self.fail_at = fail_at
        self.threads = {}

    def __call__(self, frame, cur_from_prev=None):
        assert cur_from_prev is None  # no temporal state: the motion is never passed
        if frame == self.fail_at:
            raise RuntimeError("matcher failed")
        self.threads[frame] = threading.current_thread().name
        return f"depth of {frame}"


def test_a_submitted_frame_is_made_in_the_worker_and_taken_in_turn():
    seq, est = _Sequence(), _Estimator()
    ahead = DepthAhead(seq, est)
    try:
        first = ahead.take(0)  # nothing submitted: made here
        assert (first.frame, first.depth, first.error) == ("frame 0", "depth of frame 0", None)
        assert est.threads["frame 0"] == threading.current_thread().name
        ahead.submit([1, 2, 3])
        got = ahead.take(1)
        assert (got.frame, got.depth) == ("frame 1", "depth of frame 1")
        assert est.threads["frame 1"].startswith("tsmap-depth")
        assert got.load_ms >= 0 and got.depth_ms >= 0
        ahead.submit([2, 3])  # 2 is in flight already: made once
        assert ahead.take(2).depth == "depth of frame 2"
        assert est.threads["frame 2"].startswith("tsmap-depth")
        # Frames in flight that are not asked for any more are dropped; the asked one is made.
        ahead.submit([7])
        assert ahead.take(5).frame == "frame 5"
        ahead.drop()  # 7, never asked for: cancelled, or waited for if it had started
        assert set(seq.read) - {7} == {0, 1, 2, 3, 5}
        assert "frame 5" in est.threads and ahead._pending == {}
    finally:
        ahead.close()


def test_dropped_frames_that_have_not_started_are_cancelled():
    started, gate = threading.Semaphore(0), threading.Event()

    class _Held(_Estimator):
        def __call__(self, frame, cur_from_prev=None):
            started.release()
            assert gate.wait(10)
            return super().__call__(frame, cur_from_prev)

    seq, est = _Sequence(), _Held()
    ahead = DepthAhead(seq, est)
    try:
        ahead.submit([1, 2, 3, 4])  # two workers: 1 and 2 run, 3 and 4 wait
        assert started.acquire(timeout=10) and started.acquire(timeout=10)
        threading.Timer(0.2, gate.set).start()
        ahead.drop()  # 3 and 4 are cancelled, 1 and 2 waited for
        assert sorted(seq.read) == [1, 2] and sorted(est.threads) == ["frame 1", "frame 2"]
        assert ahead.take(3).depth == "depth of frame 3"  # made again when asked for
    finally:
        gate.set()
        ahead.close()


def test_an_unreadable_frame_is_returned_and_other_errors_are_raised_in_turn():
    ahead = DepthAhead(_Sequence(unreadable={3}), _Estimator(fail_at="frame 4"))
    try:
        ahead.submit([3])
        got = ahead.take(3)
        assert got.frame is None and isinstance(got.error, FrameError)
        assert "truncated" in str(got.error)
        ahead.submit([4])  # its error belongs to frame 4: raised when frame 4 is taken
        with pytest.raises(RuntimeError, match="matcher failed"):
            ahead.take(4)
        ahead.submit([4, 5])
        ahead.drop()  # never asked for: its error is nobody's
        assert ahead.take(6).depth == "depth of frame 6"
    finally:
        ahead.close()


def test_opencv_runs_a_thread_fewer_than_the_cores_while_the_worker_runs():
    import os

    before = cv2.getNumThreads()
    ahead = DepthAhead(_Sequence(), _Estimator())
    ahead.submit([0])
    cores = len(os.sched_getaffinity(0))
    assert cv2.getNumThreads() == max(1, min(before, cores - 1))
    ahead.take(0)
    ahead.close()
    assert cv2.getNumThreads() == before
    ahead.close()  # closing twice is harmless
    assert cv2.getNumThreads() == before
