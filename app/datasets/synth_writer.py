"""Write a synthetic sequence to disk in the KITTI raw layout, with its ground truth.

Layout written by :func:`write_kitti_raw` (``N`` frames, ``NNNN`` = ``drive`` as 4 digits):

```
OUT/<date>/calib_cam_to_cam.txt
    calib_time: ...   corner_dist: 0.000000e+00
    S_rect_00, S_rect_01, S_rect_02, S_rect_03: "W H" (2 numbers)
    R_rect_00 .. R_rect_03: 9 numbers, row-major 3x3 (identity: images are rectified)
    P_rect_00 .. P_rect_03: 12 numbers, row-major 3x4.
        P_rect_00 = P_rect_02 = [fx 0 cx 0; 0 fy cy 0; 0 0 1 0]
        P_rect_01 = P_rect_03 = [fx 0 cx -fx*b; 0 fy cy 0; 0 0 1 0]
        so baseline b = (P_rect_02[0,3] - P_rect_03[0,3]) / fx, as in KITTI.
    (S_/K_/D_/R_/T_ of the unrectified cameras are written too, consistent with the above.)
OUT/<date>/calib_velo_to_cam.txt   R: 9 numbers, T: 3 numbers (velodyne x fwd, y left, z up
                                   -> camera x right, y down, z fwd; no translation)
OUT/<date>/calib_imu_to_velo.txt   R: identity, T: zeros
OUT/<date>/<date>_drive_NNNN_sync/
    image_02/data/0000000000.png ...    left RGB, 8-bit PNG (10-digit frame numbers 0..N-1)
    image_03/data/0000000000.png ...    right RGB
    image_02/timestamps.txt, image_03/timestamps.txt
        one line per frame, "YYYY-MM-DD HH:MM:SS.fffffffff" (noon of <date> + i / fps)
    gt/disparity/000000.png ...   uint16 PNG, round(disparity * 256), 6-digit frame numbers
                                  (dense: every pixel is known, 0 never occurs)
    gt/occlusion/000000.png ...   uint8 PNG, 255 = left pixel not visible in the right image
    gt/dynamic/000000.png ...     uint8 PNG, 255 = pixel of an independently moving object
    gt/poses_kitti.txt            N lines of 12 numbers: row-major 3x4 world_from_cam of the
                                  left camera, first line identity
    gt/mesh.ply                   binary little-endian PLY, coloured triangle mesh of the
                                  static scene in the same world frame as the poses
    gt/scene.json                 {"format": "tsmap-synthetic-scene", "version": 1,
                                   "config": SyntheticConfig fields, "scene": the static
                                   primitives, materials and frame}; load_scene_from_gt(gt/)
                                   rebuilds the scene (surface_distance, mesh) from it
```

No OXTS or Velodyne data is written: poses come from ``gt/poses_kitti.txt``. The drive is
written into a hidden temporary folder next to its final place and renamed at the end, and the
calibration files are written to temporaries and renamed, so an interrupted write leaves no
half drive.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import asdict
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
from tsmap.core import OutputError
from tsmap.core.io import write_text

from .base import disparity_png_bytes
from .synthetic import SyntheticScene, SyntheticSequence

SCENE_FORMAT = "tsmap-synthetic-scene"
SCENE_VERSION = 1


def _fmt(values) -> str:
    return " ".join(f"{float(v):.12e}" for v in np.asarray(values, dtype=np.float64).ravel())


def _write_text_atomic(path: Path, text: str) -> None:
    write_text(path, text)


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img):
        raise OutputError(f"{path}: cannot write the image (disk full or not writable?)")


def cam_to_cam_text(seq: SyntheticSequence) -> str:
    """``calib_cam_to_cam.txt`` of a sequence (see the module docstring)."""
    c = seq.calib
    K = c.K
    P_left = np.hstack([K, np.zeros((3, 1))])
    P_right = P_left.copy()
    P_right[0, 3] = -c.fx * c.baseline_m
    lines = ["calib_time: 01-Jan-2011 12:00:00", f"corner_dist: {0.0:.6e}"]
    for cam in range(4):
        right = cam % 2 == 1
        T = np.array([-c.baseline_m if right else 0.0, 0.0, 0.0])
        lines += [
            f"S_{cam:02d}: {_fmt([c.width, c.height])}",
            f"K_{cam:02d}: {_fmt(K)}",
            f"D_{cam:02d}: {_fmt(np.zeros(5))}",
            f"R_{cam:02d}: {_fmt(np.eye(3))}",
            f"T_{cam:02d}: {_fmt(T)}",
            f"S_rect_{cam:02d}: {_fmt([c.width, c.height])}",
            f"R_rect_{cam:02d}: {_fmt(np.eye(3))}",
            f"P_rect_{cam:02d}: {_fmt(P_right if right else P_left)}",
        ]
    return "\n".join(lines) + "\n"


# velodyne (x forward, y left, z up) -> camera (x right, y down, z forward)
_CAM_FROM_VELO_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def write_ply_mesh(path: Path, vertices: np.ndarray, triangles: np.ndarray,
                   colors: np.ndarray) -> None:
    """Binary little-endian PLY of a coloured triangle mesh (float32 xyz, uchar rgb, int32
    vertex indices)."""
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    C = np.asarray(colors, np.uint8)
    vert = np.empty(len(V), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                   ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vert["x"], vert["y"], vert["z"] = V[:, 0], V[:, 1], V[:, 2]
    vert["red"], vert["green"], vert["blue"] = C[:, 0], C[:, 1], C[:, 2]
    face = np.empty(len(T), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = T
    header = ("ply\nformat binary_little_endian 1.0\ncomment tsmap synthetic scene\n"
              f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(T)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vert.tobytes())
        f.write(face.tobytes())


def poses_text(poses: np.ndarray) -> str:
    """KITTI pose lines: 12 numbers (row-major 3x4) per pose."""
    return "".join(_fmt(T[:3, :4]) + "\n" for T in np.asarray(poses, np.float64))


def scene_json(seq: SyntheticSequence) -> str:
    """``gt/scene.json``: the config and the static scene (see :func:`load_scene_from_gt`)."""
    return json.dumps({"format": SCENE_FORMAT, "version": SCENE_VERSION,
                       "config": asdict(seq.config), "scene": seq.scene.to_dict()})


def load_scene_from_gt(gt_dir: str | Path) -> SyntheticScene:
    """The static scene of a written synthetic drive, from ``gt_dir/scene.json``."""
    from tsmap.core import SourceError

    f = Path(gt_dir) / "scene.json"
    if not f.is_file():
        raise SourceError(f"{f}: synthetic scene file is missing (expected the gt/ folder "
                          "of a drive written by tsmap synth)")
    try:
        d = json.loads(f.read_text())
    except (OSError, ValueError) as err:
        raise SourceError(f"{f}: not a readable JSON scene file ({err})") from None
    if not isinstance(d, dict) or d.get("format") != SCENE_FORMAT:
        raise SourceError(f"{f}: not a tsmap synthetic scene (format {SCENE_FORMAT!r} expected)")
    if d.get("version") != SCENE_VERSION:
        raise SourceError(f"{f}: scene version {d.get('version')!r}, this tsmap reads "
                          f"version {SCENE_VERSION}")
    return SyntheticScene.from_dict(d["scene"])


def _timestamps_text(date: str, times: np.ndarray) -> str:
    t0 = datetime.strptime(date, "%Y_%m_%d") + timedelta(hours=12)
    out = []
    for t in times:
        whole = int(np.floor(t))
        ns = int(round((float(t) - whole) * 1e9))
        if ns >= 1_000_000_000:
            whole, ns = whole + 1, ns - 1_000_000_000
        stamp = t0 + timedelta(seconds=whole)
        out.append(f"{stamp:%Y-%m-%d %H:%M:%S}.{ns:09d}\n")
    return "".join(out)


def write_kitti_raw(seq: SyntheticSequence, out: Path, date: str = "2011_01_01",
                    drive: int = 1, overwrite: bool = False, progress=None) -> Path:
    """Write ``seq`` under ``out`` in KITTI raw layout; returns the drive folder.

    ``progress``, when given, is called as ``progress(frames_done, frames_total)``. An
    existing drive folder is an OutputError unless ``overwrite``.
    """
    try:
        datetime.strptime(date, "%Y_%m_%d")
    except ValueError:
        raise OutputError(f"date {date!r}: expected YYYY_MM_DD") from None
    if not 0 <= int(drive) <= 9999:
        raise OutputError(f"drive {drive!r}: expected 0..9999")
    out = Path(out)
    date_dir = out / date
    name = f"{date}_drive_{int(drive):04d}_sync"
    final = date_dir / name
    if final.exists() and not overwrite:
        raise OutputError(f"{final}: drive folder exists (pass overwrite to replace it)")
    try:
        date_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{date_dir}: cannot create the output folder ({err})") from None

    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=date_dir))
    try:
        left_dir = tmp / "image_02" / "data"
        right_dir = tmp / "image_03" / "data"
        gt = tmp / "gt"
        for d in (left_dir, right_dir, gt / "disparity", gt / "occlusion", gt / "dynamic"):
            d.mkdir(parents=True)
        n = len(seq)
        for i in range(n):
            r = seq.render(i)
            _imwrite(left_dir / f"{i:010d}.png", np.ascontiguousarray(r.left[:, :, ::-1]))
            _imwrite(right_dir / f"{i:010d}.png", np.ascontiguousarray(r.right[:, :, ::-1]))
            _imwrite(gt / "disparity" / f"{i:06d}.png", disparity_png_bytes(r.disparity))
            _imwrite(gt / "occlusion" / f"{i:06d}.png", r.occlusion.astype(np.uint8) * 255)
            _imwrite(gt / "dynamic" / f"{i:06d}.png", r.dynamic.astype(np.uint8) * 255)
            if progress is not None:
                progress(i + 1, n)
        stamps = _timestamps_text(date, seq.timestamps())
        (tmp / "image_02" / "timestamps.txt").write_text(stamps)
        (tmp / "image_03" / "timestamps.txt").write_text(stamps)
        (gt / "poses_kitti.txt").write_text(poses_text(seq.gt_poses()))
        write_ply_mesh(gt / "mesh.ply", *seq.scene.mesh())
        (gt / "scene.json").write_text(scene_json(seq))

        _write_text_atomic(date_dir / "calib_cam_to_cam.txt", cam_to_cam_text(seq))
        _write_text_atomic(date_dir / "calib_velo_to_cam.txt",
                           "calib_time: 01-Jan-2011 12:00:00\n"
                           f"R: {_fmt(_CAM_FROM_VELO_R)}\nT: {_fmt(np.zeros(3))}\n"
                           f"delta_f: {_fmt([0.0, 0.0])}\ndelta_c: {_fmt([0.0, 0.0])}\n")
        _write_text_atomic(date_dir / "calib_imu_to_velo.txt",
                           "calib_time: 01-Jan-2011 12:00:00\n"
                           f"R: {_fmt(np.eye(3))}\nT: {_fmt(np.zeros(3))}\n")
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{name}.old.", dir=date_dir))
            os.replace(final, old / name)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OutputError(f"{final}: cannot write the drive ({err})") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
