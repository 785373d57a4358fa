"""Reading ROS 1 bags, ROS 2 bags (sqlite3 or mcap storage) and bare MCAP files with rosbags.

rosbags is pure Python (no ROS installation): it reads every container here, embeds the
standard message types and has writers for tests. It is imported only when a bag is opened.

A :class:`BagReader` lists the bag's topics, scans the messages of some topics once (for the
loader's index) and reads one message again by its receive time: rosbags seeks by time
through each container's own index (ROS 1 chunk index, the sqlite3 timestamp column, MCAP
chunk indexes), so a message's address is its topic, receive time and its ordinal among the
topic's messages of that time. Each thread gets its own open reader: sqlite3 connections
belong to the thread that made them, and the ROS 1 reader keeps one file position.
"""

from __future__ import annotations

import struct
import threading
from dataclasses import dataclass
from pathlib import Path

from tsmap.core import SourceError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)

BAG_EXPECTED = ("a ROS 1 .bag file, a ROS 2 bag folder (metadata.yaml with sqlite3 or mcap "
                "storage) or an .mcap file")


def bag_path(path: Path) -> Path | None:
    """The bag ``path`` names (a ROS 2 bag's folder for one of its storage files), or None
    when it is not a bag."""
    path = Path(path)
    if path.is_dir():
        return path if (path / "metadata.yaml").is_file() else None
    if not path.is_file():
        return None
    suffix = path.suffix.lower()
    if suffix in (".mcap", ".db3") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    if suffix in (".bag", ".mcap"):
        return path
    return None


def _container(path: Path) -> str:
    """What kind of bag ``path`` (from :func:`bag_path`) is."""
    if path.is_dir():
        import yaml

        try:
            meta = yaml.safe_load((path / "metadata.yaml").read_text())
            storage = meta["rosbag2_bagfile_information"]["storage_identifier"]
        except (yaml.YAMLError, KeyError, TypeError) as err:
            raise SourceError(f"{path / 'metadata.yaml'}: not a ROS 2 bag's metadata "
                              f"({type(err).__name__}: {err}); expected {BAG_EXPECTED}") from None
        return f"ROS 2 bag ({storage})"
    return "ROS 1 bag" if path.suffix.lower() == ".bag" else "MCAP file"


class _PerThread(threading.local):
    """Each thread's own reader (a sqlite3 connection serves only the thread that opened it)."""

    reader = None


@dataclass
class Topic:
    name: str
    msgtype: str
    count: int


def header_stamp_ns(raw: bytes | memoryview, ros1: bool) -> int:
    """The header stamp of an Image or CompressedImage message from its first bytes.

    Both messages start with std_msgs/Header: ROS 1 writes seq (uint32), then the stamp's sec
    and nsec (uint32, little-endian); ROS 2's CDR writes a 4-byte encapsulation header (its
    second byte 1 for little-endian) and then the stamp (int32 sec, uint32 nanosec). Reading
    12 bytes spares the index from deserializing every image.
    """
    raw = memoryview(raw)
    if ros1:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        order = "<" if raw[1] == 1 else ">"
        sec, nsec = struct.unpack_from(order + "iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


class BagReader:
    """One bag, read through rosbags (see the module docstring)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.container = _container(self.path)
        self.ros1 = self.container == "ROS 1 bag"
        self._local = _PerThread()
        self._opened: list = []
        self._lock = threading.Lock()
        reader = self._reader()
        self.topics: dict[str, Topic] = {}
        for conn in self._connections(reader):
            t = self.topics.setdefault(conn.topic, Topic(conn.topic, conn.msgtype, 0))
            t.count += int(getattr(conn, "msgcount", 0) or 0)
        if not self.ros1 and self.container == "MCAP file":
            self._count_mcap(reader)

    # ------------------------------------------------------------------ opening
    def _open(self):
        """A new open reader: rosbags' AnyReader, or its MCAP storage for a bare file."""
        from rosbags.typesys import Stores, get_typestore

        try:
            if self.container == "MCAP file":
                from rosbags.rosbag2.storage_mcap import McapReader

                reader = McapReader(self.path)
                reader.open()
                reader.typestore = get_typestore(Stores.ROS2_HUMBLE)
                return reader
            from rosbags.highlevel import AnyReader

            store = Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE
            reader = AnyReader([self.path], default_typestore=get_typestore(store))
            reader.open()
            return reader
        except Exception as err:  # rosbags raises its own errors, and struct/OSError ones
            reason = " ".join(str(err).split())[:200] or type(err).__name__
            raise SourceError(f"{self.path}: cannot read the {self.container} ({reason}); "
                              f"expected {BAG_EXPECTED}") from None

    def _reader(self):
        reader = self._local.reader
        if reader is None:
            reader = self._local.reader = self._open()
            with self._lock:
                self._opened.append(reader)
        return reader

    @staticmethod
    def _connections(reader) -> list:
        return list(reader.connections)

    def _count_mcap(self, reader) -> None:
        stats = getattr(reader, "statistics", None)
        counts = getattr(stats, "channel_message_counts", None) or {}
        for conn in reader.connections:
            if conn.id in counts:
                self.topics[conn.topic].count = int(counts[conn.id])

    def close(self) -> None:
        with self._lock:
            opened, self._opened = self._opened, []
        for reader in opened:
            try:
                reader.close()
            except Exception:  # noqa: S110 - closing a reader that failed is not an error here
                pass
        self._local = _PerThread()

    # ------------------------------------------------------------------ reading
    def _conns(self, reader, topics) -> list:
        names = set(topics)
        return [c for c in self._connections(reader) if c.topic in names]

    def scan(self, topics):
        """(topic, receive time ns, raw bytes) of every message of ``topics``, in time order."""
        reader = self._reader()
        conns = self._conns(reader, topics)
        if not conns:
            return
        for conn, t, raw in reader.messages(connections=conns):
            yield conn.topic, int(t), raw

    def read(self, topic: str, time_ns: int, ordinal: int = 0) -> bytes:
        """The raw bytes of ``topic``'s message received at ``time_ns`` (the ``ordinal``-th
        of that time)."""
        reader = self._reader()
        conns = self._conns(reader, [topic])
        n = 0
        for _conn, _t, raw in reader.messages(connections=conns, start=time_ns,
                                               stop=time_ns + 1):
            if n == ordinal:
                return raw
            n += 1
        raise SourceError(f"{self.path}: the message of {topic} at {time_ns} ns is gone "
                          "(the bag changed since it was opened)")

    def first(self, topic: str):
        """The first message of ``topic``, deserialized."""
        for _, _, raw in self.scan([topic]):
            return self.deserialize(raw, self.topics[topic].msgtype)
        return None

    def deserialize(self, raw, msgtype: str):
        reader = self._reader()
        try:
            if self.container == "MCAP file":
                return reader.typestore.deserialize_cdr(raw, msgtype)
            return reader.deserialize(raw, msgtype)
        except Exception as err:
            reason = " ".join(str(err).split())[:200] or type(err).__name__
            raise SourceError(f"{self.path}: a {msgtype} message does not deserialize "
                              f"({reason})") from None
