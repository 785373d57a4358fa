"""Cost of RerunViewer.log_frame in save mode at KITTI size, and .rrd bytes per frame.

    python tests/viewers/bench_log_frame.py [--frames 20] [--scale 0.5] [--jpeg 85]

Uses the real KITTI drive in ../shared/data when present (realistic JPEG sizes, SGBM
disparity), else synthetic 1242x375 frames. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from tsmap.core import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.core.geometry import make_pose
from tsmap.viewers.rerun_viewer import RerunConfig, RerunViewer

DRIVE = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti_raw"
         / "2011_09_26" / "2011_09_26_drive_0009_sync")


def load_pairs(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    left_dir, right_dir = DRIVE / "image_02" / "data", DRIVE / "image_03" / "data"
    files = sorted(left_dir.glob("*.png"))[:n]
    if not files:
        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
        return [(img, img)] * n
    pairs = []
    for f in files:
        left = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
        right = cv2.cvtColor(cv2.imread(str(right_dir / f.name)), cv2.COLOR_BGR2RGB)
        pairs.append((left, right))
    return pairs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--jpeg", type=int, default=85, help="0 = raw images")
    args = ap.parse_args()

    pairs = load_pairs(args.frames)
    h, w = pairs[0][0].shape[:2]
    calib = StereoCalib(fx=721.5, fy=721.5, cx=609.6, cy=172.9, baseline_m=0.54, width=w,
                        height=h)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5)
    inputs = []
    for i, (left, right) in enumerate(pairs):
        gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right))
        disp = sgbm.compute(gl, gr).astype(np.float32) / 16.0
        valid = disp > 0
        depth = np.where(valid, calib.fx_baseline / np.maximum(disp, 1e-3), 0).astype(np.float32)
        frame = StereoFrame(index=i, timestamp_s=0.1 * i, left=left, right=right, calib=calib)
        pose = PoseEstimate(make_pose(None, [0.0, 0.0, float(i)]), True, "bench")
        inputs.append((frame, DepthFrame(disp, depth, valid), pose))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.rrd"
        cfg = RerunConfig(mode="save", path=str(path), image_scale=args.scale,
                          jpeg_quality=args.jpeg or None)
        viewer = RerunViewer(cfg, calib)
        viewer.close()
        empty = path.stat().st_size
        path.unlink()
        viewer = RerunViewer(cfg, calib)
        times = []
        cpu0 = time.process_time()
        for frame, depth, pose in inputs:
            t0 = time.perf_counter()
            viewer.log_frame(frame, depth, pose, {"depth": 100.0, "pose": 10.0, "fusion": 20.0},
                             {"translation_m": 0.1, "rotation_deg": 0.2})
            times.append((time.perf_counter() - t0) * 1e3)
        cpu_ms = (time.process_time() - cpu0) * 1e3 / len(inputs)
        t0 = time.perf_counter()
        viewer.close()
        close_ms = (time.perf_counter() - t0) * 1e3
        size = path.stat().st_size
    t = np.array(times[1:]) if len(times) > 1 else np.array(times)
    src = "KITTI drive 0009" if (DRIVE / "image_02").is_dir() else "synthetic noise"
    print(f"{len(inputs)} frames {w}x{h} ({src}), image_scale={args.scale}, jpeg={args.jpeg}")
    print(f"log_frame ms: mean {t.mean():.2f}  median {np.median(t):.2f}  max {t.max():.2f}"
          f"  (first frame {times[0]:.2f})")
    print(f"process CPU ms per frame (all threads, incl. rerun's writer): {cpu_ms:.2f}")
    print(f"close ms: {close_ms:.1f}")
    print(f".rrd: {size} bytes total, {(size - empty) / len(inputs) / 1024:.1f} KiB per frame")


if __name__ == "__main__":
    sys.exit(main())
