"""Where compute runs: ``auto`` | ``cpu`` | ``cuda``, decided once for every room."""

from __future__ import annotations

from typing import Literal

from .errors import ConfigError

DeviceName = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")


def choose_device(name: str, cuda_available: bool, key: str = "device") -> str:
    """``cpu`` or ``cuda`` for a configured ``name``; ``cuda`` asked for where the library at
    hand sees no CUDA device is a ConfigError naming ``key``."""
    if name not in DEVICES:
        raise ConfigError.field(key, name, "one of " + ", ".join(DEVICES))
    if name == "cuda" and not cuda_available:
        raise ConfigError.field(key, name, "'auto' or 'cpu' (no CUDA device is available)")
    return "cuda" if name == "cuda" or (name == "auto" and cuda_available) else "cpu"


def torch_device(name: str, key: str = "device"):
    """The torch.device for ``name`` (torch imported here, on first use)."""
    import torch

    return torch.device(choose_device(name, torch.cuda.is_available(), key))
