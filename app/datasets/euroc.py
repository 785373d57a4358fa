"""The EuRoC MAV layout: ``mav0/cam0`` (left), ``mav0/cam1`` (right), their ``sensor.yaml``.

```
SEQ/mav0/cam0/data/<timestamp ns>.png    raw left images (grey or colour)
SEQ/mav0/cam0/data.csv                   "#timestamp [ns],filename" then one line a frame
SEQ/mav0/cam0/sensor.yaml                T_BS (4x4 body_from_sensor, {rows, cols, data}),
                                         rate_hz, resolution [w, h], camera_model pinhole,
                                         intrinsics [fu, fv, cu, cv], distortion_model
                                         radial-tangential (or equidistant),
                                         distortion_coefficients [k1, k2, p1, p2]
SEQ/mav0/cam1/...                        the same for the right camera
SEQ/mav0/state_groundtruth_estimate0/data.csv   optional: timestamp, p_RS_R x y z,
                                         q_RS_R w x y z, ... (world_from_body)
```

The pair is unrectified: the rig is built from the two ``sensor.yaml`` (right_from_left =
inv(T_BS_cam1) @ T_BS_cam0) and rectified by :mod:`.rectify` as a generic folder's is. Left
and right frames are paired by timestamp (within ``pair_tolerance_ns``). The ground truth is
moved into the run's camera, the rectified left one (world_from_cam = world_from_body @ T_BS_cam0
@ R1^T), interpolated to the image timestamps (linear in position, slerp in rotation) and
anchored at the first frame. Frames outside the ground truth's time span are dropped when
``trim_to_gt`` (the default), so ``tsmap eval`` scores every frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tsmap.core import CalibrationError, SourceError
from tsmap.core.geometry import (
    invert,
    orthonormalize,
    quaternion_from_rotation,
    rotation_from_quaternion,
)

from .base import ImagePairSequence, SequenceInfo, anchor_first, read_rgb
from .rectify import rectify
from .rig import Camera, StereoRig, _distortion, _intrinsics, _numbers, _rotation, _size

_EXPECTED_SENSOR = ("T_BS, resolution, camera_model pinhole, intrinsics [fu, fv, cu, cv], "
                    "distortion_model, distortion_coefficients")
_MODELS = {"radial-tangential": "radtan", "radtan": "radtan", "equidistant": "equidistant"}


@dataclass
class EurocConfig:
    """How to read a EuRoC MAV sequence."""

    pair_tolerance_ns: int = 1_000_000
    """Largest difference of a left and a right timestamp that still pairs them (1 ms: the
    EuRoC cameras are triggered together and share stamps)."""
    trim_to_gt: bool = True
    """Drop the frames outside the ground truth's time span (when it exists)."""


def mav_folder(path: Path) -> Path | None:
    """The ``mav0`` folder of a EuRoC sequence given as SEQ or SEQ/mav0, or None."""
    path = Path(path)
    for mav in (path / "mav0", path):
        if (mav / "cam0").is_dir() and (mav / "cam1").is_dir():
            return mav
    return None


def read_sensor_yaml(path: Path) -> tuple[Camera, np.ndarray, float | None]:
    """(camera, T_BS body_from_sensor 4x4, rate_hz) of a EuRoC camera's ``sensor.yaml``."""
    import yaml

    if not path.is_file():
        raise CalibrationError(f"{path}: EuRoC camera sensor.yaml is missing (expected "
                               f"{_EXPECTED_SENSOR})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise CalibrationError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a mapping ({_EXPECTED_SENSOR})")
    absent = [k for k in ("T_BS", "resolution", "camera_model", "intrinsics",
                          "distortion_model", "distortion_coefficients") if data.get(k) is None]
    if absent:
        raise CalibrationError(f"{path}: lacks {', '.join(absent)} (expected "
                               f"{_EXPECTED_SENSOR})")
    if str(data["camera_model"]).strip().lower() != "pinhole":
        raise CalibrationError(f"{path}: camera_model {data['camera_model']!r} is not "
                               "supported; expected pinhole")
    name = str(data["distortion_model"]).strip()
    if name.lower() not in _MODELS:
        raise CalibrationError(f"{path}: distortion_model {name!r} is not supported; expected "
                               f"one of {', '.join(_MODELS)}")
    model = _MODELS[name.lower()]
    fu, fv, cu, cv = _numbers(data["intrinsics"], 4, "intrinsics", path)
    K = _intrinsics(np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]], dtype=np.float64),
                    "intrinsics", path)
    D = _distortion(_numbers(data["distortion_coefficients"], (4, 5, 8, 12, 14),
                             "distortion_coefficients", path), model,
                    "distortion_coefficients", path)
    size = _size(*_numbers(data["resolution"], 2, "resolution", path), "resolution", path)
    T = _numbers(data["T_BS"], 16, "T_BS", path).reshape(4, 4)
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        raise CalibrationError(f"{path}: T_BS's last row is {T[3].tolist()}, expected "
                               "[0, 0, 0, 1] (a 4x4 rigid transform)")
    T[:3, :3] = _rotation(T[:3, :3].copy(), "T_BS", path)
    rate = data.get("rate_hz")
    rate = float(rate) if isinstance(rate, (int, float)) and rate > 0 else None
    return Camera(K=K, D=D, model=model, size=size, model_name=name), T, rate


def read_data_csv(path: Path, folder: Path) -> tuple[np.ndarray, list[Path]]:
    """(timestamps ns as int64, image files) of a camera's ``data.csv``, sorted by time."""
    if not path.is_file():
        raise SourceError(f"{path}: EuRoC camera data.csv is missing (expected lines "
                          "'timestamp_ns,filename')")
    stamps, files = [], []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2 or not parts[0].isdigit():
            raise SourceError(f"{path}: line {n} is {line[:40]!r}, expected "
                              "'timestamp_ns,filename'")
        stamps.append(int(parts[0]))
        files.append(folder / parts[1])
    if not stamps:
        raise SourceError(f"{path}: lists no frames (expected lines 'timestamp_ns,filename')")
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    return (np.asarray(stamps, dtype=np.int64)[order], [files[i] for i in order])


def pair_by_time(left: np.ndarray, right: np.ndarray, tolerance: int) -> list[tuple[int, int]]:
    """Index pairs (left, right) whose stamps differ by at most ``tolerance``: each left
    frame takes the nearest right one, and a right frame pairs at most once."""
    pairs, used = [], set()
    if len(right) == 0:
        return pairs
    for i, t in enumerate(left):
        j = int(np.searchsorted(right, t))
        best = min((k for k in (j - 1, j) if 0 <= k < len(right)),
                   key=lambda k: abs(int(right[k]) - int(t)))
        if abs(int(right[best]) - int(t)) <= tolerance and best not in used:
            used.add(best)
            pairs.append((i, best))
    return pairs


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(timestamps ns, positions N x 3, quaternions N x 4 as x y z w) of
    ``state_groundtruth_estimate0/data.csv`` (world_from_body)."""
    rows = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(",")
        try:
            vals = [float(x) for x in parts[1:8]]
            stamp = int(parts[0])
        except ValueError:
            vals, stamp = [], 0
        if len(vals) != 7:
            raise SourceError(f"{path}: line {n} is not 'timestamp_ns, p x y z, q w x y z, "
                              "...' (8 numbers at least)")
        rows.append((stamp, vals))
    if len(rows) < 2:
        raise SourceError(f"{path}: {len(rows)} ground-truth lines, expected 2 at least")
    rows.sort(key=lambda r: r[0])
    t = np.array([r[0] for r in rows], dtype=np.int64)
    v = np.array([r[1] for r in rows], dtype=np.float64)
    q = np.concatenate([v[:, 4:7], v[:, 3:4]], axis=1)  # w x y z -> x y z w
    return t, v[:, :3], q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate_poses(t: np.ndarray, p: np.ndarray, q: np.ndarray,
                      at: np.ndarray) -> np.ndarray:
    """world_from_body at times ``at`` (inside [t0, t_end]): linear positions, slerp rotations."""
    out = np.tile(np.eye(4), (len(at), 1, 1))
    # Differences from the first stamp keep float64 exact to the nanosecond over hours.
    tf, af = (t - t[0]).astype(np.float64), (at - t[0]).astype(np.float64)
    for k, s in enumerate(af):
        j = int(np.clip(np.searchsorted(tf, s, side="right") - 1, 0, len(tf) - 2))
        u = 0.0 if tf[j + 1] == tf[j] else (s - tf[j]) / (tf[j + 1] - tf[j])
        q0, q1 = q[j], q[j + 1]
        if np.dot(q0, q1) < 0:
            q1 = -q1
        dot = float(np.clip(np.dot(q0, q1), -1.0, 1.0))
        angle = np.arccos(dot)
        if angle < 1e-9:
            qi = q0
        else:
            qi = (np.sin((1 - u) * angle) * q0 + np.sin(u * angle) * q1) / np.sin(angle)
        out[k, :3, :3] = rotation_from_quaternion(qi)
        out[k, :3, 3] = (1 - u) * p[j] + u * p[j + 1]
    return out


def groundtruth_lines(stamps_ns, world_from_body: np.ndarray) -> str:
    """``state_groundtruth_estimate0/data.csv`` of poses (for writers of test sequences)."""
    lines = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
             "q_RS_y [], q_RS_z []\n"]
    for t, T in zip(stamps_ns, world_from_body, strict=True):
        x, y, z, w = quaternion_from_rotation(orthonormalize(T[:3, :3]))
        p = T[:3, 3]
        lines.append(f"{int(t)},{p[0]:.12g},{p[1]:.12g},{p[2]:.12g},{w:.15g},{x:.15g},"
                     f"{y:.15g},{z:.15g}\n")
    return "".join(lines)


class EurocSequence(ImagePairSequence):
    """A EuRoC MAV sequence as a rectified stereo sequence (see the module docstring)."""

    format = "euroc"

    def __init__(self, path: str | Path, config: EurocConfig | None = None):
        self.config = config or EurocConfig()
        path = Path(path)
        mav = mav_folder(path)
        if mav is None:
            raise SourceError(f"{path}: not a EuRoC sequence (expected mav0/cam0 and mav0/cam1)")
        self.path, self.mav = path, mav
        cams, poses_bs, stamps, files = [], [], [], []
        for name in ("cam0", "cam1"):
            cam, T_BS, rate = read_sensor_yaml(mav / name / "sensor.yaml")
            cams.append(cam)
            poses_bs.append(T_BS)
            if name == "cam0":
                self.fps = rate
            t, f = read_data_csv(mav / name / "data.csv", mav / name / "data")
            stamps.append(t)
            files.append(f)
        sensor0 = mav / "cam0" / "sensor.yaml"
        if cams[0].size != cams[1].size or cams[0].model != cams[1].model:
            raise CalibrationError(f"{mav / 'cam1' / 'sensor.yaml'}: resolution or distortion "
                                   f"model differs from {sensor0}; expected one for both")
        self.T_BS = poses_bs[0]
        right_from_left = invert(poses_bs[1]) @ poses_bs[0]
        rig = StereoRig(form="euroc", path=sensor0, left=cams[0], right=cams[1],
                        R=orthonormalize(right_from_left[:3, :3]), T=right_from_left[:3, 3].copy(),
                        files=(sensor0, mav / "cam1" / "sensor.yaml"), fps=self.fps)
        pairs = pair_by_time(stamps[0], stamps[1], int(self.config.pair_tolerance_ns))
        if not pairs:
            raise SourceError(
                f"{mav / 'cam0' / 'data.csv'}: no timestamp pairs with "
                f"{mav / 'cam1' / 'data.csv'} within {self.config.pair_tolerance_ns} ns; "
                "expected left and right frames taken together")
        self.unpaired = (len(stamps[0]) - len(pairs), len(stamps[1]) - len(pairs))
        stamps_ns = np.array([stamps[0][i] for i, _ in pairs], dtype=np.int64)
        left = [files[0][i] for i, _ in pairs]
        right = [files[1][j] for _, j in pairs]
        first = read_rgb(left[0], "left image")
        rig.check_image_size(first.shape[1], first.shape[0], left[0])
        self.rectification = rectify(rig)
        self.calib = self.rectification.calib
        self.dropped_outside_gt = 0
        self._poses = None
        gt_file = mav / "state_groundtruth_estimate0" / "data.csv"
        if gt_file.is_file():
            gt_t, gt_p, gt_q = read_groundtruth(gt_file)
            inside = (stamps_ns >= gt_t[0]) & (stamps_ns <= gt_t[-1])
            if self.config.trim_to_gt:
                if not inside.any():
                    raise SourceError(f"{gt_file}: covers no image timestamp (expected the "
                                      "ground truth of this sequence's time span)")
                self.dropped_outside_gt = int((~inside).sum())
                keep = np.flatnonzero(inside)
                stamps_ns = stamps_ns[keep]
                left, right = [left[k] for k in keep], [right[k] for k in keep]
                inside = inside[keep]
            if inside.all():
                world_from_body = interpolate_poses(gt_t, gt_p, gt_q, stamps_ns)
                raw_from_rect = np.eye(4)
                raw_from_rect[:3, :3] = self.rectification.R1.T
                self._poses = anchor_first(world_from_body @ self.T_BS @ raw_from_rect)
        self.left_files, self.right_files = left, right
        self.stamps_ns = stamps_ns
        self._timestamps = (stamps_ns - stamps_ns[0]).astype(np.float64) * 1e-9

    def info(self) -> SequenceInfo:
        ts = self._timestamps
        duration = float(ts[-1] - ts[0]) if len(ts) else 0.0
        extras = {"rate": (f"{(len(ts) - 1) / duration:.3f} Hz from data.csv" if duration > 0
                           else "one frame"),
                  "rectified": self.rectification.describe(),
                  "unpaired": f"{self.unpaired[0]} left, {self.unpaired[1]} right frames"}
        if self.dropped_outside_gt:
            extras["outside GT"] = f"{self.dropped_outside_gt} frames dropped"
        return SequenceInfo(
            format=self.format, path=str(self.path), frames=len(self), width=self.calib.width,
            height=self.calib.height, calib=self.calib, gt_poses=self._poses is not None,
            duration_s=duration, extras=extras)
