"""Rectification of an unrectified stereo rig (:mod:`.rig`), done once with OpenCV.

The crop is OpenCV's ``alpha = 0`` (``balance = 0`` for equidistant cameras): the rectified
view holds only pixels that both raw images saw. Black borders would hand SGBM and the network
edges that are not in the scene (a border's step matches itself in the other eye) and give
the texture confidence a gradient there. The rectified image keeps the raw height (or width)
and takes the shape of the area both cameras see (alpha 1's valid-pixel rectangles), so alpha
0 crops none of its sides at about the raw images' resolution at their centres; a barrel-
distorted camera sees a wider area than its raw image's shape, which the raw size would cut
(docs/experiments/rectification.md). Equidistant cameras keep the raw size. OpenCV fits
alpha and balance to sample points of the raw border, so the view is then zoomed in by the
least factor that leaves no pixel of either eye outside its raw image. A ROS camera_info
pair's own projections are used as they are. The pixels are sampled through float maps with
bilinear interpolation (``cv2.remap``), so no sampling position is rounded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tsmap.core import CalibrationError, StereoCalib

from .rig import FORMS, Camera, StereoRig, opencv_reason

ALPHA = 0.0
"""``cv2.stereoRectify``'s free scaling: 0 keeps only valid pixels (see the module docstring)."""
FISHEYE_BALANCE = 0.0
"""``cv2.fisheye.stereoRectify``'s counterpart of ALPHA: 0 is its largest focal length."""
MAX_BASELINE_M = 5.0
"""A longer baseline is taken for a T in other units (millimetres, pattern squares)."""
MIN_INSIDE = 0.5
"""A rectification whose view of either eye falls outside the raw image for more than half
of its pixels means a wrong R, T or intrinsics: it is refused."""


@dataclass
class Rectification:
    """The rectified pair of a rig and the maps that take each raw image to it."""

    rig: StereoRig
    calib: StereoCalib
    """The rectified pinhole pair every frame is remapped to."""
    R1: np.ndarray
    """rect_left_from_raw_left: the run's camera frame is the rectified left camera's."""
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    crop: str
    """How the rectified view was chosen (``alpha 0``, ``balance 0``, the file's P)."""
    inside: tuple[float, float]
    """Share of each rectified eye's pixels that the raw image covers."""
    maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(repr=False)
    """Left x, left y, right x, right y: where each rectified pixel samples its raw image."""

    def remap(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rectified pair of a raw pair (HxWx3 uint8 each, the raw size)."""
        import cv2

        lx, ly, rx, ry = self.maps
        return (cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))

    def describe(self) -> str:
        """One line for ``tsmap info``: what was rectified and how."""
        w, h = self.rig.left.size
        return (f"{FORMS[self.rig.form]} in {self.rig.path.name} ({self.rig.left.model_name}),"
                f" raw {w}x{h}, {self.crop}")

    def to_yaml(self) -> str:
        """The rectified calibration as written into a run folder: a rectified calib.yaml
        in itself (fx .. height), with where it came from and the rectifying rotations."""
        import yaml

        c = self.calib
        rig = self.rig
        data = {
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baseline": c.baseline_m,
            "width": c.width, "height": c.height,
            "source": {
                "form": rig.form, "description": FORMS[rig.form],
                "files": [str(p) for p in rig.files],
                "distortion_model": [rig.left.model_name, rig.right.model_name],
                "crop": self.crop,
                "inside_raw_image": [round(float(v), 6) for v in self.inside],
            },
            "left_rect_from_raw": self.R1.tolist(),
            "right_rect_from_raw": self.R2.tolist(),
            "P1": self.P1.tolist(),
            "P2": self.P2.tolist(),
        }
        head = ("# The rectified pair tsmap remapped every frame to. The run's camera frame is\n"
                "# the rectified left camera's: raw left = left_rect_from_raw^T rect left.\n")
        return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)

# ----------------------------------------------------------------------- rectifying


def rectify(rig: StereoRig) -> Rectification:
    """Rectify ``rig`` once: the rectified pair (OpenCV's stereoRectify, or the pair the file
    gives) and the maps to it; CalibrationError when the rig cannot be rectified."""
    import cv2

    left, right = rig.left, rig.right
    fisheye = left.model == "equidistant"
    if rig.given is not None:
        R1, R2, P1, P2 = (np.asarray(m, dtype=np.float64) for m in rig.given)
        crop, size = "the camera_info's projection matrices", left.size
    else:
        R1, R2, P1, P2, crop, size = _stereo_rectify(rig, fisheye)
        zoom = _least_zoom(rig, (R1, R2), P1, size)
        if zoom > 1.0:
            P1, P2 = P1.copy(), P2.copy()
            for P in (P1, P2):
                P[0, 0] *= zoom
                P[1, 1] *= zoom
            P2[0, 3] *= zoom  # fx * Tx
            crop += f", zoomed x{zoom:.4f}"
    calib = _rectified_calib(rig, P1, P2, size)
    maps = []
    for cam, Rk, Pk in ((left, R1, P1), (right, R2, P2)):
        init = cv2.fisheye.initUndistortRectifyMap if fisheye else cv2.initUndistortRectifyMap
        D = cam.D.reshape(-1, 1) if fisheye else cam.D
        mx, my = init(cam.K, D, Rk, Pk[:, :3], size, cv2.CV_32FC1)
        maps += [mx, my]
    w, h = left.size
    inside = tuple(
        float(np.mean((mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)))
        for mx, my in (maps[:2], maps[2:]))
    for eye, share in zip(("left", "right"), inside, strict=True):
        if not share >= MIN_INSIDE:
            raise CalibrationError(
                f"{rig.path}: rectification failed: only {100 * share:.0f} % of the rectified "
                f"{eye} image falls inside the raw image; expected a rig whose R, T and "
                "intrinsics describe these cameras")
    return Rectification(rig=rig, calib=calib, R1=R1, R2=R2, P1=P1, P2=P2, crop=crop,
                         inside=inside, maps=tuple(maps))  # type: ignore[arg-type]


def _stereo_rectify(rig: StereoRig, fisheye: bool):
    """R1, R2, P1, P2, the crop's description and the rectified size (see the module
    docstring)."""
    import cv2

    T = np.asarray(rig.T, dtype=np.float64).reshape(3, 1)
    if not np.linalg.norm(T) > 1e-9:
        raise CalibrationError(f"{rig.path}: rectification failed: T is zero, so the cameras "
                               "sit at one place; expected the right camera's offset from the "
                               "left (metres)")
    left, right = rig.left, rig.right
    raw = left.size
    try:
        if fisheye:
            R1, R2, P1, P2, _ = cv2.fisheye.stereoRectify(
                left.K, left.D.reshape(4, 1), right.K, right.D.reshape(4, 1), raw, rig.R, T,
                flags=cv2.fisheye.CALIB_ZERO_DISPARITY, newImageSize=raw,
                balance=FISHEYE_BALANCE, fov_scale=1.0)
            crop, size = f"balance {FISHEYE_BALANCE:g}", raw
        else:
            def stereo_rectify(alpha: float, size: tuple[int, int]):
                return cv2.stereoRectify(left.K, left.D, right.K, right.D, raw, rig.R, T,
                                         flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
                                         newImageSize=size)

            # alpha 1 shows all of both raw images; its valid-pixel rectangles give the
            # shape of what both cameras see.
            *_, roi1, roi2 = stereo_rectify(1.0, raw)
            x0, y0 = max(roi1[0], roi2[0]), max(roi1[1], roi2[1])
            x1 = min(roi1[0] + roi1[2], roi2[0] + roi2[2])
            y1 = min(roi1[1] + roi1[3], roi2[1] + roi2[3])
            size = _shaped_like(raw, x1 - x0, y1 - y0)
            R1, R2, P1, P2, *_ = stereo_rectify(ALPHA, size)
            crop = f"alpha {ALPHA:g}"
    except cv2.error as err:
        raise CalibrationError(f"{rig.path}: rectification failed in OpenCV "
                               f"({opencv_reason(err)})") from None
    if not all(np.all(np.isfinite(m)) for m in (R1, R2, P1, P2)):
        raise CalibrationError(f"{rig.path}: rectification failed: OpenCV's result is not "
                               "finite; expected intrinsics, R and T of two cameras side by side")
    R1, R2, P1, P2 = (np.asarray(m, dtype=np.float64) for m in (R1, R2, P1, P2))
    return R1, R2, P1, P2, crop, size


_ROI_INSET_PX = 2
"""How far (px, both sides together) OpenCV's valid-pixel rectangles fall inside the image."""


def _shaped_like(raw: tuple[int, int], valid_w: int, valid_h: int) -> tuple[int, int]:
    """The raw size widened (or heightened) to the aspect of the area both cameras see, so
    alpha 0 keeps its whole width and height (the raw size would crop the longer side)."""
    w, h = raw
    if valid_w <= 0 or valid_h <= 0:
        return raw  # no common rectangle found: alpha 0 on the raw size, checked below
    aspect = valid_w / valid_h
    # OpenCV's valid rectangles stop about a pixel inside each border even without
    # distortion: a shape within that of the raw one is the raw shape.
    if aspect > w / h:
        wide = int(round(h * aspect))
        return (wide, h) if wide > w + _ROI_INSET_PX else raw
    tall = int(round(w / aspect))
    return (w, tall) if tall > h + _ROI_INSET_PX else raw


def _outside(rig: StereoRig, rotations, K_rect: np.ndarray, size: tuple[int, int]) -> bool:
    """Whether some border pixel of either rectified eye (of ``size``) samples outside its
    raw image."""
    import cv2

    w, h = size
    xs, ys = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    border = np.concatenate([
        np.stack([xs, np.zeros(w)], 1), np.stack([xs, np.full(w, h - 1.0)], 1),
        np.stack([np.zeros(h), ys], 1), np.stack([np.full(h, w - 1.0), ys], 1)])
    rays_rect = np.hstack([border, np.ones((len(border), 1))]) @ np.linalg.inv(K_rect).T
    zero = np.zeros((3, 1))
    for cam, R in zip((rig.left, rig.right), rotations, strict=True):
        rays = rays_rect @ R  # raw_from_rect = R^T, applied to row vectors
        if np.any(rays[:, 2] <= 0):
            return True
        pts = rays.reshape(-1, 1, 3)
        if cam.model == "equidistant":
            uv = cv2.fisheye.projectPoints(pts, zero, zero, cam.K, cam.D.reshape(4, 1))[0]
        else:
            uv = cv2.projectPoints(pts, zero, zero, cam.K, cam.D)[0]
        uv = uv.reshape(-1, 2)
        rw, rh = cam.size
        if np.any((uv < 0) | (uv > (rw - 1, rh - 1))):
            return True
    return False


def _least_zoom(rig: StereoRig, rotations, P1: np.ndarray, size: tuple[int, int]) -> float:
    """The least magnification (>= 1, principal point kept) of the rectified view at which
    no pixel of either eye lies outside its raw image. OpenCV fits ALPHA and FISHEYE_BALANCE
    to sample points of the raw border (the sides' midpoints for fisheye), which can leave a
    sliver of the corners outside."""
    K = np.asarray(P1, dtype=np.float64)[:, :3]

    def scaled(z: float) -> np.ndarray:
        Kz = K.copy()
        Kz[0, 0] *= z
        Kz[1, 1] *= z
        return Kz

    if not _outside(rig, rotations, K, size):
        return 1.0
    lo, hi = 1.0, 1.25
    while _outside(rig, rotations, scaled(hi), size):
        lo, hi = hi, hi * 1.25
        if hi > 16:
            raise CalibrationError(f"{rig.path}: rectification failed: the rectified view "
                                   "reaches outside the raw images at any zoom; expected "
                                   "intrinsics, R and T of two cameras side by side")
    for _ in range(30):  # to ~1e-9 of the zoom
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if not _outside(rig, rotations, scaled(mid), size) else (mid, hi)
    return hi


def _rectified_calib(rig: StereoRig, P1: np.ndarray, P2: np.ndarray,
                     size: tuple[int, int]) -> StereoCalib:
    """The StereoCalib of a rectified pair's projections, after checking it is one."""
    where = rig.files[-1] if rig.given is not None else rig.path
    fx, fy, cx, cy = P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2]
    if not (fx > 0 and fy > 0):
        raise CalibrationError(f"{where}: rectification failed: the rectified fx, fy are "
                               f"{fx:g}, {fy:g}; expected > 0")
    # The files print a few digits: a tenth of a thousandth of a pixel is agreement.
    if not np.allclose(P2[:, :3], P1[:, :3], rtol=1e-6, atol=1e-4) or np.any(
            np.abs(P1[:, 3]) > 1e-4):
        raise CalibrationError(
            f"{where}: the rectified projections differ in fx, fy, cx or cy (or the left one "
            "is offset); expected one camera matrix for both and P_left[:, 3] = 0")
    if abs(P2[1, 3]) > abs(P2[0, 3]) or abs(P2[2, 3]) > 1e-9 * abs(P2[0, 3]):
        raise CalibrationError(
            f"{where}: the rectified cameras are one above the other (P_right[:, 3] = "
            f"{P2[0, 3]:.4g}, {P2[1, 3]:.4g}, {P2[2, 3]:.4g}); expected left and right side by "
            "side")
    baseline = -P2[0, 3] / fx
    if baseline <= 0:
        raise CalibrationError(
            f"{where}: the right camera sits {-baseline:.4f} m to the left of the left one; "
            "expected it to the right (swap left/ and right/, or check the sign of T)")
    if baseline > MAX_BASELINE_M:
        raise CalibrationError(
            f"{where}: the baseline comes out {baseline:.4g}; expected metres, at most "
            f"{MAX_BASELINE_M:g} (is T in millimetres? divide it by 1000)")
    return StereoCalib(fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy),
                       baseline_m=float(baseline), width=int(size[0]), height=int(size[1]))


def raw_view_maps(camera: Camera, R: np.ndarray, P: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of rectifying one camera: for each raw pixel, where it lies in the view
    rectified by ``R`` (rect_from_raw) and ``P`` (its 3x3 or 3x4 projection), as float32 maps
    for ``cv2.remap`` of a rectified image into the raw camera's view (test data, checks of a
    calibration against images rectified elsewhere)."""
    import cv2

    w, h = camera.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    K3 = np.asarray(P, dtype=np.float64)[:, :3]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if camera.model == "equidistant":
        out = cv2.fisheye.undistortPoints(pts, camera.K, camera.D.reshape(4, 1), R=R, P=K3,
                                          criteria=criteria)
    else:
        out = cv2.undistortPointsIter(pts, camera.K, camera.D, R, K3, criteria)
    out = out.reshape(h, w, 2).astype(np.float32)
    return out[..., 0].copy(), out[..., 1].copy()
