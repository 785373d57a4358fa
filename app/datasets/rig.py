"""An unrectified stereo calibration, read from any of the forms a rig's tools write.

A generic folder's ``calib.yaml`` may hold, instead of a rectified pinhole pair, the
calibration of the raw cameras in one of three forms (docs/data-formats.md):

- ``opencv``: what ``cv2.stereoCalibrate`` gives (K1, D1, K2, D2, R, T and the image size),
  in OpenCV FileStorage YAML (``%YAML:1.0``, ``!!opencv-matrix``) or as plain YAML lists;
- ``ros``: a pair of ROS ``camera_info`` YAMLs (``left:`` and ``right:``, file names or the
  mappings themselves), whose rectification and projection matrices already hold the
  rectified pair, which is then used as it is;
- ``kalibr``: a Kalibr camchain (``cam0`` left, ``cam1`` right, ``T_cn_cnm1`` cam1 from cam0),
  pinhole cameras with ``radtan`` or ``equidistant`` distortion.

R and T are right_from_left (x_right = R x_left + T, T in metres), the convention of
``cv2.stereoCalibrate`` and of Kalibr's ``T_cn_cnm1``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tsmap.core import CalibrationError
from tsmap.core.geometry import orthonormalize

Model = Literal["radtan", "equidistant"]
"""OpenCV's two camera models: the standard one (ROS plumb_bob and rational_polynomial,
Kalibr radtan; 4, 5, 8, 12 or 14 coefficients) and ``cv2.fisheye`` (4 coefficients)."""

FORMS = {"opencv": "OpenCV stereoCalibrate calibration", "ros": "ROS camera_info pair",
         "kalibr": "Kalibr camchain", "euroc": "EuRoC sensor.yaml pair"}
"""The unrectified forms, by name, as tsmap describes them."""

_STANDARD_COUNTS = (4, 5, 8, 12, 14)
_MODEL_NAMES = {
    # name in a file -> OpenCV's model
    "plumb_bob": "radtan", "rational_polynomial": "radtan", "radtan": "radtan",
    "pinhole": "radtan", "equidistant": "equidistant", "equi": "equidistant",
    "fisheye": "equidistant",
}


@dataclass(frozen=True)
class Camera:
    """One raw camera: intrinsics, distortion and the image size it was calibrated at."""

    K: np.ndarray
    D: np.ndarray
    model: Model
    size: tuple[int, int]
    """(width, height) in pixels."""
    model_name: str = ""
    """The distortion model as the file names it."""


@dataclass(frozen=True)
class StereoRig:
    """An unrectified stereo calibration as read from a file (see the module docstring)."""

    form: Literal["opencv", "ros", "kalibr", "euroc"]
    path: Path
    """The calibration file (calib.yaml)."""
    left: Camera
    right: Camera
    R: np.ndarray | None = None
    """right_from_left rotation (None where the file gives the rectified pair instead)."""
    T: np.ndarray | None = None
    """right_from_left translation in metres."""
    given: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    """The rectified pair the file carries (R1, R2, P1, P2: ROS camera_info)."""
    files: tuple[Path, ...] = ()
    """Every file the calibration was read from."""
    fps: float | None = None
    """The frame rate the file gives, if any."""

    def check_image_size(self, width: int, height: int, image: Path) -> None:
        """CalibrationError when the calibration's image size is not the images' size."""
        if self.left.size != (width, height):
            cw, ch = self.left.size
            raise CalibrationError(
                f"{self.path}: the calibration's image size {cw}x{ch} does not match "
                f"{image} ({width}x{height}); expected the size the cameras were calibrated at")


# -------------------------------------------------------------------------- reading


def is_opencv_storage(path: Path) -> bool:
    """Whether ``path`` is OpenCV FileStorage YAML (its ``%YAML:1.0`` header or matrices)."""
    try:
        head = Path(path).read_text(errors="replace")[:4096]
    except OSError:
        return False
    return head.lstrip().startswith("%YAML:") or "!!opencv-matrix" in head


def read_opencv_storage(path: Path) -> StereoRig:
    """The rig of an OpenCV FileStorage YAML file (``cv2.FileStorage``)."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:
        raise CalibrationError(f"{path}: not readable as OpenCV FileStorage YAML "
                               f"({opencv_reason(err)})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not readable as OpenCV FileStorage YAML")
    data: dict[str, Any] = {}
    try:
        root = fs.root()
        for key in root.keys():
            data[key] = _fs_value(root.getNode(key), path, key)
    finally:
        fs.release()
    return _opencv_rig(data, path)


def rig_from_mapping(data: dict, path: Path) -> StereoRig | None:
    """The rig of a plain-YAML calibration, or None when it is the rectified form (fx ..)."""
    if "cam0" in data or "cam1" in data:
        return _kalibr_rig(data, path)
    if "left" in data or "right" in data:
        return _ros_rig(data, path)
    if any(k in data for k in ("K1", "M1", "K2", "M2", "D1", "D2", "R", "T")):
        return _opencv_rig(data, path)
    return None


def opencv_reason(err: BaseException) -> str:
    """The useful tail of an OpenCV error ('... in function ...: Missing , between ...')."""
    err = err.__cause__ or err
    text = " ".join(str(err).split())
    return text.split(") ", 1)[-1][:200] if ") " in text else text[:200]


def _fs_value(node, path: Path, key: str):
    """A FileStorage node as a number, a string, an array or a list of them."""
    import cv2

    if node.isMap():
        try:
            mat = node.mat()
        except cv2.error as err:
            raise CalibrationError(f"{path}: key {key} is not a readable matrix "
                                   f"({opencv_reason(err)})") from None
        if mat is None:
            raise CalibrationError(f"{path}: key {key} is a mapping, expected a matrix or "
                                   "numbers")
        return np.asarray(mat, dtype=np.float64)
    if node.isSeq():
        return [_fs_value(node.at(i), path, key) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


def _numbers(value, count: int | tuple[int, ...], key: str, path: Path) -> np.ndarray:
    """``value`` (a matrix, a nested list, a ROS ``{rows, cols, data}``) as a flat float64
    array of ``count`` numbers."""
    if isinstance(value, dict) and "data" in value:
        value = value["data"]
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: key {key} is {_short(value)}, expected numbers") from None
    counts = (count,) if isinstance(count, int) else count
    if arr.size not in counts:
        want = " or ".join(str(c) for c in counts)
        raise CalibrationError(f"{path}: key {key} has {arr.size} numbers, expected {want}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: key {key} holds a non-finite number")
    return arr


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _intrinsics(K: np.ndarray, key: str, path: Path) -> np.ndarray:
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise CalibrationError(f"{path}: key {key} is not a camera matrix (expected "
                               "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0)")
    return K


def _distortion(D: np.ndarray, model: Model, key: str, path: Path) -> np.ndarray:
    if model == "equidistant" and D.size != 4:
        raise CalibrationError(f"{path}: key {key} has {D.size} coefficients, expected 4 for "
                               "the equidistant (fisheye) model")
    if model == "radtan" and D.size not in _STANDARD_COUNTS:
        raise CalibrationError(f"{path}: key {key} has {D.size} coefficients, expected 4, 5, "
                               "8, 12 or 14")
    return D


def _model(name, key: str, path: Path, allowed: tuple[str, ...]) -> Model:
    text = str(name).strip().lower()
    if text not in allowed:
        raise CalibrationError(f"{path}: {key} {name!r} is not supported; expected one of "
                               f"{', '.join(allowed)}")
    return _MODEL_NAMES[text]  # type: ignore[return-value]


def _rotation(R: np.ndarray, key: str, path: Path) -> np.ndarray:
    import cv2

    R = cv2.Rodrigues(R.reshape(3, 1))[0] if R.size == 3 else R.reshape(3, 3)
    # A rotation printed with 4 digits is orthonormal to ~1e-4; it is snapped to the nearest
    # rotation, as KITTI's are.
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise CalibrationError(f"{path}: key {key} is not a rotation (expected an orthonormal "
                               "3x3 matrix with determinant +1, or a Rodrigues vector)")
    return orthonormalize(R)


def _missing(data: dict, groups: list[tuple[str, ...]], path: Path, what: str,
             expected: str) -> None:
    """CalibrationError listing every group of which ``data`` has no key."""
    absent = [g[0] for g in groups if not any(data.get(k) is not None for k in g)]
    if absent:
        raise CalibrationError(f"{path}: {what} lacks {', '.join(absent)} (expected {expected})")


def _first(data: dict, *keys: str):
    return next(data[k] for k in keys if data.get(k) is not None)


def _fps(data: dict, path: Path) -> float | None:
    if data.get("fps") is None:
        return None
    fps = float(_numbers(data["fps"], 1, "fps", path)[0])
    if fps <= 0:
        raise CalibrationError(f"{path}: key fps is {fps}, expected > 0")
    return fps


def _size(w, h, key: str, path: Path) -> tuple[int, int]:
    if w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise CalibrationError(f"{path}: {key} is {w:g}x{h:g}, expected whole pixels > 0")
    return int(w), int(h)


def _opencv_rig(data: dict, path: Path) -> StereoRig:
    expected = "K1, D1, K2, D2, R, T and image_width, image_height (or image_size)"
    _missing(data, [("K1", "M1"), ("D1",), ("K2", "M2"), ("D2",), ("R",), ("T",)], path,
             "the OpenCV stereo calibration", expected)
    if data.get("image_size") is not None or data.get("imageSize") is not None:
        key = "image_size" if data.get("image_size") is not None else "imageSize"
        size = _size(*_numbers(data[key], 2, key, path), key, path)
    elif data.get("image_width") is not None and data.get("image_height") is not None:
        w = _numbers(data["image_width"], 1, "image_width", path)[0]
        h = _numbers(data["image_height"], 1, "image_height", path)[0]
        size = _size(w, h, "image_width x image_height", path)
    else:
        raise CalibrationError(f"{path}: the OpenCV stereo calibration lacks the image size "
                               f"(expected {expected})")
    name = str(data.get("distortion_model") or "radtan")
    model = _model(name, "distortion_model", path,
                   ("plumb_bob", "radtan", "rational_polynomial", "fisheye", "equidistant"))
    cams = []
    for k, d in (("K1", "D1"), ("K2", "D2")):
        kkey = k if data.get(k) is not None else "M" + k[1]
        K = _intrinsics(_numbers(data[kkey], 9, kkey, path), kkey, path)
        D = _distortion(_numbers(data[d], (4, 5, 8, 12, 14), d, path), model, d, path)
        cams.append(Camera(K=K, D=D, model=model, size=size, model_name=name))
    R = _rotation(_numbers(data["R"], (3, 9), "R", path), "R", path)
    T = _numbers(data["T"], 3, "T", path)
    return StereoRig(form="opencv", path=path, left=cams[0], right=cams[1], R=R, T=T,
                     files=(path,), fps=_fps(data, path))


def _ros_rig(data: dict, path: Path) -> StereoRig:
    import yaml

    if data.get("left") is None or data.get("right") is None:
        raise CalibrationError(f"{path}: a ROS camera_info pair needs both left: and right: "
                               "(each a camera_info YAML file name or its mapping)")
    cams, given, files = [], [], [path]
    for side in ("left", "right"):
        info, where = data[side], path
        if isinstance(info, str):
            where = (path.parent / info)
            if not where.is_file():
                raise CalibrationError(f"{path}: {side}: {info} does not exist (expected a "
                                       "ROS camera_info YAML file beside it)")
            try:
                info = yaml.safe_load(where.read_text())
            except yaml.YAMLError as err:
                raise CalibrationError(f"{where}: not valid YAML "
                                       f"({str(err).splitlines()[0]})") from None
            files.append(where)
        if not isinstance(info, dict):
            raise CalibrationError(f"{where}: {side} camera_info is {type(info).__name__}, "
                                   "expected a mapping (camera_matrix, distortion_model, ...)")
        _missing(info, [("camera_matrix",), ("distortion_model",),
                        ("distortion_coefficients",), ("rectification_matrix",),
                        ("projection_matrix",), ("image_width",), ("image_height",)],
                 where, f"the {side} camera_info",
                 "camera_matrix, distortion_model, distortion_coefficients, "
                 "rectification_matrix, projection_matrix, image_width, image_height; a "
                 "stereo calibration's camera_info carries the rectified pair")
        name = str(info["distortion_model"])
        model = _model(name, "distortion_model", where,
                       ("plumb_bob", "rational_polynomial", "equidistant"))
        K = _intrinsics(_numbers(info["camera_matrix"], 9, "camera_matrix", where),
                        "camera_matrix", where)
        D = _distortion(_numbers(info["distortion_coefficients"], (4, 5, 8, 12, 14),
                                 "distortion_coefficients", where), model,
                        "distortion_coefficients", where)
        size = _size(_numbers(info["image_width"], 1, "image_width", where)[0],
                     _numbers(info["image_height"], 1, "image_height", where)[0],
                     "image_width x image_height", where)
        R = _rotation(_numbers(info["rectification_matrix"], 9, "rectification_matrix",
                               where), "rectification_matrix", where)
        P = _numbers(info["projection_matrix"], 12, "projection_matrix", where).reshape(3, 4)
        cams.append(Camera(K=K, D=D, model=model, size=size, model_name=name))
        given.append((R, P, where))
    _same_size(cams, files[-1] if len(files) > 1 else path, "image_width x image_height")
    (R1, P1, _), (R2, P2, right_file) = given
    if abs(P2[0, 3]) < 1e-12:
        raise CalibrationError(
            f"{right_file}: projection_matrix has Tx = 0, so the pair has no baseline; expected "
            "the right camera_info of a stereo calibration (P[0][3] = -fx * baseline)")
    return StereoRig(form="ros", path=path, left=cams[0], right=cams[1],
                     given=(R1, R2, P1, P2), files=tuple(files), fps=_fps(data, path))


def _kalibr_rig(data: dict, path: Path) -> StereoRig:
    expected = ("cam0 and cam1 with camera_model pinhole, intrinsics [fu, fv, pu, pv], "
                "distortion_model, distortion_coeffs, resolution [w, h]; T_cn_cnm1 in cam1")
    cams = []
    for name in ("cam0", "cam1"):
        cam = data.get(name)
        if not isinstance(cam, dict):
            raise CalibrationError(f"{path}: the Kalibr camchain lacks {name} (expected "
                                   f"{expected})")
        _missing(cam, [("camera_model",), ("intrinsics",), ("distortion_model",),
                       ("distortion_coeffs",), ("resolution",)], path,
                 f"the Kalibr camchain's {name}", expected)
        if str(cam["camera_model"]).strip().lower() != "pinhole":
            raise CalibrationError(f"{path}: {name} camera_model {cam['camera_model']!r} is "
                                   "not supported; expected pinhole")
        dist = str(cam["distortion_model"])
        model = _model(dist, f"{name} distortion_model", path,
                       ("radtan", "equidistant", "equi"))
        fu, fv, pu, pv = _numbers(cam["intrinsics"], 4, f"{name} intrinsics", path)
        K = _intrinsics(np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]], dtype=np.float64),
                        f"{name} intrinsics", path)
        D = _distortion(_numbers(cam["distortion_coeffs"], 4, f"{name} distortion_coeffs",
                                 path), model, f"{name} distortion_coeffs", path)
        size = _size(*_numbers(cam["resolution"], 2, f"{name} resolution", path),
                     f"{name} resolution", path)
        cams.append(Camera(K=K, D=D, model=model, size=size, model_name=dist))
    _same_size(cams, path, "resolution")
    if data["cam1"].get("T_cn_cnm1") is None:
        raise CalibrationError(f"{path}: the Kalibr camchain's cam1 lacks T_cn_cnm1 (expected "
                               "the 4x4 transform of cam1 from cam0)")
    T4 = _numbers(data["cam1"]["T_cn_cnm1"], 16, "cam1 T_cn_cnm1", path).reshape(4, 4)
    R = _rotation(T4[:3, :3].copy(), "cam1 T_cn_cnm1", path)
    return StereoRig(form="kalibr", path=path, left=cams[0], right=cams[1], R=R,
                     T=T4[:3, 3].copy(), files=(path,), fps=_fps(data, path))


def _same_size(cams: list[Camera], path: Path, key: str) -> None:
    if cams[0].size != cams[1].size:
        (lw, lh), (rw, rh) = cams[0].size, cams[1].size
        raise CalibrationError(f"{path}: {key} of the left camera is {lw}x{lh} but the right's "
                               f"{rw}x{rh}; expected one image size for both")
    if cams[0].model != cams[1].model:
        raise CalibrationError(f"{path}: the left camera's distortion model is "
                               f"{cams[0].model_name} but the right's {cams[1].model_name}; "
                               "expected one model for both")
