"""A stereo pair of image topics in a ROS 1 bag, a ROS 2 bag (sqlite3, mcap) or an MCAP file.

The pair is ``sensor_msgs/msg/Image`` or ``CompressedImage`` topics, named with
``left_topic`` / ``right_topic`` or found by their names (``left``/``right``, ``cam0``/
``cam1``, ``infra1``/``infra2``) or as the only two image topics of one size. Left and right
messages are paired by header stamp within ``pair_tolerance_s``; frame times are the left
stamps. The calibration is a calib.yaml beside the bag (any form a generic folder takes) or
the pair's ``sensor_msgs/msg/CameraInfo`` topics, a ROS camera_info pair rectified by
:mod:`.rectify`. The messages are indexed once at open (topic, receive time, header stamp),
so any frame is read on its own (resume, evaluation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import CalibrationError, FrameError, SourceError, StereoCalib

from .bag_reader import (
    CAMERA_INFO,
    COMPRESSED,
    IMAGE,
    IMAGE_TYPES,
    BagReader,
    header_stamp_ns,
)
from .base import ImagePairSequence, SequenceInfo, check_pair_size

PAIR_NAMES = (("left", "right"), ("cam0", "cam1"), ("infra1", "infra2"))
"""Name parts that mark a topic as a pair's left and right (first matching one wins)."""

ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3", "mono16", "16UC1")
"""Raw Image encodings read; 8UC3 is taken as bgr8 (OpenCV's order, as cv_bridge writes it)."""


@dataclass
class BagConfig:
    """How to read a stereo pair from a bag."""

    # --- user settings
    left_topic: str = ""
    """Left image topic ('' = found by name: left/right, cam0/cam1, infra1/infra2)."""
    right_topic: str = ""
    """Right image topic ('' = found by name)."""
    calibration: str = "auto"
    """'auto' (calib.yaml beside the bag, else the camera_info topics), 'camera_info', or a
    calibration file's path."""

    # --- advanced
    pair_tolerance_s: float = 0.005
    """Largest left/right header stamp difference of one pair (s). Hardware-triggered pairs
    carry one stamp; software-synced drivers stamp the two eyes a few ms apart. 5 ms is under
    a sixth of the frame period up to 30 fps, so a frame never pairs with its neighbour."""

    def __post_init__(self) -> None:
        from tsmap.core import ConfigError

        if not self.pair_tolerance_s > 0:
            raise ConfigError.field("pair_tolerance_s", self.pair_tolerance_s,
                                    "a stamp difference > 0 (s)")


# ------------------------------------------------------------------------ decoding


def decode_image(msg, msgtype: str, where: str) -> np.ndarray:
    """HxWx3 uint8 RGB of an Image or CompressedImage message (16-bit scaled to 8)."""
    import cv2

    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        if "compresseddepth" in fmt:
            raise FrameError(f"{where}: CompressedImage format {msg.format!r} is not supported; "
                             "expected jpeg or png colour or grey images")
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FrameError(f"{where}: cannot decode the CompressedImage ({msg.format!r}); "
                             "expected jpeg or png data")
        if img.dtype == np.uint16:
            img = (img / 257.0).astype(np.uint8)
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img[:, :, 2::-1])
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise FrameError(f"{where}: image encoding {enc!r} is not supported; expected one of "
                         f"{', '.join(ENCODINGS)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgba8": 4, "bgra8": 4, "rgb8": 3, "bgr8": 3, "8UC3": 3}.get(enc, 1)
    sixteen = enc in ("mono16", "16UC1")
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data,
                         np.uint8)
    row = w * channels * (2 if sixteen else 1)
    if step < row or data.size < step * h:
        raise FrameError(f"{where}: Image of {w}x{h} {enc} holds {data.size} bytes with step "
                         f"{step}; expected step >= {row} and {step * h} bytes")
    rows = data[: step * h].reshape(h, step)[:, :row]
    if sixteen:
        order = ">" if int(msg.is_bigendian) else "<"
        grey = rows.copy().view(order + "u2").reshape(h, w)
        img = (grey / 257.0).astype(np.uint8)
        return np.repeat(img[:, :, None], 3, axis=2)
    img = rows.reshape(h, w, channels)
    if channels == 1:
        return np.repeat(img, 3, axis=2)
    if enc in ("bgr8", "bgra8", "8UC3"):
        return np.ascontiguousarray(img[:, :, 2::-1])
    # rgb8 is the message's own buffer (read-only): the frame gets its own copy
    return np.array(img[:, :, :3], order="C")


# ------------------------------------------------------------------------ topics


def _topic_list(reader: BagReader, types=IMAGE_TYPES) -> str:
    rows = [f"{t.name} ({t.msgtype.rsplit('/', 1)[-1]}, {t.count})"
            for t in reader.topics.values() if types is None or t.msgtype in types]
    return ", ".join(rows) if rows else "none"


def _named_pairs(images: list[str]) -> list[tuple[str, str]]:
    pairs = []
    for a, b in PAIR_NAMES:
        for name in images:
            parts = name.split("/")
            for i, part in enumerate(parts):
                if a in part:
                    other = "/".join(parts[:i] + [part.replace(a, b)] + parts[i + 1:])
                    if other in images and (name, other) not in pairs:
                        pairs.append((name, other))
        if pairs:
            return pairs
    return pairs


def _choose_pair(reader: BagReader, config: BagConfig) -> tuple[str, str]:
    images = [t.name for t in reader.topics.values() if t.msgtype in IMAGE_TYPES]
    path = reader.path
    for flag, name in (("--left-topic", config.left_topic), ("--right-topic",
                                                             config.right_topic)):
        if name and name not in reader.topics:
            raise SourceError(f"{path}: {flag} {name} is not in the bag; its image topics: "
                              f"{_topic_list(reader)}")
        if name and reader.topics[name].msgtype not in IMAGE_TYPES:
            raise SourceError(f"{path}: {flag} {name} is a {reader.topics[name].msgtype}; "
                              f"expected an Image or CompressedImage topic ({_topic_list(reader)})")
    if config.left_topic and config.right_topic:
        return config.left_topic, config.right_topic
    pairs = _named_pairs(images)
    if config.left_topic or config.right_topic:
        pairs = [p for p in pairs if config.left_topic in (p[0], "")
                 and config.right_topic in (p[1], "")]
    if len(pairs) > 1:
        # A driver often records both the raw and the compressed stream: the raw is lossless.
        raw = [p for p in pairs if reader.topics[p[0]].msgtype == IMAGE]
        pairs = raw if raw else pairs
    if len(pairs) > 1:
        names = "; ".join(f"{a} + {b}" for a, b in pairs)
        raise SourceError(f"{path}: several stereo pairs of image topics ({names}); choose one "
                          "with --left-topic and --right-topic")
    if pairs:
        return pairs[0]
    if len(images) == 2 and not (config.left_topic or config.right_topic):
        a, b = sorted(images)
        if _size(reader, a) == _size(reader, b):
            return a, b
    raise SourceError(f"{path}: no stereo pair of image topics (expected left/right, cam0/cam1 "
                      "or infra1/infra2 in the names, two image topics of one size, or "
                      f"--left-topic and --right-topic); it has {_topic_list(reader, None)}")


def _size(reader: BagReader, topic: str) -> tuple[int, int] | None:
    msg = reader.first(topic)
    if msg is None:
        return None
    msgtype = reader.topics[topic].msgtype
    if msgtype == IMAGE:
        return int(msg.width), int(msg.height)
    img = decode_image(msg, msgtype, f"{reader.path}: {topic}")
    return img.shape[1], img.shape[0]


def _camera_info_topic(reader: BagReader, image_topic: str) -> str | None:
    """The CameraInfo topic of an image topic's namespace (or one above it)."""
    parts = image_topic.rstrip("/").split("/")[:-1]
    while parts:
        candidate = "/".join(parts + ["camera_info"])
        t = reader.topics.get(candidate)
        if t is not None and t.msgtype == CAMERA_INFO:
            return candidate
        parts = parts[:-1]
    return None


def _camera_info_mapping(msg) -> dict:
    """A CameraInfo message as the mapping of a camera_info YAML (ROS 1 K D R P, ROS 2 k d r p)."""
    def field(name: str):
        return np.asarray(getattr(msg, name if hasattr(msg, name) else name.upper()),
                          dtype=np.float64)

    model = str(msg.distortion_model) or "plumb_bob"
    D = field("d")
    if D.size == 0 and model == "plumb_bob":
        D = np.zeros(5)  # an undistorted camera's driver may leave D empty
    return {"camera_matrix": field("k").tolist(), "distortion_model": model,
            "distortion_coefficients": D.tolist(), "rectification_matrix": field("r").tolist(),
            "projection_matrix": field("p").tolist(), "image_width": int(msg.width),
            "image_height": int(msg.height)}


# ------------------------------------------------------------------------ pairing


def pair_stamps(left: np.ndarray, right: np.ndarray, tolerance_ns: int
                ) -> list[tuple[int, int]]:
    """(left index, right index) of each left stamp's nearest unused right stamp within the
    tolerance; both arrays sorted. A two-pointer walk: a right message pairs at most once."""
    pairs, j = [], 0
    for i, t in enumerate(left):
        while j < len(right) and right[j] < t - tolerance_ns:
            j += 1
        best = None
        for k in (j, j + 1):
            if k < len(right) and abs(int(right[k]) - int(t)) <= tolerance_ns and (
                    best is None or abs(int(right[k]) - int(t)) < abs(int(right[best]) - int(t))):
                best = k
        if best is not None:
            # the next left stamp might be nearer to this right one: keep it for that one
            if (i + 1 < len(left) and abs(int(left[i + 1]) - int(right[best]))
                    < abs(int(t) - int(right[best]))):
                continue
            pairs.append((i, best))
            j = best + 1
    return pairs


def dropped_frames(stamps_ns: np.ndarray) -> int:
    """Frames missing from a stream of stamps (a camera's frames the bag never got): each gap
    over 1.5 periods (the median gap) counts its missing periods."""
    if len(stamps_ns) < 3:
        return 0
    gaps = np.diff(stamps_ns.astype(np.float64))
    period = float(np.median(gaps))
    if period <= 0:
        return 0
    return int(sum(round(g / period) - 1 for g in gaps if g > 1.5 * period))


# ------------------------------------------------------------------------ the sequence


class BagSequence(ImagePairSequence):
    """A bag's stereo pair of image topics as a rectified stereo sequence."""

    format = "bag"

    def __init__(self, path: str | Path, config: BagConfig | None = None):
        from .bag_reader import bag_path

        self.config = config or BagConfig()
        given = Path(path)
        self.path = bag_path(given) or given
        if not self.path.exists():
            raise SourceError(f"{self.path}: no such file or folder")
        self.reader = BagReader(self.path)
        self.left_topic, self.right_topic = _choose_pair(self.reader, self.config)
        self._index()
        self.left_files = [Path(self.left_topic)] * len(self._left)
        self.right_files = [Path(self.right_topic)] * len(self._right)
        first = self._read_raw(0)
        self._raw_size = (first[0].shape[1], first[0].shape[0])
        self._open_calibration()

    # -------------------------------------------------------------- index and pairs
    def _index(self) -> None:
        entries: dict[str, list[tuple[int, int, int]]] = {self.left_topic: [],
                                                          self.right_topic: []}
        seen: dict[tuple[str, int], int] = {}
        for topic, t, raw in self.reader.scan([self.left_topic, self.right_topic]):
            ordinal = seen.get((topic, t), 0)
            seen[(topic, t)] = ordinal + 1
            entries[topic].append((header_stamp_ns(raw, self.reader.ros1), t, ordinal))
        left = sorted(entries[self.left_topic])
        right = sorted(entries[self.right_topic])
        p = self.path
        for name, side in ((self.left_topic, left), (self.right_topic, right)):
            if not side:
                raise SourceError(f"{p}: image topic {name} has no messages")
        tol = int(round(self.config.pair_tolerance_s * 1e9))
        pairs = pair_stamps(np.array([e[0] for e in left]), np.array([e[0] for e in right]),
                            tol)
        if not pairs:
            raise SourceError(
                f"{p}: no message of {self.left_topic} has one of {self.right_topic} within "
                f"{self.config.pair_tolerance_s * 1e3:g} ms of its header stamp (left "
                f"{_span(left)}, right {_span(right)}); expected one clock for both eyes "
                "(or a larger source.bag.pair_tolerance_s)")
        self._left = [left[i] for i, _ in pairs]
        self._right = [right[j] for _, j in pairs]
        stamps = np.array([e[0] for e in self._left], dtype=np.int64)
        self._stamps_ns = stamps
        self._timestamps = (stamps - stamps[0]) / 1e9
        self.unpaired = (len(left) - len(pairs), len(right) - len(pairs))
        left_stamps = np.array([e[0] for e in left], dtype=np.int64)
        self.dropped = dropped_frames(left_stamps)
        gaps = np.diff(left_stamps)
        self.rate_hz = 1e9 / float(np.median(gaps)) if len(gaps) and np.median(gaps) > 0 \
            else None
        self.pair_offset_ms = float(max(abs(a[0] - b[0]) for a, b in
                                        zip(self._left, self._right, strict=True)) / 1e6)

    # -------------------------------------------------------------- calibration
    def _beside(self) -> Path | None:
        folder = self.path if self.path.is_dir() else self.path.parent
        for candidate in (folder / "calib.yaml", self.path.parent / "calib.yaml"):
            if candidate.is_file():
                return candidate
        return None

    def _open_calibration(self) -> None:
        from .rectify import rectify

        choice = self.config.calibration
        self.rectification = None
        self._identity = False
        """Whether the rectification maps every pixel to itself (camera_info of a rectified
        pair: no distortion, R = I, P = K), so the remap is skipped."""
        self.camera_info_topics: tuple[str, str] | None = None
        if choice not in ("auto", "camera_info"):
            file = Path(choice).expanduser()
            if not file.is_file():
                raise CalibrationError(f"{file}: calibration file is missing (source.bag."
                                       "calibration names it)")
        else:
            file = self._beside() if choice == "auto" else None
        if file is not None:
            self.calib_source = str(file)
            self._calibrate_from_file(file)
            return
        topics = (_camera_info_topic(self.reader, self.left_topic),
                  _camera_info_topic(self.reader, self.right_topic))
        if None in topics or topics[0] == topics[1]:
            folder = self.path if self.path.is_dir() else self.path.parent
            raise CalibrationError(
                f"{self.path}: no calibration: no calib.yaml beside it ({folder}) and no "
                f"sensor_msgs/msg/CameraInfo topic for {self.left_topic} and "
                f"{self.right_topic} (its CameraInfo topics: "
                f"{_topic_list(self.reader, (CAMERA_INFO,))}); expected one of them")
        from .rig import rig_from_mapping

        maps = {}
        for side, topic in zip(("left", "right"), topics, strict=True):
            msg = self.reader.first(topic)
            if msg is None:
                raise CalibrationError(f"{self.path}: CameraInfo topic {topic} has no messages")
            maps[side] = _camera_info_mapping(msg)
        rig = rig_from_mapping(maps, self.path)
        rig.check_image_size(*self._raw_size, Path(self.left_topic))
        self.camera_info_topics = topics  # type: ignore[assignment]
        self.calib_source = f"camera_info topics {topics[0]}, {topics[1]}"
        if all(_is_rectified_topic(t) for t in (self.left_topic, self.right_topic)):
            # A driver's image_rect topics are already remapped to the camera_info's P (whose
            # K and D describe the raw camera): rectifying them again would distort them.
            from .base import calib_from_projections

            self.calib = calib_from_projections(
                rig.given[2], rig.given[3], self.path,
                (f"{topics[0]} P", f"{topics[1]} P"), *self._raw_size)
            self.calib_source += " (their P: the topics are rectified)"
            return
        self.rectification = rectify(rig)
        self.calib = self.rectification.calib
        self._identity = _identity_maps(rig)

    def _calibrate_from_file(self, file: Path) -> None:
        from .generic import _number, read_calib_yaml
        from .rectify import rectify
        from .rig import is_opencv_storage, read_opencv_storage, rig_from_mapping

        if is_opencv_storage(file):
            rig = read_opencv_storage(file)
        else:
            data = read_calib_yaml(file)
            rig = rig_from_mapping(data, file)
            if rig is None:
                fx, fy = _number(data, "fx", file), _number(data, "fy", file)
                cx, cy = _number(data, "cx", file), _number(data, "cy", file)
                baseline = _number(data, "baseline", file)
                if fx <= 0 or fy <= 0 or baseline <= 0:
                    raise CalibrationError(f"{file}: fx, fy and baseline must be > 0 (got "
                                           f"fx={fx}, fy={fy}, baseline={baseline})")
                w, h = self._raw_size
                cw = int(_number(data, "width", file, default=w))
                ch = int(_number(data, "height", file, default=h))
                if (cw, ch) != (w, h):
                    raise CalibrationError(f"{file}: width x height {cw}x{ch} does not match "
                                           f"{self.left_topic} in {self.path} ({w}x{h})")
                self.calib = StereoCalib(fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=baseline,
                                         width=w, height=h)
                return
        rig.check_image_size(*self._raw_size, Path(self.left_topic))
        self.rectification = rectify(rig)
        self.calib = self.rectification.calib

    # -------------------------------------------------------------- frames
    def _read_raw(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for topic, entry in ((self.left_topic, self._left[index]),
                             (self.right_topic, self._right[index])):
            msgtype = self.reader.topics[topic].msgtype
            raw = self.reader.read(topic, entry[1], entry[2])
            msg = self.reader.deserialize(raw, msgtype)
            out.append(decode_image(msg, msgtype, f"{self.path}: {topic} frame {index}"))
        return out[0], out[1]

    def _read_files(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        left, right = self._read_raw(index)
        check_pair_size(left, right, self._raw_size, f"{self.path.name} frame {index}")
        if self.rectification is None or self._identity:
            return left, right
        return self.rectification.remap(left, right)

    # -------------------------------------------------------------- description
    def facts(self) -> dict:
        """What the bag gave: container, topics, pairing, calibration (``tsmap info`` and
        the run folder's ``bag_source.yaml``)."""
        others = [t.name for t in self.reader.topics.values() if t.msgtype in IMAGE_TYPES
                  and t.name not in (self.left_topic, self.right_topic)]
        enc = {t: self.reader.topics[t].msgtype.rsplit("/", 1)[-1]
               for t in (self.left_topic, self.right_topic)}
        return {
            "bag": self.reader.container,
            "rate": (f"{self.rate_hz:.2f} Hz (the left stream's median period)"
                     if self.rate_hz else "one frame"),
            "raw size": f"{self._raw_size[0]}x{self._raw_size[1]}",
            "left topic": f"{self.left_topic} ({enc[self.left_topic]})",
            "right topic": f"{self.right_topic} ({enc[self.right_topic]})",
            "other image topics": ", ".join(others) if others else "none",
            "pairing": (f"within {self.config.pair_tolerance_s * 1e3:g} ms of header stamps, "
                        f"largest offset {self.pair_offset_ms:.3f} ms"),
            "unpaired": f"{self.unpaired[0]} left, {self.unpaired[1]} right",
            "dropped": f"{self.dropped} frames missing from the left stream",
            "calibration": self.calib_source,
            "rectified": ("no (the pair is rectified)" if self.rectification is None
                          else self.rectification.describe()),
        }

    def info(self) -> SequenceInfo:
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=False, gt_disparity_frames=[],
            duration_s=float(self._timestamps[-1]) if len(self) else 0.0, extras=self.facts())

    def run_files(self) -> dict[str, str]:
        """``bag_source.yaml`` (topics, pairing counts, calibration) and, where the pair is
        rectified here, ``rectified_calib.yaml``."""
        import yaml

        facts = dict(self.facts())
        facts.update(path=str(self.path), frames=len(self), unpaired_left=self.unpaired[0],
                     unpaired_right=self.unpaired[1], dropped_frames=self.dropped,
                     first_stamp_ns=int(self._stamps_ns[0]))
        out = {"bag_source.yaml": yaml.safe_dump(facts, sort_keys=False)}
        if self.rectification is not None:
            out["rectified_calib.yaml"] = self.rectification.to_yaml()
        return out


def _is_rectified_topic(topic: str) -> bool:
    """Whether a topic carries rectified images by the ROS convention (``image_rect``,
    ``image_rect_color``, ``image_rect_raw``, and their ``/compressed``)."""
    parts = [p for p in topic.split("/") if p and p != "compressed"]
    return bool(parts) and parts[-1].startswith("image_rect")


def _identity_maps(rig) -> bool:
    R1, R2, P1, P2 = rig.given
    return all(not np.any(c.D) for c in (rig.left, rig.right)) and all(
        np.array_equal(R, np.eye(3)) for R in (R1, R2)) and np.array_equal(
        P1[:, :3], rig.left.K) and np.array_equal(P2[:, :3], rig.right.K)


def _span(entries: list[tuple[int, int, int]]) -> str:
    return f"{entries[0][0] / 1e9:.3f}..{entries[-1][0] / 1e9:.3f} s"
