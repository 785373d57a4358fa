"""Unrectified stereo folders: real KITTI images through the raw path, each calibration form
on a synthetic pair with known K, D, R, T, the rectified calibration in the run folder, and
the bad inputs (one line naming the file and what was expected, exit 2)."""

from __future__ import annotations

import contextlib
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from tsmap.app.cli import main
from tsmap.app.datasets import GenericSequence
from tsmap.app.datasets.rectify import raw_view_maps
from tsmap.app.datasets.rig import Camera
from tsmap.core import CalibrationError

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("rectify_kitti", ROOT / "bench" / "rectify_kitti.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)  # the one writer of the un-rectified drive and its comparisons


@contextlib.contextmanager
def one_line(error: type[Exception], names: Path | str, *expected: str):
    """The block raises ``error`` with a one-line message naming ``names`` and holding every
    ``expected`` text."""
    with pytest.raises(error) as info:
        yield
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert str(names) in msg, msg
    for text in expected:
        assert text in msg, msg


# -------------------------------------------------------------------- the synthetic rig

W, H = 320, 240
KR = np.array([[200.0, 0.0, 160.0], [0.0, 200.0, 120.0], [0.0, 0.0, 1.0]])
"""The true rectified pair's camera matrix."""
B = 0.12
"""The true baseline (m)."""
KR_ROS = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
"""The camera_info pair's rectified camera matrix: the true rectified view zoomed in until
it lies inside the raw images."""


def rotation(*deg: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.radians(np.array(deg, dtype=np.float64)))[0]


QL, QR = rotation(1.0, -2.0, 0.5), rotation(-0.8, 1.5, -0.7)
"""raw_from_rect of each eye: how far each raw camera turns from the rectified pair."""
DISTORTION = {
    "radtan": (np.array([-0.25, 0.08, 0.001, -0.0005, -0.01]),
               np.array([-0.22, 0.06, -0.0008, 0.0006, -0.008])),
    "rational": (np.array([-0.25, 0.08, 0.001, -0.0005, -0.01, 0.02, -0.01, 0.003]),
                 np.array([-0.22, 0.06, -0.0008, 0.0006, -0.008, 0.01, 0.005, -0.002])),
    "radtan4": (np.array([-0.25, 0.08, 0.001, -0.0005]), np.array([-0.22, 0.06, -0.0008, 0.0006])),
    "equidistant": (np.array([0.06, -0.03, 0.01, -0.002]), np.array([0.05, -0.02, 0.008, -0.001])),
}
K1 = np.array([[260.0, 0.0, 158.0], [0.0, 258.0, 121.0], [0.0, 0.0, 1.0]])
K2 = np.array([[255.0, 0.0, 163.0], [0.0, 256.0, 118.0], [0.0, 0.0, 1.0]])
R_TRUE = QR @ QL.T
"""right_from_left of the raw cameras: x_raw_r = QR (QL^T x_raw_l - [B, 0, 0])."""
T_TRUE = -QR @ np.array([B, 0.0, 0.0])


def texture(seed: int) -> np.ndarray:
    """A smooth random RGB texture (bilinear sampling twice stays near it)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (H // 4, W // 4, 3)).astype(np.float32)
    img = cv2.GaussianBlur(cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC), (0, 0), 1.5)
    return np.clip(img, 0, 255).astype(np.uint8)


ORIGINAL = (texture(1), texture(2))
"""The true rectified left and right images (each eye is compared with its own)."""


def write_raw_pair(folder: Path, model: str, n: int = 2, size=(W, H)) -> None:
    """``left/``, ``right/``: the true rectified images in the raw cameras' view."""
    import cv2

    model_cv = "equidistant" if model == "equidistant" else "radtan"
    for side, K, D, Q, img in (("left", K1, DISTORTION[model][0], QL, ORIGINAL[0]),
                               ("right", K2, DISTORTION[model][1], QR, ORIGINAL[1])):
        mx, my = raw_view_maps(Camera(K, D, model_cv, (W, H)), Q.T, KR)
        raw = cv2.remap(img, mx, my, cv2.INTER_LINEAR)
        if size != (W, H):
            raw = cv2.resize(raw, size)
        (folder / side).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            assert cv2.imwrite(str(folder / side / f"{i:06d}.png"), raw[:, :, ::-1])


def write_opencv(path: Path, model: str = "radtan", plain: bool = False, drop=(), **replace):
    """A stereoCalibrate result: FileStorage YAML, or plain YAML lists (``plain``)."""
    import cv2

    D1, D2 = DISTORTION[model]
    entries = {"K1": K1, "D1": D1.reshape(1, -1), "K2": K2, "D2": D2.reshape(1, -1),
               "R": R_TRUE, "T": T_TRUE.reshape(3, 1), "image_width": W, "image_height": H}
    if model == "equidistant":
        entries["distortion_model"] = "fisheye"
    entries.update(replace)
    entries = {k: v for k, v in entries.items() if k not in drop}
    if plain:
        path.write_text(yaml.safe_dump({k: np.asarray(v).tolist() if isinstance(v, np.ndarray)
                                        else v for k, v in entries.items()}))
        return
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        fs.write(k, v)
    fs.release()


def ros_info(side: str, model: str, **replace) -> dict:
    """A camera_info of a stereo calibration whose R are the true rectified pair's, and P
    theirs with KR_ROS."""
    K, D = (K1, DISTORTION[_MODEL_OF[model]][0]) if side == "left" else (
        K2, DISTORTION[_MODEL_OF[model]][1])
    R = (QL if side == "left" else QR).T
    P = np.hstack([KR_ROS, [[0.0 if side == "left" else -KR_ROS[0, 0] * B], [0.0], [0.0]]])

    def mat(a: np.ndarray) -> dict:
        a = np.atleast_2d(a)
        return {"rows": a.shape[0], "cols": a.shape[1], "data": a.ravel().tolist()}

    info = {"image_width": W, "image_height": H, "camera_name": f"stereo/{side}",
            "camera_matrix": mat(K), "distortion_model": model,
            "distortion_coefficients": mat(D), "rectification_matrix": mat(R),
            "projection_matrix": mat(P)}
    info.update(replace)
    return info


_MODEL_OF = {"plumb_bob": "radtan", "rational_polynomial": "rational", "equidistant": "equidistant"}


def write_ros(folder: Path, model: str, left: dict | None = None, right: dict | None = None):
    (folder / "left.yaml").write_text(yaml.safe_dump(left or ros_info("left", model)))
    (folder / "right.yaml").write_text(yaml.safe_dump(right or ros_info("right", model)))
    (folder / "calib.yaml").write_text("left: left.yaml\nright: right.yaml\n")


def kalibr_chain(model: str, **cam1) -> dict:
    D1, D2 = DISTORTION["equidistant" if model == "equidistant" else "radtan4"]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_TRUE, T_TRUE

    def cam(K, D) -> dict:
        return {"camera_model": "pinhole",
                "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
                "distortion_model": model, "distortion_coeffs": D.tolist(),
                "resolution": [W, H], "rostopic": "/cam/image_raw"}

    chain = {"cam0": cam(K1, D1), "cam1": {"T_cn_cnm1": T.tolist(), **cam(K2, D2)}}
    chain["cam1"].update(cam1)
    return chain


def make_folder(tmp_path: Path, form: str, model: str) -> Path:
    folder = tmp_path / f"{form}-{model}"
    if form == "ros":
        write_raw_pair(folder, _MODEL_OF[model])
        write_ros(folder, model)
    elif form == "kalibr":
        write_raw_pair(folder, "equidistant" if model == "equidistant" else "radtan4")
        (folder / "calib.yaml").write_text(yaml.safe_dump(kalibr_chain(model)))
    else:
        write_raw_pair(folder, model)
        write_opencv(folder / "calib.yaml", model, plain=form == "opencv-plain")
    return folder


# --------------------------------------------------------------- each form, rectified back


@pytest.mark.parametrize(("form", "model"), [
    ("opencv", "radtan"), ("opencv", "rational"), ("opencv", "equidistant"),
    ("opencv-plain", "radtan"), ("ros", "plumb_bob"), ("ros", "rational_polynomial"),
    ("ros", "equidistant"), ("kalibr", "radtan"), ("kalibr", "equidistant"),
])
def test_each_form_rectifies_back_to_the_true_pair(tmp_path, form, model):
    seq = GenericSequence(make_folder(tmp_path, form, model))
    rect = seq.rectification
    assert rect is not None and rect.rig.form == form.split("-")[0]
    # The baseline is the rig's: |T| (stereoRectify), -P2[0,3] / fx (ROS).
    assert seq.calib.baseline_m == pytest.approx(B, rel=1e-9)
    # Each eye's view turns from the true rectified one by the same rotation, about the
    # baseline (x): a rectification is unique up to that and the intrinsics. ROS gives the
    # true pair's rotations itself.
    Ql, Qr = rect.R1 @ QL, rect.R2 @ QR
    assert np.abs(Ql - Qr).max() < 1e-9
    assert np.abs(Ql @ [1.0, 0.0, 0.0] - [1.0, 0.0, 0.0]).max() < 1e-9
    if form == "ros":
        assert np.abs(Ql - np.eye(3)).max() < 1e-12 and np.allclose(seq.calib.K, KR_ROS)
    # The crop keeps only what the raw images saw: no black border (alpha 0, balance 0).
    assert min(rect.inside) == 1.0
    frame = seq[0]
    for eye, img in enumerate((frame.left, frame.right)):
        Q = (QL.T @ rect.R1.T) if eye == 0 else (QR.T @ rect.R2.T)
        diff, compared = bench.image_agreement(img, ORIGINAL[eye], seq.calib.K, KR, Q)
        assert compared > 0.95, (eye, compared)  # measured 1.0
        # Measured 0.79-0.86 grey levels (two bilinear samplings, two roundings to uint8).
        assert diff < 1.1, (eye, diff)


def test_rectified_calibration_in_the_run_folder(tmp_path, capsys):
    folder = make_folder(tmp_path, "opencv", "radtan")
    seq = GenericSequence(folder)
    out = tmp_path / "run"
    code = main(["run", str(folder), "--frames", "2", "--depth", "sgbm", "--out", str(out),
                 "--viewer", "none"])
    assert code == 0
    written = yaml.safe_load((out / "rectified_calib.yaml").read_text())
    c = seq.calib
    for key, value in (("fx", c.fx), ("fy", c.fy), ("cx", c.cx), ("cy", c.cy),
                       ("baseline", c.baseline_m), ("width", c.width), ("height", c.height)):
        assert written[key] == pytest.approx(value, rel=1e-12), key
    assert written["source"]["form"] == "opencv"
    assert written["source"]["files"] == [str(folder / "calib.yaml")]
    assert written["source"]["crop"] == "alpha 0"
    assert np.allclose(written["left_rect_from_raw"], seq.rectification.R1, atol=1e-15)
    # The file is a rectified calib.yaml in itself: the rectified frames with it read back
    # as the same pair.
    again = tmp_path / "rectified"
    import cv2

    for side in ("left", "right"):
        (again / side).mkdir(parents=True)
    f = seq[0]
    cv2.imwrite(str(again / "left" / "0.png"), f.left[:, :, ::-1])
    cv2.imwrite(str(again / "right" / "0.png"), f.right[:, :, ::-1])
    (again / "calib.yaml").write_text((out / "rectified_calib.yaml").read_text())
    back = GenericSequence(again)
    assert back.rectification is None and back.calib == seq.calib
    capsys.readouterr()
    assert main(["info", str(folder)]) == 0
    text = capsys.readouterr().out
    assert re.search(r"\nrectified +OpenCV stereoCalibrate calibration in calib\.yaml \(radtan\), "
                     rf"raw {W}x{H}, alpha 0\n", text), text
    assert re.search(rf"\nsize +{c.width}x{c.height}\n", text), text


def test_rectified_folder_is_read_as_before(tmp_path, fake):
    """The rectified form: no rectification, no extra file, pixels untouched."""
    from tsmap.app.datasets.base import read_rgb

    seq = GenericSequence(fake.make_generic(tmp_path, n=1))
    assert seq.rectification is None and seq.run_files() == {} and seq.info().extras == {}
    assert np.array_equal(seq[0].left, read_rgb(seq.left_files[0]))


# ------------------------------------------------------------- real images: KITTI raw 0009


def test_kitti_unrectified_and_rectified_back(tmp_path, real_drive):
    positions = [0, 25, 50]
    folder = bench.write_unrectified(real_drive, tmp_path / "raw", positions)
    seq = GenericSequence(folder)
    rig = bench.drive_rig(real_drive)
    # The raw height, widened to the shape both cameras see (barrel distortion: wider).
    raw_w, raw_h = rig["size"]
    assert seq.calib.height == raw_h and seq.calib.width > raw_w
    assert seq.calib.baseline_m == pytest.approx(np.linalg.norm(rig["T"]), rel=1e-12)
    for row in bench.compare_frames(real_drive, folder, positions):
        for eye in "lr":
            # Measured 1.58-2.03 grey levels (the raw view's edges hold less detail than
            # the drive's images) on 91.4 % of tsmap's pixels (the rest lies outside what
            # the drive's rectified images kept of the raw view).
            assert row[f"grey_diff_{eye}"] < 2.5, row
            assert row[f"compared_{eye}"] > 0.88, row
        # The bound: SGBM on the pair rectified back within 0.5 px EPE of SGBM on
        # the drive's pair (measured 0.26-0.35 px).
        assert row["epe_px"] < 0.5, row
        assert row["pixels"] > 250_000, row  # measured 301-373 k


# ------------------------------------------------------------------------- bad input


def opencv_folder(tmp_path: Path, **kw) -> Path:
    folder = tmp_path / "cam"
    write_raw_pair(folder, "radtan", n=1)
    write_opencv(folder / "calib.yaml", **kw)
    return folder


@pytest.mark.parametrize("form", ["opencv", "ros", "kalibr"])
def test_calibration_size_must_match_the_images(tmp_path, form):
    folder = tmp_path / form
    write_raw_pair(folder, "radtan", n=1, size=(2 * W, 2 * H))
    if form == "opencv":
        write_opencv(folder / "calib.yaml")
    elif form == "ros":
        write_ros(folder, "plumb_bob")
    else:
        (folder / "calib.yaml").write_text(yaml.safe_dump(kalibr_chain("radtan")))
    with one_line(CalibrationError, folder / "calib.yaml", f"image size {W}x{H} does not match",
                  f"{folder / 'left' / '000000.png'} ({2 * W}x{2 * H})",
                  "expected the size the cameras were calibrated at"):
        GenericSequence(folder)


@pytest.mark.parametrize(("build", "names", "expected"), [
    (lambda f: write_opencv(f / "calib.yaml", drop=("D2", "T")), "calib.yaml",
     "the OpenCV stereo calibration lacks D2, T (expected K1, D1, K2, D2, R, T and "
     "image_width, image_height (or image_size))"),
    (lambda f: write_opencv(f / "calib.yaml", drop=("K1", "R")), "calib.yaml",
     "lacks K1, R"),
    (lambda f: write_opencv(f / "calib.yaml", drop=("image_width",)), "calib.yaml",
     "lacks the image size"),
    (lambda f: write_opencv(f / "calib.yaml", plain=True, drop=("T",)), "calib.yaml",
     "lacks T"),
    (lambda f: write_ros(f, "plumb_bob", right={
        k: v for k, v in ros_info("right", "plumb_bob").items() if k != "projection_matrix"}),
     "right.yaml", "the right camera_info lacks projection_matrix"),
    (lambda f: (f / "calib.yaml").write_text("left: left.yaml\n"), "calib.yaml",
     "needs both left: and right:"),
    (lambda f: (f / "calib.yaml").write_text("left: l.yaml\nright: r.yaml\n"), "calib.yaml",
     "left: l.yaml does not exist"),
    (lambda f: (f / "calib.yaml").write_text(yaml.safe_dump(
        {"cam0": kalibr_chain("radtan")["cam0"]})), "calib.yaml",
     "the Kalibr camchain lacks cam1"),
    (lambda f: (f / "calib.yaml").write_text(yaml.safe_dump(
        kalibr_chain("radtan", T_cn_cnm1=None))), "calib.yaml",
     "cam1 lacks T_cn_cnm1 (expected the 4x4 transform of cam1 from cam0)"),
    (lambda f: (f / "calib.yaml").write_text(yaml.safe_dump(
        kalibr_chain("radtan", intrinsics=None))), "calib.yaml",
     "the Kalibr camchain's cam1 lacks intrinsics"),
])
def test_missing_entries(tmp_path, build, names, expected):
    folder = tmp_path / "cam"
    write_raw_pair(folder, "radtan", n=1)
    build(folder)
    with one_line(CalibrationError, folder / names, expected):
        GenericSequence(folder)


@pytest.mark.parametrize(("build", "names", "expected"), [
    (lambda f: write_opencv(f / "calib.yaml", distortion_model="division"), "calib.yaml",
     "distortion_model 'division' is not supported; expected one of plumb_bob, radtan, "
     "rational_polynomial, fisheye, equidistant"),
    (lambda f: write_ros(f, "plumb_bob", left=ros_info("left", "plumb_bob",
                                                       distortion_model="fov")),
     "left.yaml", "distortion_model 'fov' is not supported; expected one of plumb_bob, "
     "rational_polynomial, equidistant"),
    (lambda f: (f / "calib.yaml").write_text(yaml.safe_dump(
        kalibr_chain("radtan", distortion_model="fov"))), "calib.yaml",
     "cam1 distortion_model 'fov' is not supported; expected one of radtan, equidistant, equi"),
    (lambda f: (f / "calib.yaml").write_text(yaml.safe_dump(
        kalibr_chain("radtan", camera_model="omni"))), "calib.yaml",
     "cam1 camera_model 'omni' is not supported; expected pinhole"),
    (lambda f: write_opencv(f / "calib.yaml", D1=np.zeros((1, 6))), "calib.yaml",
     "key D1 has 6 numbers, expected 4 or 5 or 8 or 12 or 14"),
    (lambda f: write_opencv(f / "calib.yaml", model="equidistant",
                            D1=np.zeros((1, 5))), "calib.yaml",
     "key D1 has 5 coefficients, expected 4 for the equidistant (fisheye) model"),
    (lambda f: (f / "calib.yaml").write_text(yaml.safe_dump(
        kalibr_chain("equidistant", distortion_model="radtan"))), "calib.yaml",
     "the left camera's distortion model is equidistant but the right's radtan; expected one "
     "model for both"),
])
def test_unsupported_models(tmp_path, build, names, expected):
    folder = tmp_path / "cam"
    write_raw_pair(folder, "radtan", n=1)
    build(folder)
    with one_line(CalibrationError, folder / names, expected):
        GenericSequence(folder)


@pytest.mark.parametrize(("replace", "expected"), [
    ({"T": np.zeros((3, 1))}, "rectification failed: T is zero"),
    ({"T": np.array([[0.0], [-B], [0.0]])}, "the rectified cameras are one above the other"),
    ({"T": np.array([[B], [0.0], [0.0]])},
     "the right camera sits 0.1200 m to the left of the left one; expected it to the right"),
    ({"T": np.array([[-120.0], [0.0], [0.0]])},
     "the baseline comes out 120; expected metres, at most 5 (is T in millimetres?"),
    ({"R": np.diag([1.0, 1.0, 2.0])}, "key R is not a rotation"),
    ({"K1": np.diag([260.0, -258.0, 1.0])}, "key K1 is not a camera matrix"),
    ({"R": rotation(0.0, 120.0, 0.0)},
     "rectification failed: the rectified view reaches outside the raw images at any zoom"),
])
def test_rigs_that_do_not_rectify(tmp_path, replace, expected):
    folder = opencv_folder(tmp_path, **replace)
    with one_line(CalibrationError, folder / "calib.yaml", expected):
        GenericSequence(folder)


def test_ros_pair_that_is_not_a_rectified_stereo_pair(tmp_path):
    folder = tmp_path / "cam"
    write_raw_pair(folder, "radtan", n=1)
    P = np.hstack([KR_ROS, np.zeros((3, 1))])
    mono = ros_info("right", "plumb_bob", projection_matrix={"rows": 3, "cols": 4,
                                                            "data": P.ravel().tolist()})
    write_ros(folder, "plumb_bob", right=mono)
    with one_line(CalibrationError, folder / "right.yaml", "projection_matrix has Tx = 0",
                  "expected the right camera_info of a stereo calibration"):
        GenericSequence(folder)
    P[0, 0], P[0, 3] = 310.0, -310.0 * B
    other = ros_info("right", "plumb_bob", projection_matrix={"rows": 3, "cols": 4,
                                                             "data": P.ravel().tolist()})
    write_ros(folder, "plumb_bob", right=other)
    with one_line(CalibrationError, folder / "right.yaml",
                  "the rectified projections differ in fx, fy, cx or cy"):
        GenericSequence(folder)


def test_unreadable_opencv_storage(tmp_path):
    folder = opencv_folder(tmp_path)
    calib = folder / "calib.yaml"
    calib.write_text("%YAML:1.0\n---\nK1: [1, 2\n")
    with one_line(CalibrationError, calib, "not readable as OpenCV FileStorage YAML"):
        GenericSequence(folder)
    calib.write_text("%YAML:1.0\n---\nK1: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
                     "  data: [1, 2]\n")
    with one_line(CalibrationError, calib, "key K1 is not a readable matrix"):
        GenericSequence(folder)


def test_cli_exit_code(tmp_path, capsys):
    folder = opencv_folder(tmp_path, T=np.zeros((3, 1)))
    out = tmp_path / "run"
    for args in (["info", str(folder)], ["run", str(folder), "--out", str(out)]):
        assert main(args) == 2, args
        lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("tsmap: error: "), lines
        assert f"{folder / 'calib.yaml'}: rectification failed: T is zero" in lines[0]
    assert not out.exists()  # nothing half-written
