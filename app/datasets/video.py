"""A stereo video: a folder with ``calib.yaml`` and either one side-by-side file
(``video.<ext>``: left half | right half) or two files (``left.<ext>`` and ``right.<ext>``).

Any container and codec OpenCV's FFmpeg backend decodes (``.mp4``, ``.mkv``, ``.avi``,
``.mov``, ``.webm``). ``calib.yaml`` is what a generic folder takes: the rectified form, or an
unrectified one (OpenCV, ROS camera_info pair, Kalibr), which is then rectified every frame;
for a side-by-side file it describes one half. Frame times come from the container
(``CAP_PROP_POS_MSEC`` of each frame). Opening the folder walks the file's packets once,
without decoding them, to count the frames and read their times (a container's frame count
is an estimate). Frames are decoded in order; a jump (a resumed run starts mid-file) seeks
(``CAP_PROP_POS_FRAMES``: the key frame before, then decoding forward) and checks that the
frame it lands on has the frame's time; where it has not (not every codec seeks exactly),
the file is reopened and decoded forward from its start.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import FrameError, SourceError

from .base import ImagePairSequence, SequenceInfo
from .generic import pinhole_calib, read_calib_yaml
from .rectify import Rectification, rectify
from .rig import is_opencv_storage, read_opencv_storage, rig_from_mapping

VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")


@dataclass
class VideoConfig:
    """How to read a stereo video folder."""

    calib_file: str = "calib.yaml"
    """Calibration file name inside the folder."""


def video_files(folder: Path) -> tuple[Path | None, Path | None, Path | None]:
    """(side-by-side file, left file, right file) of a folder, None where absent."""
    def find(stem: str) -> Path | None:
        hits = [folder / (stem + s) for s in VIDEO_SUFFIXES if (folder / (stem + s)).is_file()]
        return hits[0] if hits else None

    return find("video"), find("left"), find("right")


def is_video_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a stereo video (a video file or a left/right pair)."""
    sbs, left, right = video_files(Path(folder))
    return sbs is not None or (left is not None and right is not None)


class _Stream:
    """One video file decoded in order, with a reopen-and-decode-forward for jumps."""

    def __init__(self, path: Path):
        self.path = path
        self.cap = None
        self.next = 0
        self.times: list[float] = []
        """Each frame's time (ms), once scanned: a seek is checked against it."""
        self.seeks = self.fallbacks = 0

    def _open(self):
        import cv2

        if self.cap is not None:
            self.cap.release()
        self.cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not self.cap.isOpened():
            raise SourceError(f"{self.path}: cannot open the video (unreadable, or no video "
                              "frames in it; expected a file OpenCV's FFmpeg backend decodes: "
                              "mp4, mkv, avi, mov, webm)")
        self.next = 0

    def _seek(self, index: int) -> np.ndarray | None:
        """Frame ``index`` through the container's seek, or None (the stream reopened at its
        start) when the frame it lands on is not the one at that time: OpenCV's seek decodes
        forward from the key frame before, which is exact for most files but not all."""
        import cv2

        if not self.cap.set(cv2.CAP_PROP_POS_FRAMES, index):
            self._open()
            return None
        ok, img = self.cap.read()
        # Times of one file agree to the container's tick; a frame apart is >= 1 ms.
        if ok and img is not None and abs(self.cap.get(cv2.CAP_PROP_POS_MSEC)
                                          - self.times[index]) < 0.5:
            self.next = index + 1
            self.seeks += 1
            return img
        self.fallbacks += 1
        self._open()
        return None

    def scan(self) -> tuple[list[float], tuple[int, int]]:
        """Every frame's time (ms from the container) and the frame size, from one walk."""
        import cv2

        self._open()
        size = (int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        # Raw mode (CAP_PROP_FORMAT -1) reads the packets without decoding them: the same
        # count and times at a fraction of a millisecond a frame (FFV1 decodes in ~70 ms).
        self.cap.set(cv2.CAP_PROP_FORMAT, -1)
        times = []
        while self.cap.grab():
            times.append(float(self.cap.get(cv2.CAP_PROP_POS_MSEC)))
        self._open()
        # Packets come in decoding order; frames are shown in time order (B-frames).
        self.times = sorted(times)
        return self.times, size

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` as HxWx3 uint8 RGB."""
        img = None
        if self.cap is None:
            self._open()
        if index != self.next and self.times:
            img = self._seek(index)
        if img is None:
            if index < self.next:
                self._open()
            while self.next < index:
                if not self.cap.grab():
                    raise FrameError(f"{self.path}: frame {self.next} cannot be decoded")
                self.next += 1
            ok, img = self.cap.read()
            if not ok or img is None:
                raise FrameError(f"{self.path}: frame {index} cannot be decoded (truncated "
                                 "file?)")
            self.next += 1
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img[:, :, 2::-1])


class VideoSequence(ImagePairSequence):
    """A stereo video folder as a rectified stereo sequence (see the module docstring)."""

    format = "stereo_video"

    def __init__(self, path: str | Path, config: VideoConfig | None = None):
        self.config = config or VideoConfig()
        self.path = Path(path)
        if not self.path.is_dir():
            raise SourceError(f"{self.path}: stereo video folder does not exist")
        sbs, left, right = video_files(self.path)
        if sbs is None and (left is None or right is None):
            raise SourceError(f"{self.path}: no stereo video (expected video.mp4 side by side, "
                              "or left.mp4 and right.mp4; any of "
                              f"{', '.join(VIDEO_SUFFIXES)})")
        self.side_by_side = sbs is not None
        self.files = [sbs] if sbs is not None else [left, right]
        self._streams = [_Stream(f) for f in self.files]
        self._lock = threading.Lock()  # the prefetch thread and the caller share the decoders
        scans = [s.scan() for s in self._streams]
        counts = [len(t) for t, _ in scans]
        for f, n in zip(self.files, counts, strict=True):
            if n == 0:
                raise SourceError(f"{f}: the video has no frames (expected at least one)")
        if len(counts) == 2 and counts[0] != counts[1]:
            raise SourceError(f"{self.files[0]}: {counts[0]} frames but {self.files[1]} has "
                              f"{counts[1]}; expected one right frame for each left frame")
        times, (w, h) = scans[0]
        if self.side_by_side:
            if w % 2:
                raise SourceError(f"{sbs}: the frame is {w} pixels wide, expected an even "
                                  "width (left half | right half)")
            w //= 2
        elif scans[1][1] != scans[0][1]:
            raise SourceError(f"{right}: frames are {scans[1][1][0]}x{scans[1][1][1]} but "
                              f"{left}'s are {w}x{h}; expected one size")
        self.raw_size = (w, h)
        t = np.asarray(times, dtype=np.float64) * 1e-3
        self._timestamps = t - t[0]
        self.left_files = list(range(len(t)))  # positions: the base class counts them
        self.right_files = list(range(len(t)))
        self.calib_file = self.path / self.config.calib_file
        self.rectification: Rectification | None = None
        if self.calib_file.is_file() and is_opencv_storage(self.calib_file):
            rig = read_opencv_storage(self.calib_file)
        else:
            data = read_calib_yaml(self.calib_file)
            rig = rig_from_mapping(data, self.calib_file)
        if rig is None:
            half = " (one half of the side-by-side frame)" if self.side_by_side else ""
            self.calib = pinhole_calib(data, self.calib_file, *self.raw_size, self.files[0], half)
        else:
            rig.check_image_size(w, h, self.files[0])
            self.rectification = rectify(rig)
            self.calib = self.rectification.calib
        self._poses = None

    def _read_files(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if self.side_by_side:
                frame = self._streams[0].read(index)
                w = self.raw_size[0]
                left, right = frame[:, :w], frame[:, w:]
            else:
                left, right = (s.read(index) for s in self._streams)
        if self.rectification is not None:
            return self.rectification.remap(np.ascontiguousarray(left),
                                            np.ascontiguousarray(right))
        return np.ascontiguousarray(left), np.ascontiguousarray(right)

    def run_files(self) -> dict[str, str]:
        """``rectified_calib.yaml``: the rectified pair, where the calibration is unrectified."""
        if self.rectification is None:
            return {}
        return {"rectified_calib.yaml": self.rectification.to_yaml()}

    def info(self) -> SequenceInfo:
        ts = self._timestamps
        duration = float(ts[-1] - ts[0]) if len(ts) else 0.0
        w, h = self.raw_size
        extras = {
            "video": (f"side by side in {self.files[0].name}" if self.side_by_side else
                      f"{self.files[0].name} + {self.files[1].name}") + f", raw {w}x{h}",
            "rate": (f"{(len(ts) - 1) / duration:.3f} Hz from the container" if duration > 0
                     else "one frame"),
            "rectified": ("no: calib.yaml is the rectified pair" if self.rectification is None
                          else self.rectification.describe()),
        }
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=False, duration_s=duration,
            extras=extras)
