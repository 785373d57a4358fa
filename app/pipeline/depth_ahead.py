"""The next frames' images and depth, made in worker threads while this frame is posed, fused
and written.

Only for an estimator without temporal state (SGBM, ground truth): its depth of a frame does
not depend on the motion or on any frame before, so making it early changes nothing but when
it is ready. Everything that does depend on the order (the pose source, the disparity offset,
fusion, the loop closer, the files) stays on the caller's thread, in the order of a serial
run, so the run's poses, map and files are those of a serial run. OpenCV's random generator
is per thread, so the pose source's RANSAC draws are unchanged too.

OpenCV's matcher, its image decoders and Open3D's integration release the GIL, so the depth
of the next frames runs beside the pose, fusion and writes of this one. While it does, OpenCV
runs one thread fewer than the cores (on two, one): the caller's thread keeps a core busy, and
OpenCV's split of one matcher call over the cores costs a third more CPU time in all.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

from tsmap.core import FrameError


@dataclass
class AheadResult:
    """A frame read and its depth, as the worker made them."""

    frame: object | None
    """The StereoFrame, or None when it could not be read (``error`` says why)."""
    depth: object | None
    load_ms: float
    depth_ms: float
    error: FrameError | None = None


class DepthAhead:
    """Worker threads that read the next frames and run the estimator on them.

    Two frames are made at once: the estimator, alone on a core, takes longer than the rest
    of a frame's steps, so one worker would leave the caller waiting for it.
    """

    workers = 2
    """Worker threads."""
    frames_ahead = 4
    """The frames in flight at most (images and depth in memory): more than the workers, so
    they keep working while the caller writes a checkpoint."""

    def __init__(self, sequence, estimator) -> None:
        self.sequence = sequence
        self.estimator = estimator
        self._pool: ThreadPoolExecutor | None = None
        self._pending: dict[int, Future] = {}
        self._cv_threads: int | None = None
        """OpenCV's thread count before the workers started (restored by close())."""

    def _work(self, position: int) -> AheadResult:
        t0 = time.perf_counter()
        try:
            frame = self.sequence[position]
        except FrameError as exc:  # the caller skips the frame, in its turn
            return AheadResult(None, None, (time.perf_counter() - t0) * 1e3, 0.0, exc)
        t1 = time.perf_counter()
        depth = self.estimator(frame, None)  # no temporal state: the motion is not used
        return AheadResult(frame, depth, (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3)

    def submit(self, positions) -> None:
        """Start reading the frames at ``positions`` (the next ones, in order; the first
        ``frames_ahead`` are taken) and making their depth. Frames in flight that are not
        among them are dropped."""
        wanted = [int(p) for p in positions][:self.frames_ahead]
        _forget([self._pending.pop(p) for p in list(self._pending) if p not in wanted])
        if not wanted:
            return
        if self._pool is None:
            import cv2

            self._cv_threads = cv2.getNumThreads()
            cv2.setNumThreads(max(1, min(self._cv_threads, _cores() - 1)))
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="tsmap-depth",
                                            initializer=_yield_to_the_caller)
        for position in wanted:
            if position not in self._pending:
                self._pending[position] = self._pool.submit(self._work, position)

    def take(self, position: int) -> AheadResult:
        """Frame ``position`` and its depth: a worker's if one started on it, else made here.
        An error other than an unreadable frame is raised here, as a serial run would."""
        future = self._pending.pop(int(position), None)
        if future is not None:
            return future.result()
        return self._work(int(position))

    def drop(self) -> None:
        """Forget the frames in flight: those not started are cancelled, the others waited
        for, so nothing runs behind the caller (an interrupt waits for two frames at most,
        not four)."""
        futures = list(self._pending.values())
        self._pending.clear()
        _forget(futures)

    def close(self) -> None:
        """Drop the frames in flight, if any (drop()), and stop the workers."""
        self.drop()
        if self._pool is not None:
            import cv2

            self._pool.shutdown(wait=True)
            self._pool = None
            cv2.setNumThreads(self._cv_threads)


def _yield_to_the_caller() -> None:
    """Lower the worker thread's scheduling priority (Linux: a thread's own nice value).

    The caller's thread is the run's critical path: every frame's pose, fusion and files
    pass through it in order. With two workers and the caller on two cores, three threads
    share two cores alike and the caller gets two thirds of one; niced, the workers take
    what the caller leaves.
    """
    import os
    import threading

    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + WORKER_NICE)
    except (AttributeError, OSError):  # not Linux, or not allowed: the same results, slower
        pass


WORKER_NICE = 10
"""How much lower the workers' priority is than the caller's (nice steps)."""


def _cores() -> int:
    """The cores this process may run on."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _forget(futures: list[Future]) -> None:
    """Cancel the frames nobody will use that have not started, then wait for the others;
    their errors, if any, belong to no frame. All are cancelled first: waiting for one
    would free a worker to start the next."""
    running = [f for f in futures if not f.cancel()]
    for future in running:
        try:
            future.result()
        except Exception:  # noqa: BLE001 - the frame was never asked for
            pass
