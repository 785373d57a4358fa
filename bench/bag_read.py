"""Read and decode cost of a bag source per frame, and the writer of the bags tsmap's tests use.

Usage: python bench/bag_read.py [--size 375x1242] [--frames 20] [--out DIR]

Writes a synthetic street drive of that size as a generic folder (PNG) and as bags (ROS 1
rgb8, ROS 1 png CompressedImage, ROS 1 jpeg, ROS 2 sqlite3 rgb8, ROS 2 mcap rgb8, a bare
MCAP file rgb8), each with camera_info topics, and prints per source: the time to open it
(the index: one pass over the image topics' messages, the first pair decoded, the
rectification maps) and the median time to read one pair (``seq[i]``: the messages read by
their receive time, deserialized, decoded, remapped where the camera_info pair is not already
rectified: the "distorted" bag's is) and, for a bag, the same without the remap, over every
frame in a shuffled order.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np
import yaml

T0 = 1_700_000_000_000_000_000
"""First header stamp (ns): a wall-clock epoch, as a recorded drive has."""
PERIOD = 100_000_000
"""10 fps."""


def _msg(ts, msgtype: str, **fields):
    """A message of ``msgtype`` from fields named in ROS 2's lower case (ROS 1 spells
    CameraInfo's K, D, R, P in capitals)."""
    cls = ts.types[msgtype]
    names = {f.name.lower(): f.name for f in dataclasses.fields(cls)}
    return cls(**{names[k]: v for k, v in fields.items() if k in names})


def _header(ts, stamp_ns: int, frame: str):
    time = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                   nanosec=stamp_ns % 10**9)
    return _msg(ts, "std_msgs/msg/Header", seq=0, stamp=time, frame_id=frame)


def image_msg(ts, rgb: np.ndarray, stamp: int, encoding: str = "rgb8"):
    if encoding in ("png", "jpeg"):
        import cv2

        ok, buf = cv2.imencode("." + encoding, rgb[:, :, ::-1])
        assert ok
        return "sensor_msgs/msg/CompressedImage", _msg(
            ts, "sensor_msgs/msg/CompressedImage", header=_header(ts, stamp, "cam"),
            format=encoding, data=buf.ravel())
    if encoding == "mono8":
        data = rgb[:, :, 1].copy()
    elif encoding == "bgr8":
        data = rgb[:, :, ::-1].copy()
    elif encoding == "mono16":
        data = (rgb[:, :, 1].astype("<u2") * 257).view(np.uint8)
    else:
        data = rgb
    h, w = rgb.shape[:2]
    step = data.reshape(h, -1).shape[1]
    return "sensor_msgs/msg/Image", _msg(
        ts, "sensor_msgs/msg/Image", header=_header(ts, stamp, "cam"), height=h, width=w,
        encoding=encoding, is_bigendian=0, step=step, data=np.ascontiguousarray(data).ravel())


def camera_info_msg(ts, calib, right: bool, stamp: int, d=None):
    K = [calib.fx, 0, calib.cx, 0, calib.fy, calib.cy, 0, 0, 1]
    P = [calib.fx, 0, calib.cx, -calib.fx * calib.baseline_m if right else 0.0,
         0, calib.fy, calib.cy, 0, 0, 0, 1, 0]
    roi = _msg(ts, "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0,
               width=0, do_rectify=False)
    return _msg(ts, "sensor_msgs/msg/CameraInfo", header=_header(ts, stamp, "cam"),
                height=calib.height, width=calib.width, distortion_model="plumb_bob",
                d=np.zeros(5) if d is None else np.asarray(d, float), k=np.array(K, float),
                r=np.eye(3).ravel(),
                p=np.array(P, float), binning_x=0, binning_y=0, roi=roi)


def write_bag(path: Path, kind: str, seq, encoding: str = "rgb8", camera_info: bool = True,
              topics=("/stereo/left/image_raw", "/stereo/right/image_raw"), frames=None,
              right_offset_ns: int = 0, extra=(), drop_right=(), distortion=None) -> Path:
    """``seq``'s frames as a bag of ``kind`` (ros1, sqlite3, mcap; mcapfile: the bare .mcap
    file of an mcap bag). ``extra`` adds (topic, msgtype, message) once."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
        writer = Writer(path if kind != "mcapfile" else path.with_suffix(""), version=9,
                        storage_plugin=plugin)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    conns = {}

    def write(topic, msgtype, msg, t):
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        writer.write(conns[topic], t, serialize(msg, msgtype))

    with writer:
        for topic, msgtype, msg in extra:
            write(topic, msgtype, msg, T0 - 1)
        if camera_info:
            for topic, right in ((topics[0], False), (topics[1], True)):
                ns = topic.rsplit("/", 1)[0]
                write(f"{ns}/camera_info", "sensor_msgs/msg/CameraInfo",
                      camera_info_msg(ts, seq.calib, right, T0, distortion), T0)
        for i in range(len(seq)) if frames is None else frames:
            f = seq[i]
            stamp = T0 + i * PERIOD
            for topic, img, offset in ((topics[0], f.left, 0),
                                       (topics[1], f.right, right_offset_ns)):
                if topic == topics[1] and i in drop_right:
                    continue
                msgtype, msg = image_msg(ts, img, stamp + offset, encoding)
                # receive time a little after the stamp, as a recorder sees it
                write(topic, msgtype, msg, stamp + offset + 3_000_000)
    if kind == "mcapfile":
        folder = path.with_suffix("")
        shutil.move(next(folder.glob("*.mcap")), path)
        shutil.rmtree(folder)
    return path



def write_folder(path: Path, seq) -> Path:
    import cv2

    for side in ("left", "right"):
        (path / side).mkdir(parents=True)
    for i in range(len(seq)):
        f = seq[i]
        cv2.imwrite(str(path / "left" / f"{i:06d}.png"), f.left[:, :, ::-1])
        cv2.imwrite(str(path / "right" / f"{i:06d}.png"), f.right[:, :, ::-1])
    c = seq.calib
    (path / "calib.yaml").write_text(yaml.safe_dump(
        {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baseline": c.baseline_m}))
    stamps = [(T0 + i * PERIOD - T0) / 1e9 for i in range(len(seq))]
    (path / "timestamps.txt").write_text("".join(f"{t!r}\n" for t in stamps))
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="375x1242", help="HxW")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("/tmp/tsmap_bag_read"))
    args = ap.parse_args(argv)
    from tsmap.app.datasets import open_sequence
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic

    h, w = (int(v) for v in args.size.split("x"))
    seq = make_synthetic(SyntheticConfig(frames=args.frames, height=h, width=w, seed=0))
    frames = [seq[i] for i in range(len(seq))]
    cached = _Frames(seq, frames)
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    sources = [("folder (PNG)", write_folder(args.out / "folder", cached))]
    for name, kind, enc, file in (
            ("ROS 1 rgb8", "ros1", "rgb8", "rgb8.bag"), ("ROS 1 png", "ros1", "png", "png.bag"),
            ("ROS 1 rgb8 distorted", "ros1", "rgb8", "distorted.bag"),
            ("ROS 1 jpeg", "ros1", "jpeg", "jpeg.bag"),
            ("ROS 2 sqlite3 rgb8", "sqlite3", "rgb8", "sqlite3"),
            ("ROS 2 mcap rgb8", "mcap", "rgb8", "mcap"),
            ("MCAP file rgb8", "mcapfile", "rgb8", "file.mcap")):
        # "distorted": camera_info with radial distortion, so every pair is remapped
        d = [-0.3, 0.1, 0.0, 0.0, 0.0] if "distorted" in name else None
        sources.append((name, write_bag(args.out / file, kind, cached, encoding=enc,
                                        distortion=d)))
    rng = np.random.default_rng(0)
    print(f"{w}x{h}, {args.frames} frames; median ms per pair over the frames, shuffled")
    print(f"{'source':<20} {'MB':>7} {'open ms':>8} {'read ms':>8} {'no remap':>9}")
    for name, path in sources:
        size = sum(p.stat().st_size for p in ([path] if path.is_file() else path.rglob("*"))
                   if p.is_file()) / 1e6
        t0 = time.perf_counter()
        s = open_sequence(path)
        opened = (time.perf_counter() - t0) * 1e3
        times, raw = [], []
        for i in rng.permutation(len(s)):
            t0 = time.perf_counter()
            s[int(i)]
            times.append((time.perf_counter() - t0) * 1e3)
            if hasattr(s, "_read_raw"):  # a bag: the messages read and decoded, not remapped
                t0 = time.perf_counter()
                s._read_raw(int(i))
                raw.append((time.perf_counter() - t0) * 1e3)
        no_remap = f"{np.median(raw):>9.2f}" if raw else f"{'-':>9}"
        print(f"{name:<20} {size:>7.1f} {opened:>8.1f} {np.median(times):>8.2f} {no_remap}")
    return 0


class _Frames:
    """The drive's frames rendered once, served to every writer."""

    def __init__(self, seq, frames: list):
        self.seq, self.frames = seq, frames

    @property
    def calib(self):
        return self.seq.calib

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int):
        return self.frames[i]


if __name__ == "__main__":
    raise SystemExit(main())
