"""Atomic file writes: an interrupted run leaves either the old file or the new one."""

from __future__ import annotations

from pathlib import Path

from tsmap.core.io import atomic_path, write_bytes, write_text

__all__ = ["atomic_path", "write_bytes", "write_json", "write_png", "write_text"]


def write_json(path: Path, data) -> None:
    import json

    write_text(path, json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_png(path: Path, image) -> None:
    """PNG via OpenCV (RGB input for 3-channel images)."""
    import cv2
    import numpy as np

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    write_bytes(path, buf.tobytes())
