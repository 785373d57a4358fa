"""The inputs of each integration, kept on disk so that a map can be fused again at new poses.

One file per integrated frame, ``frame_NNNNNNNN.npz`` (the frame index), holding the depth as
a 16-bit PNG of ``depth_step_m`` units (1 mm, or coarser where depth_max does not fit 16
bits), the colour as a JPEG (quality 95) or a lossless PNG, the per-pixel weight (when one
was given) as an 8-bit PNG of ``weight_scale / 255`` units, the calibration and the pose the
frame was first fused at. The store also keeps, in memory, the integration order and each
frame's current pose; TsdfMap.save writes those into tsdf.npz, so the files a checkpoint
does not list (frames fused after it, which a resumed run fuses again) are removed before
the store takes its next frame.
"""

from __future__ import annotations

import math
import os
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tsmap.core import FrameError, StereoCalib, TsmapError
from tsmap.core.io import atomic_path

__all__ = ["FRAMES_DIRNAME", "FrameStore", "StoredFrame"]

FRAMES_DIRNAME = "map_frames"
"""The folder next to tsdf.npz that a map keeping its frames writes them to."""

ColorCodec = Literal["jpeg", "png"]
_JPEG_QUALITY = 95
# PNG level 1: a third of level 6's encode time for 1.5x its size on a depth image
# (docs/experiments/loop-closure.md, "A map that follows the graph").
_PNG_LEVEL = 1
_MM = 1e-3
_NAME = re.compile(r"frame_(\d{8,})\.npz")


def _cv2():
    import cv2  # imported on first use, like Open3D

    return cv2


def _encode_png(img: np.ndarray) -> np.ndarray:
    ok, buf = _cv2().imencode(".png", img, [_cv2().IMWRITE_PNG_COMPRESSION, _PNG_LEVEL])
    if not ok:
        raise TsmapError(f"PNG encoding of a {img.dtype} image of shape {img.shape} failed")
    return buf.reshape(-1)


def _decode(buf: np.ndarray, path: Path, what: str) -> np.ndarray:
    img = _cv2().imdecode(np.asarray(buf, np.uint8), _cv2().IMREAD_UNCHANGED)
    if img is None:
        raise TsmapError(f"{path}: the stored {what} image does not decode")
    return img


def depth_step_m(depth_max: float) -> float:
    """The depth quantum of a map whose depths reach ``depth_max`` m: 1 mm, or the step that
    fits depth_max into 16 bits."""
    return max(_MM, float(depth_max) / 65535.0)


@dataclass
class StoredFrame:
    """One integration's inputs as read back (depth and weight at their stored precision)."""

    index: int
    depth_m: np.ndarray  # HxW float32, 0 where the integration had no valid depth
    color: np.ndarray  # HxWx3 uint8 RGB
    calib: StereoCalib
    world_from_cam: np.ndarray  # 4x4 float64: the pose it was first fused at
    weight: np.ndarray | None  # HxW float32, None: none was given


class FrameStore:
    """Integration inputs by frame index under ``folder`` (created on first write)."""

    def __init__(self, folder: Path, color: ColorCodec = "jpeg",
                 order: np.ndarray | None = None, poses: np.ndarray | None = None):
        """``order``/``poses``: the frames a checkpoint lists (integration order) and their
        current poses; files of other frames in ``folder`` are removed at the first write."""
        if color not in ("jpeg", "png"):
            raise TsmapError(f"frame store colour codec {color!r}: expected 'jpeg' or 'png'")
        self.folder = Path(folder)
        self.color = color
        self.order: list[int] = [] if order is None else [int(i) for i in order]
        self._poses: dict[int, np.ndarray] = {}
        if poses is not None:
            poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
            if len(poses) != len(self.order):
                raise TsmapError(f"{self.folder}: {len(self.order)} stored frames but "
                                 f"{len(poses)} poses")
            self._poses = {i: p.copy() for i, p in zip(self.order, poses, strict=True)}
        self._cleaned = False
        self._unsynced: list[Path] = []
        self._pending: tuple[int, np.ndarray, int] | None = None
        self._bytes = sum(self._path(i).stat().st_size for i in self.order
                          if self._path(i).is_file())

    # ---------------------------------------------------------------- queries

    def __len__(self) -> int:
        return len(self.order)

    def __contains__(self, index: int) -> bool:
        return int(index) in self._poses

    @property
    def disk_bytes(self) -> int:
        """Bytes of the listed frames' files."""
        return self._bytes

    def pose(self, index: int) -> np.ndarray:
        """The frame's current pose (the one it was last fused at)."""
        return self._poses[int(index)].copy()

    def _path(self, index: int) -> Path:
        return self.folder / f"frame_{int(index):08d}.npz"

    # ---------------------------------------------------------------- writing

    def write(self, index: int, depth_m: np.ndarray, color: np.ndarray, calib: StereoCalib,
              world_from_cam: np.ndarray, weight: np.ndarray | None,
              depth_min: float, depth_max: float) -> None:
        """Write frame ``index``'s inputs (``depth_m`` 0 where invalid, every other depth in
        [depth_min, depth_max]); it joins the store at commit(). A frame already committed is
        refused: a map holds each frame once."""
        index = int(index)
        if index < 0:
            raise FrameError(f"frame index {index}: expected 0 or more")
        if index in self._poses:
            raise FrameError(f"frame {index} is already in the map's frame store "
                             f"({self.folder}); a map fuses each frame once")
        if not self._cleaned:
            self._drop_unlisted()
        step = depth_step_m(depth_max)
        valid = depth_m > 0
        # Quantised depths stay inside the range the integration accepted (and above 0).
        lo = max(1, math.ceil(depth_min / step - 1e-9))
        hi = math.floor(depth_max / step + 1e-9)
        q = np.where(valid, np.clip(np.rint(depth_m.astype(np.float64) / step), lo, hi), 0)
        arrays = {
            "depth": _encode_png(q.astype(np.uint16)),
            "depth_step_m": np.array(step),
            "color": self._encode_color(np.ascontiguousarray(color, np.uint8)),
            "calib": np.array([calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline_m,
                               calib.width, calib.height], np.float64),
            "pose": np.asarray(world_from_cam, np.float64),
        }
        if weight is not None:
            w = np.where(valid, np.asarray(weight, np.float32), 0.0)
            scale = max(1.0, float(w.max(initial=0.0)))
            # A kept pixel keeps a weight above 0 (quantum 1), whatever its size.
            wq = np.where(valid, np.clip(np.rint(w / scale * 255.0), 1, 255), 0)
            arrays.update(weight=_encode_png(wq.astype(np.uint8)),
                          weight_scale=np.array(scale))
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self._path(index)
        # Renamed into place (a crash leaves the old file or the new one); made durable in
        # batches by sync() before a checkpoint lists it.
        with atomic_path(path) as tmp:
            np.savez(tmp, **arrays)
        self._pending = (index, np.asarray(world_from_cam, np.float64).copy(),
                         path.stat().st_size)
        self._unsynced.append(path)

    def commit(self) -> None:
        """The frame last written was fused: it joins the store."""
        if self._pending is None:
            raise TsmapError("frame store: commit() without a frame written")
        index, pose, size = self._pending
        self._pending = None
        self.order.append(index)
        self._poses[index] = pose
        self._bytes += size

    def _encode_color(self, rgb: np.ndarray) -> np.ndarray:
        # The channels go in as they are (no RGB/BGR swap) and come back the same way.
        if self.color == "png":
            return _encode_png(rgb)
        cv2 = _cv2()
        ok, buf = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
        if not ok:
            raise TsmapError(f"JPEG encoding of a colour image of shape {rgb.shape} failed")
        return buf.reshape(-1)

    def _drop_unlisted(self) -> None:
        """Remove frame files the store does not list (fused after the checkpoint it was
        restored from, or by an earlier run into this folder)."""
        if self.folder.is_dir():
            for f in self.folder.glob("frame_*.npz"):
                m = _NAME.fullmatch(f.name)
                if m and int(m.group(1)) not in self._poses:
                    f.unlink()
        self._cleaned = True

    def sync(self) -> None:
        """Make the files written since the last sync durable (before a checkpoint lists
        them)."""
        if not self._unsynced:
            return
        for path in self._unsynced:
            if path.exists():
                fd = os.open(path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
        fd = os.open(self.folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        self._unsynced = []

    def set_poses(self, poses: dict[int, np.ndarray]) -> None:
        """The listed frames' current poses (others keep theirs; unknown indices ignored)."""
        for i, p in poses.items():
            if int(i) in self._poses:
                self._poses[int(i)] = np.asarray(p, np.float64).copy()

    # ---------------------------------------------------------------- reading

    def read(self, index: int) -> StoredFrame:
        """Frame ``index``'s inputs, at its current pose."""
        index = int(index)
        path = self._path(index)
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as err:
            raise TsmapError(f"{path}: frame {index} of the map's frame store is missing or "
                             f"unreadable ({err})") from err
        fx, fy, cx, cy, b, w, h = (float(v) for v in a["calib"])
        calib = StereoCalib(fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=b, width=int(w),
                            height=int(h))
        q = _decode(a["depth"], path, "depth")
        depth = (q.astype(np.float64) * float(a["depth_step_m"])).astype(np.float32)
        color = _decode(a["color"], path, "colour")
        weight = None
        if "weight" in a:
            wq = _decode(a["weight"], path, "weight")
            weight = (wq.astype(np.float64) * (float(a["weight_scale"]) / 255.0)).astype(
                np.float32)
        return StoredFrame(index, depth, color, calib, self.pose(index), weight)

    # ---------------------------------------------------------------- checkpoint

    def arrays(self) -> dict[str, np.ndarray]:
        """What tsdf.npz keeps of the store: the frames in integration order, their current
        poses and the colour codec."""
        return {"frames_order": np.array(self.order, np.int64).reshape(-1),
                "frames_pose": np.array([self._poses[i] for i in self.order],
                                        np.float64).reshape(-1, 4, 4),
                "frames_color": np.array(self.color)}

    @classmethod
    def from_arrays(cls, folder: Path, data: dict) -> FrameStore:
        return cls(folder, str(data["frames_color"]), data["frames_order"], data["frames_pose"])
