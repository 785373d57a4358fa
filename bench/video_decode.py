"""The cost of a stereo video source (app/datasets/video.py) per frame at KITTI's size.

Usage: python bench/video_decode.py [DRIVE_DIR] [--frames N] [--repeats R] [--out DIR]

The first N rectified pairs of a KITTI raw drive (image_02 / image_03, 1242x375) are written
as stereo videos with OpenCV's FFmpeg writer: side by side (2484 wide) in FFV1 (.mkv,
lossless), MJPG at quality 100 (.avi) and MPEG-4 part 2 (mp4v, .mp4), and as left.mkv +
right.mkv in FFV1. OpenCV's writer keeps even heights only, so each frame gets one more row
(a copy of the last): 1242x376. Each folder is opened twice: with a rectified calib.yaml
(decoding only) and with an OpenCV stereoCalibrate calibration (the drive's raw cameras
scaled to 1242x376, bench/rectify_kitti.py), which rectifies every frame.

Prints, per video, the ms to open the folder (the one walk that counts the frames and reads
their times) per frame, the median and fastest ms per pair decoded in order (decode and
split; decode, split and rectify), the ms of a jump (a resumed run's first frame: from
frame 0 to the last frame, by a checked seek or decoding forward from the start, and how many
of each), the file size per pair, and whether the frames read back equal the pixels written;
and the same pairs as two PNGs (the generic folder) for reference.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DRIVE = (ROOT / ".." / "shared" / "data" / "kitti_raw" / "2011_09_26"
                 / "2011_09_26_drive_0009_sync")
_spec = importlib.util.spec_from_file_location("rectify_kitti", ROOT / "bench" / "rectify_kitti.py")
rectify_kitti = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rectify_kitti)  # the drive's rig and its OpenCV calib.yaml writer

VIDEOS = (("ffv1_sbs", "video.mkv", "FFV1"), ("mjpg_sbs", "video.avi", "MJPG"),
          ("mp4v_sbs", "video.mp4", "mp4v"), ("ffv1_pair", "left.mkv", "FFV1"))


def load_pairs(drive: Path, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from tsmap.app.datasets.base import read_rgb

    out = []
    for i in range(n):
        pair = [read_rgb(drive / cam / "data" / f"{i:010d}.png") for cam in ("image_02",
                                                                           "image_03")]
        out.append(tuple(np.concatenate([p, p[-1:]], axis=0) for p in pair))  # 376 rows
    return out


def write_folder(folder: Path, name: str, codec: str, pairs) -> None:
    import cv2

    folder.mkdir(parents=True)
    h, w = pairs[0][0].shape[:2]
    if name.startswith("left"):
        streams = {"left.mkv": 0, "right.mkv": 1}
    else:
        streams = {name: None}
    for fname, side in streams.items():
        size = (w, h) if side is not None else (2 * w, h)
        writer = cv2.VideoWriter(str(folder / fname), cv2.VideoWriter_fourcc(*codec), 10.0, size)
        if codec == "MJPG":
            writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
        assert writer.isOpened(), (fname, codec)
        for left, right in pairs:
            img = np.hstack([left, right]) if side is None else (left, right)[side]
            writer.write(np.ascontiguousarray(img[:, :, ::-1]))
        writer.release()


def calibrations(drive: Path, size: tuple[int, int]) -> dict[str, callable]:
    import yaml

    rig = dict(rectify_kitti.drive_rig(drive, 1.0))
    w0, h0 = rig["size"]
    S = np.diag([size[0] / w0, size[1] / h0, 1.0])
    rig.update(K1=S @ rig["K1"], K2=S @ rig["K2"], size=size)

    def rectified(path: Path) -> None:
        path.write_text(yaml.safe_dump({"fx": 721.5377, "fy": 721.5377, "cx": 609.5593,
                                        "cy": 172.854, "baseline": 0.54}))

    return {"rectified": rectified,
            "opencv": lambda path: rectify_kitti.write_opencv_calib(path, rig)}


def ms(v) -> str:
    return f"{1e3 * np.median(v):.1f} ({1e3 * np.min(v):.1f})"


def measure(folder: Path, pairs, repeats: int) -> str:
    from tsmap.app.datasets.video import VideoSequence

    t0 = time.perf_counter()
    seq = VideoSequence(folder)
    opened = (time.perf_counter() - t0) / len(seq)
    per = []
    exact = True
    for _ in range(repeats):
        for i in range(len(seq)):
            t0 = time.perf_counter()
            left, right = seq._read_files(i)
            per.append(time.perf_counter() - t0)
            if seq.rectification is None:
                exact &= bool(np.array_equal(left, pairs[i][0]) and
                              np.array_equal(right, pairs[i][1]))
    jumps = []
    for _ in range(repeats):
        seq._read_files(0)
        t0 = time.perf_counter()
        seq._read_files(len(seq) - 1)
        jumps.append(time.perf_counter() - t0)
    what = "decode+split" if seq.rectification is None else "decode+split+rectify"
    size = sum(f.stat().st_size for f in seq.files) / len(seq) / 1e6
    tail = f", lossless {exact}" if seq.rectification is None else ""
    seeks = sum(st.seeks for st in seq._streams)
    fallbacks = sum(st.fallbacks for st in seq._streams)
    return (f"{what} {ms(per)} ms; open {1e3 * opened:.1f} ms/frame; jump to frame "
            f"{len(seq) - 1} {ms(jumps)} ms ({seeks} seeks, {fallbacks} decoded from the "
            f"start); {size:.2f} MB/pair{tail}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import cv2
    from tsmap.app.datasets.base import read_rgb

    pairs = load_pairs(args.drive, args.frames)
    h, w = pairs[0][0].shape[:2]
    out = args.out or Path(tempfile.mkdtemp(prefix="tsmap_video_"))
    print(f"{args.frames} pairs of {args.drive.name} at {w}x{h}, {args.repeats} passes, "
          f"{cv2.getNumThreads()} OpenCV threads; ms a pair: median (fastest)")
    t = []
    for _ in range(args.repeats):
        for i in range(args.frames):
            t0 = time.perf_counter()
            for cam in ("image_02", "image_03"):
                read_rgb(args.drive / cam / "data" / f"{i:010d}.png")
            t.append(time.perf_counter() - t0)
    print(f"two PNGs (generic folder, 1242x375): decode {ms(t)} ms")
    for label, name, codec in VIDEOS:
        for calib_name, write_calib in calibrations(args.drive, (w, h)).items():
            folder = out / f"{label}_{calib_name}"
            write_folder(folder, name, codec, pairs)
            write_calib(folder / "calib.yaml")
            print(f"{label} ({codec}), {calib_name} calib: {measure(folder, pairs, args.repeats)}",
                  flush=True)
            shutil.rmtree(folder)
    if args.out is None:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
