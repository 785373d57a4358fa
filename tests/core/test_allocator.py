"""core.allocator: tsmap's malloc settings are taken by glibc, and can be declined."""

from __future__ import annotations

import platform

import pytest
from tsmap.core import allocator


@pytest.mark.skipif(platform.system() != "Linux" or not platform.libc_ver()[0] == "glibc",
                    reason="mallopt is glibc's")
def test_glibc_takes_both_settings_and_the_env_opt_out_leaves_them(monkeypatch):
    assert allocator.set_allocator("system") is True
    assert allocator.allocator_mode() == "system"
    assert allocator.set_allocator("tuned") is True
    assert allocator.allocator_mode() == "tuned"
    monkeypatch.setenv("TSMAP_ALLOCATOR", "system")
    calls = []
    monkeypatch.setattr(allocator, "set_allocator", lambda mode: calls.append(mode) or True)
    assert allocator.tune_allocator() is False and calls == []
    monkeypatch.setenv("TSMAP_ALLOCATOR", "")
    assert allocator.tune_allocator() is True and calls == ["tuned"]


def test_unknown_mode_and_a_libc_without_mallopt(monkeypatch):
    with pytest.raises(ValueError, match="'fast'"):
        allocator.set_allocator("fast")
    monkeypatch.setattr(allocator, "_mallopt", lambda: None)
    assert allocator.set_allocator("tuned") is False
