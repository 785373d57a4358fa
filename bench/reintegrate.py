"""A map that follows a corrected trajectory: the cost of keeping the frames and fusing them
again (TsdfMap(frames_dir=...).reintegrate) on a synthetic drive in KITTI raw layout.

Usage: python bench/reintegrate.py DRIVE OUT [--first 300] [--last 850] [--voxel 0.1]
       [--rolling] [--color jpeg|png] [--drift-deg-per-100m 1.0]

Depth from the ground-truth disparity (moving objects masked), fused at an odometry-like
trajectory (the ground truth bent by a yaw growing with the distance driven, the drift a
loop closure removes), then fused again at the ground-truth poses. Prints one JSON line:
per-frame time of the first pass and of its frame-store writes, the store's bytes per frame,
the rebuild's time (total, per frame, of which reading the store), the grid's memory, and the
process's peak resident memory during each phase (sampled every 10 ms). ``--rolling``: a
rolling map (derived radius) streaming its rolled-out parts to OUT/map_parts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np


class PeakRss:
    """The process's peak resident memory between start() and stop(), sampled."""

    def __init__(self, period_s: float = 0.01):
        self.period_s = period_s
        self._page = os.sysconf("SC_PAGE_SIZE")

    def now(self) -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self._page

    def start(self) -> None:
        self.peak = self.now()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.peak = max(self.peak, self.now())

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return max(self.peak, self.now())


def drifted(gt: np.ndarray, deg_per_100m: float) -> np.ndarray:
    """The trajectory with a yaw error growing with the distance driven (about the camera's
    y axis, the vertical), accumulated as odometry accumulates its heading error."""
    from tsmap.core.geometry import invert, make_pose, rotation_from_axis_angle

    out = [gt[0].copy()]
    for i in range(1, len(gt)):
        step = invert(gt[i - 1]) @ gt[i]
        yaw = np.radians(deg_per_100m) * np.linalg.norm(step[:3, 3]) / 100.0
        out.append(out[-1] @ make_pose(rotation_from_axis_angle([0.0, yaw, 0.0]),
                                       None) @ step)
    return np.stack(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--first", type=int, default=300)
    ap.add_argument("--last", type=int, default=850)
    ap.add_argument("--voxel", type=float, default=0.1)
    ap.add_argument("--rolling", action="store_true")
    ap.add_argument("--color", choices=("jpeg", "png"), default="jpeg")
    ap.add_argument("--drift-deg-per-100m", type=float, default=1.0)
    args = ap.parse_args(argv)

    from tsmap.app.datasets.kitti_raw import KittiRawSequence
    from tsmap.fusion import framestore
    from tsmap.fusion.tsdf import TsdfConfig, TsdfMap

    seq = KittiRawSequence(args.drive)
    frames = range(args.first, min(args.last, len(seq)))
    gt = seq.gt_poses()
    odo = drifted(gt[args.first:frames.stop], args.drift_deg_per_100m)
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = TsdfConfig(voxel_size=args.voxel, rolling_radius_m=0.0 if args.rolling else None)
    tsdf = TsdfMap(cfg, parts_dir=args.out / "map_parts" if args.rolling else None,
                   frames_dir=args.out / "map_frames", frames_color=args.color)
    timers = {"write": 0.0, "read": 0.0}

    def timed(name, fn):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                timers[name] += time.perf_counter() - t0
        return wrapper

    framestore.FrameStore.write = timed("write", framestore.FrameStore.write)
    framestore.FrameStore.read = timed("read", framestore.FrameStore.read)
    rss = PeakRss()
    rss_start = rss.now()
    rss.start()
    load_s = 0.0
    t_all = time.perf_counter()
    for k, i in enumerate(frames):
        t0 = time.perf_counter()
        f = seq[i]
        disp = f.gt_disparity
        depth = np.where(disp > 0, f.calib.fx_baseline / np.maximum(disp, 1e-6), 0.0)
        if f.gt_dynamic is not None:
            depth[f.gt_dynamic] = 0.0
        load_s += time.perf_counter() - t0
        tsdf.integrate(depth.astype(np.float32), f.left, f.calib, odo[k], frame_index=i)
    first_s = time.perf_counter() - t_all - load_s
    first_peak = rss.stop()
    n = len(frames)
    grid_first = tsdf.memory_bytes
    blocks_first = tsdf.num_blocks
    t0 = time.perf_counter()
    tsdf.save(args.out / "tsdf.npz")
    save_s = time.perf_counter() - t0
    rss.start()
    out = tsdf.reintegrate({i: gt[i] for i in frames})
    rebuild_peak = rss.stop()
    t0 = time.perf_counter()
    sizes = tsdf.write_map(args.out / "cloud.ply", args.out / "mesh.ply")
    export_s = time.perf_counter() - t0
    result = {
        "frames": n, "rolling": args.rolling, "color": args.color, "voxel": args.voxel,
        "first_pass_ms_per_frame": first_s * 1e3 / n,
        "store_write_ms_per_frame": timers["write"] * 1e3 / n,
        "store_bytes_per_frame": tsdf.frames.disk_bytes / n,
        "store_bytes": tsdf.frames.disk_bytes,
        "save_ms": save_s * 1e3,
        "rebuild_ms": out["ms"], "rebuild_ms_per_frame": out["ms"] / n,
        "store_read_ms_per_frame": timers["read"] * 1e3 / n,
        "moved": out["moved"],
        "grid_bytes_first": grid_first, "blocks_first": blocks_first,
        "grid_bytes_rebuilt": tsdf.memory_bytes, "blocks_rebuilt": tsdf.num_blocks,
        "rss_start_mib": rss_start / 2**20, "rss_peak_first_mib": first_peak / 2**20,
        "rss_peak_rebuild_mib": rebuild_peak / 2**20,
        "export_ms": export_s * 1e3, "cloud_points": sizes.get("cloud_points"),
        "parts": tsdf._surface.parts, "load_avg": os.getloadavg(),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
