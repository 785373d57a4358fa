"""The process's memory allocator, set for large-tensor work (glibc's malloc only).

A TemporalStereo forward allocates and frees hundreds of tensors of 1-100 MB a frame. glibc
serves every request above its mmap threshold (128 KiB at start, raised only when a mapped
block is freed) with a fresh mapping and returns it to the system when freed, and it trims
the heap's free top beyond 128 KiB: each frame then touches its whole working set anew, one
page fault per 4 KiB page. Keeping freed memory for reuse removes most of those faults
(``bench/allocator.py`` measures it; docs/experiments/network-speed.md has the record).

The cost: the process keeps its peak heap instead of handing freed memory back at once.
``TSMAP_ALLOCATOR=system`` in the environment leaves glibc's settings alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

# mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD_BYTES = 32 << 20
"""Requests up to this size come from the heap (glibc's upper limit for the threshold)."""
TRIM_THRESHOLD_BYTES = 1 << 30
"""Free memory at the heap's top kept before it is returned to the system."""
TOP_PAD_BYTES = 64 << 20
"""Extra heap grown at once when the heap must grow."""

_mode = "system"  # what this process's allocator runs with, as far as tsmap set it

_SYSTEM = {_M_MMAP_THRESHOLD: 128 << 10, _M_TRIM_THRESHOLD: 128 << 10, _M_TOP_PAD: 128 << 10}
_TUNED = {_M_MMAP_THRESHOLD: MMAP_THRESHOLD_BYTES, _M_TRIM_THRESHOLD: TRIM_THRESHOLD_BYTES,
          _M_TOP_PAD: TOP_PAD_BYTES}


def _mallopt():
    """glibc's mallopt, or None where the C library has none (musl, macOS, Windows)."""
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        return None
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return fn


def set_allocator(mode: str) -> bool:
    """``'tuned'``: keep freed memory for reuse (see the module docstring); ``'system'``:
    glibc's starting values, fixed (not glibc's own behaviour, whose threshold adapts: that
    only a process that never set them has). Returns whether the C library took them
    (False off glibc)."""
    if mode not in ("tuned", "system"):
        raise ValueError(f"allocator mode {mode!r}: expected 'tuned' or 'system'")
    fn = _mallopt()
    if fn is None:
        return False
    global _mode
    values = _TUNED if mode == "tuned" else _SYSTEM
    ok = all(fn(param, value) == 1 for param, value in values.items())
    if ok:
        _mode = mode
    return ok


def allocator_mode() -> str:
    """``'tuned'`` once :func:`set_allocator` set tsmap's settings in this process, else
    ``'system'`` (recorded in run.json, since the network's time depends on it)."""
    return _mode


def tune_allocator() -> bool:
    """Set the allocator for tensor work unless ``TSMAP_ALLOCATOR=system``; returns whether
    it was set. tsmap's commands call it at start; a program using tsmap as a library
    decides for its own process."""
    if os.environ.get("TSMAP_ALLOCATOR", "").strip().lower() == "system":
        return False
    return set_allocator("tuned")
