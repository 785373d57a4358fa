"""tsmap's rectification on real images: a KITTI raw drive's rectified pairs are un-rectified
with the drive's own calibration and rectified back by the generic loader.

Usage: python bench/rectify_kitti.py [DRIVE_DIR] [--frames 0,25,50] [--out DIR]
       [--raw-scale S] [--timing] [--map]

The un-rectified folder: each rectified image_02 / image_03 frame is remapped into its raw
camera (K_0x, D_0x, S_0x; the rectifying rotation R_rect_0x and P_rect_0x of the drive's
calib_cam_to_cam.txt, inverted by OpenCV's iterative undistortion), written as a generic
``left/`` + ``right/`` folder with an OpenCV stereoCalibrate-style ``calib.yaml`` (K1 = K_02,
D1 = D_02, K2 = K_03, D2 = D_03, R and T the right camera from the left from R_0x, T_0x) and
the drive's timestamps. The raw cameras are resized by ``--raw-scale`` (default: the drive's
rectified focal length over its raw one, :func:`drive_rig`). The drive's rectification and
tsmap's share the camera centres but not the orientation (KITTI rectifies the whole rig to
cam0), so the comparisons go through the rotation between them (:func:`view_rotation`).

Prints per frame:
- the mean absolute grey difference of tsmap's rectified images with the drive's own, the
  drive's mapped into tsmap's view by that rotation, on the pixels both images cover;
- the EPE between SGBM's disparities (tsmap's SgbmEstimator, default settings) on the two
  pairs: tsmap's moved into the drive's view through 3-D, on the pixels both give a value
  (and the share of those over 3 px apart).

``--timing``: the time to decode a pair (two PNGs) and to rectify it (also with fixed-point
maps), and to open the folder (the one rectification), at the folder's raw size and at
1242x375 (the drive's rectified images taken as the raw pair of the drive's cameras resized
to 1242x375), over the frames given.
``--map``: ``tsmap run`` (SGBM, vo, defaults) on the drive (DIR/rectified), on the whole
un-rectified folder (DIR/unrectified) and on the control (DIR/resampled: that folder
rectified back with the drive's own R_rect and P_rect, the drive's geometry after the two
resamplings the test adds); each run's map and poses in the drive's rectified frame scored
against the drive's LiDAR as ``tsmap eval`` scores the first (map F, precision and recall at
0.1 / 0.2 / 0.5 m), and its trajectory against the LiDAR chain.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_DRIVE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw"
                 / "2011_09_26" / "2011_09_26_drive_0009_sync")


def drive_rig(drive: Path, scale: float | None = None) -> dict[str, np.ndarray]:
    """The colour pair's raw calibration from ``calib_cam_to_cam.txt`` one folder up: K, D,
    the raw size, the rectifying R_rect and P_rect of each camera, and R, T of cam3 from
    cam2 (x3 = R x2 + T, from x_i = R_0i x0 + T_0i). ``scale`` resizes the raw cameras (K
    and size; the distortion acts on normalised coordinates); None: by the drive's rectified
    focal length over its raw one, so that the raw view holds no more detail than the
    rectified images it is made from (at the drive's own size it would be an upsampled,
    blurred copy, which no real camera gives)."""
    from tsmap.app.datasets.base import calib_value, read_calib_txt

    path = Path(drive).parent / "calib_cam_to_cam.txt"
    c = read_calib_txt(path)

    def get(key: str, shape: tuple[int, ...]) -> np.ndarray:
        return calib_value(c, key, int(np.prod(shape)), path).reshape(shape)

    R02, T02, R03, T03 = get("R_02", (3, 3)), get("T_02", (3,)), get("R_03", (3, 3)), get(
        "T_03", (3,))
    K1, K2, P1 = get("K_02", (3, 3)), get("K_03", (3, 3)), get("P_rect_02", (3, 4))
    if scale is None:
        scale = P1[0, 0] / K1[0, 0]
    S = np.diag([scale, scale, 1.0])
    R = R03 @ R02.T
    return {
        "K1": S @ K1, "D1": get("D_02", (5,)), "K2": S @ K2, "D2": get("D_03", (5,)),
        "size": tuple(int(round(v * scale)) for v in get("S_02", (2,))), "scale": scale,
        "R_rect1": get("R_rect_02", (3, 3)), "P_rect1": P1,
        "R_rect2": get("R_rect_03", (3, 3)), "P_rect2": get("P_rect_03", (3, 4)),
        "R": R, "T": T03 - R @ T02,
    }


def write_opencv_calib(path: Path, rig: dict) -> None:
    """``calib.yaml`` as cv2.FileStorage writes a stereoCalibrate result."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key in ("K1", "D1", "K2", "D2", "R"):
        fs.write(key, np.asarray(rig[key], dtype=np.float64).reshape(3, -1) if key[0] in "KR"
                 else np.asarray(rig[key], dtype=np.float64).reshape(1, -1))
    fs.write("T", np.asarray(rig["T"], dtype=np.float64).reshape(3, 1))
    fs.write("image_width", int(rig["size"][0]))
    fs.write("image_height", int(rig["size"][1]))
    fs.release()


def write_unrectified(drive: Path, out: Path, positions: list[int] | None = None,
                      scale: float | None = None) -> Path:
    """The generic folder of the drive's frames at ``positions`` (all: None) in the raw
    cameras' view (resized by ``scale``, :func:`drive_rig`), with ``calib.yaml`` and
    ``timestamps.txt``; returns ``out``."""
    import cv2
    from tsmap.app.datasets import KittiRawSequence
    from tsmap.app.datasets.rectify import raw_view_maps
    from tsmap.app.datasets.rig import Camera

    seq = KittiRawSequence(drive)
    rig = drive_rig(drive, scale)
    positions = list(range(len(seq))) if positions is None else list(positions)
    maps = [raw_view_maps(Camera(rig[k], rig[d], "radtan", rig["size"]), rig[r], rig[p])
            for k, d, r, p in (("K1", "D1", "R_rect1", "P_rect1"),
                               ("K2", "D2", "R_rect2", "P_rect2"))]
    out = Path(out)
    for side in ("left", "right"):
        (out / side).mkdir(parents=True, exist_ok=True)
    for p in positions:
        frame = seq[p]
        for side, img, (mx, my) in (("left", frame.left, maps[0]), ("right", frame.right,
                                                                    maps[1])):
            raw = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            assert cv2.imwrite(str(out / side / f"{p:010d}.png"), raw[:, :, ::-1])
    t = seq.timestamps()
    (out / "timestamps.txt").write_text("".join(f"{t[p]:.9f}\n" for p in positions))
    write_opencv_calib(out / "calib.yaml", rig)
    return out


def write_resampled(drive: Path, folder: Path, out: Path, scale: float | None = None) -> Path:
    """The control: the un-rectified ``folder`` rectified back with the drive's own R_rect
    and P_rect (OpenCV's maps, bilinear), as a rectified generic folder with the drive's
    calibration: the drive's geometry after the two resamplings the raw path adds."""
    import cv2
    import yaml
    from tsmap.app.datasets import KittiRawSequence

    rig, calib = drive_rig(drive, scale), KittiRawSequence(drive).calib
    size = (calib.width, calib.height)
    maps = [cv2.initUndistortRectifyMap(rig[k], rig[d], rig[r], rig[p][:, :3], size,
                                        cv2.CV_32FC1)
            for k, d, r, p in (("K1", "D1", "R_rect1", "P_rect1"),
                               ("K2", "D2", "R_rect2", "P_rect2"))]
    out = Path(out)
    for side, (mx, my) in zip(("left", "right"), maps, strict=True):
        (out / side).mkdir(parents=True, exist_ok=True)
        for f in sorted((Path(folder) / side).glob("*.png")):
            raw = cv2.imread(str(f), cv2.IMREAD_COLOR)
            assert cv2.imwrite(str(out / side / f.name), cv2.remap(raw, mx, my,
                                                                   cv2.INTER_LINEAR))
    (out / "timestamps.txt").write_text((Path(folder) / "timestamps.txt").read_text())
    (out / "calib.yaml").write_text(yaml.safe_dump(
        {"fx": calib.fx, "fy": calib.fy, "cx": calib.cx, "cy": calib.cy,
         "baseline": calib.baseline_m, "width": calib.width, "height": calib.height}))
    return out


def view_rotation(rectification, rig: dict, eye: int) -> np.ndarray:
    """drive_rect_from_tsmap_rect of one eye (0 left, 1 right): both rectified views turn
    about the same camera centre."""
    R_tsmap = rectification.R1 if eye == 0 else rectification.R2
    return rig["R_rect1" if eye == 0 else "R_rect2"] @ R_tsmap.T


def image_agreement(tsmap_img: np.ndarray, drive_img: np.ndarray, K_tsmap: np.ndarray,
                    K_drive: np.ndarray, Q: np.ndarray) -> tuple[float, float]:
    """(mean absolute grey difference, share of tsmap's pixels compared): the drive's image
    mapped into tsmap's view by the homography of rotation Q, on the pixels it covers (2 px
    inside its border, where bilinear sampling has all its neighbours)."""
    import cv2

    h, w = tsmap_img.shape[:2]
    hd, wd = drive_img.shape[:2]
    H = K_drive @ Q @ np.linalg.inv(K_tsmap)
    warped = cv2.warpPerspective(drive_img, H, (w, h),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    q = np.stack([u, v, np.ones_like(u)], axis=-1) @ H.T
    du, dv = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    mask = (du >= 2) & (du <= wd - 3) & (dv >= 2) & (dv <= hd - 3)
    diff = np.abs(tsmap_img.astype(np.float64) - warped.astype(np.float64)).mean(axis=2)
    return float(diff[mask].mean()), float(mask.mean())


def disparity_transfer(d_tsmap: np.ndarray, valid_tsmap: np.ndarray, calib_tsmap,
                       calib_drive, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tsmap's disparities moved into the drive's left view: (row, column, disparity) of each
    valid tsmap pixel that lands inside the drive's image, the nearest drive pixel."""
    v, u = np.nonzero(valid_tsmap & (d_tsmap > 0))
    z = calib_tsmap.fx_baseline / d_tsmap[v, u].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64) @ np.linalg.inv(
        calib_tsmap.K).T
    X = (rays * z[:, None]) @ Q.T
    q = X @ calib_drive.K.T
    ud, vd = np.rint(q[:, 0] / q[:, 2]).astype(int), np.rint(q[:, 1] / q[:, 2]).astype(int)
    inside = (X[:, 2] > 0) & (ud >= 0) & (ud < calib_drive.width) & (vd >= 0) & (
        vd < calib_drive.height)
    return vd[inside], ud[inside], calib_drive.fx_baseline / X[inside, 2]


def disparity_epe(d_tsmap, valid_tsmap, calib_tsmap, d_drive, valid_drive, calib_drive,
                  Q) -> dict:
    """EPE between the two pairs' disparities in the drive's view, on the pixels both have."""
    vd, ud, d_moved = disparity_transfer(d_tsmap, valid_tsmap, calib_tsmap, calib_drive, Q)
    both = valid_drive[vd, ud]
    err = np.abs(d_moved[both] - d_drive[vd, ud][both])
    return {"epe_px": float(err.mean()), "pixels": int(both.sum()),
            "share_over_3px": float(np.mean(err > 3.0))}


def compare_frames(drive: Path, folder: Path, positions: list[int]) -> list[dict]:
    """Per frame: image agreement of each eye and SGBM's EPE (see the module docstring)."""
    from tsmap.app.datasets import GenericSequence, KittiRawSequence
    from tsmap.depth.sgbm import SgbmEstimator

    kitti, generic = KittiRawSequence(drive), GenericSequence(folder)
    rig = drive_rig(drive)
    rect = generic.rectification
    K_drive = kitti.calib.K
    sgbm = SgbmEstimator()
    rows = []
    for i, p in enumerate(positions):
        orig, mine = kitti[p], generic[i]
        row = {"position": p}
        for eye, (a, b) in enumerate(((mine.left, orig.left), (mine.right, orig.right))):
            row[f"grey_diff_{'lr'[eye]}"], row[f"compared_{'lr'[eye]}"] = image_agreement(
                a, b, generic.calib.K, K_drive, view_rotation(rect, rig, eye))
        d_t, ok_t = sgbm.disparity(mine.left, mine.right)
        d_o, ok_o = sgbm.disparity(orig.left, orig.right)
        row.update(disparity_epe(d_t, ok_t, generic.calib, d_o, ok_o, kitti.calib,
                                 view_rotation(rect, rig, 0)))
        rows.append(row)
    return rows


def timing(drive: Path, folder: Path, positions: list[int], out: Path,
           repeats: int = 20) -> list[str]:
    """Per pair (median and fastest ms over ``repeats`` passes): decoding, remapping with the
    float maps tsmap uses and with fixed-point ones, decoding plus rectification; and the
    one-time rectification when the folder is opened; at the folder's raw size and at
    1242x375 (the module docstring)."""
    import cv2
    from tsmap.app.datasets import GenericSequence
    from tsmap.app.datasets.base import read_rgb

    # 1242x375: the drive's rectified images as the raw pair of a calibration at that size
    # (the raw K scaled to it, the drive's distortion and rig).
    small = out / "timing_1242x375"
    for side, cam in (("left", "image_02"), ("right", "image_03")):
        (small / side).mkdir(parents=True, exist_ok=True)
        for p in positions:
            src = Path(drive) / cam / "data" / f"{p:010d}.png"
            (small / side / src.name).write_bytes(src.read_bytes())
    rig = dict(drive_rig(drive, 1.0))
    w0, h0 = rig["size"]
    S = np.diag([1242 / w0, 375 / h0, 1.0])
    rig.update(K1=S @ rig["K1"], K2=S @ rig["K2"], size=(1242, 375))
    write_opencv_calib(small / "calib.yaml", rig)

    def ms(v: list[float]) -> str:
        return f"{1e3 * np.median(v):.1f} ({1e3 * np.min(v):.1f})"

    lines = [f"ms a pair, median (fastest) over {repeats} passes; {cv2.getNumThreads()} "
             "OpenCV threads"]
    for path in (folder, small):
        t0 = time.perf_counter()
        seq = GenericSequence(path)
        opened = time.perf_counter() - t0
        rect = seq.rectification
        lx, ly, rx, ry = rect.maps
        fixed = (cv2.convertMaps(lx, ly, cv2.CV_16SC2), cv2.convertMaps(rx, ry, cv2.CV_16SC2))
        n = min(len(seq), len(positions))
        decode, remap, remap_fixed = [], [], []
        for _ in range(repeats):
            for i in range(n):
                t0 = time.perf_counter()
                a, b = read_rgb(seq.left_files[i]), read_rgb(seq.right_files[i])
                t1 = time.perf_counter()
                rect.remap(a, b)
                t2 = time.perf_counter()
                cv2.remap(a, *fixed[0], cv2.INTER_LINEAR)
                cv2.remap(b, *fixed[1], cv2.INTER_LINEAR)
                t3 = time.perf_counter()
                decode.append(t1 - t0)
                remap.append(t2 - t1)
                remap_fixed.append(t3 - t2)
        c, (w, h) = seq.calib, rect.rig.left.size
        total = list(np.add(decode, remap))
        lines.append(f"raw {w}x{h} -> {c.width}x{c.height}: decode {ms(decode)}, rectify "
                     f"{ms(remap)} (fixed-point maps {ms(remap_fixed)}), decode + rectify "
                     f"{ms(total)}; rectifying once at open {1e3 * opened:.0f} ms")
    return lines


def _tsmap(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "tsmap.app.cli", *args], check=True)


def map_scores(drive: Path, folder: Path, out: Path, scale: float | None = None) -> list[str]:
    """The three runs of ``--map`` and their scores (the module docstring)."""
    from tsmap.app.datasets import GenericSequence

    control = write_resampled(drive, folder, out / "resampled_frames", scale)
    runs = {"rectified": (drive, out / "rectified"), "resampled": (control, out / "resampled"),
            "unrectified": (folder, out / "unrectified")}
    for src, run in runs.values():
        if not (run / "cloud.ply").is_file():
            _tsmap("run", str(src), "--out", str(run), "--overwrite")
    Q = view_rotation(GenericSequence(folder).rectification, drive_rig(drive), 0)
    return [f"{name}: {score_run(drive, run, Q if name == 'unrectified' else None)}"
            for name, (_, run) in runs.items()]


def score_run(drive: Path, run: Path, Q: np.ndarray | None = None) -> str:
    """A run's map against the drive's LiDAR and its trajectory against the LiDAR chain, its
    map and poses first turned by ``Q`` (drive_rect_from_run_camera) where given."""
    import yaml
    from tsmap.app.config import AppConfig, from_dict, load_yaml
    from tsmap.app.datasets import KittiRawSequence
    from tsmap.app.lidar import build_lidar_reference, score_map, trajectory_against_lidar
    from tsmap.fusion.export import read_ply
    from tsmap.pose.trajectory import read_kitti

    kitti = KittiRawSequence(drive)
    cfg = from_dict(AppConfig, load_yaml(run / "config.yaml"))
    est = read_kitti(run / "poses_kitti.txt")
    pts = np.asarray(read_ply(run / "cloud.ply").points, dtype=np.float64)
    if Q is not None:
        Q4 = np.eye(4)
        Q4[:3, :3] = Q
        est = np.stack([Q4 @ T @ Q4.T for T in est])
        pts = pts @ Q.T
    positions = list(range(len(est)))
    ref = build_lidar_reference(kitti, positions, est, cfg.eval.lidar)
    m = score_map(pts, ref, kitti.calib, cfg.eval.lidar).metrics
    traj = trajectory_against_lidar(ref, positions, est, None)
    line = "  ".join(f"F/P/R@{k} {100 * v['fscore']:.1f}/{100 * v['precision']:.1f}/"
                     f"{100 * v['recall']:.1f} %" for k, v in m["at"].items())
    line += f"  median {m['error_median_m']:.3f} m; {_drift(traj)}"
    rec = run / "rectified_calib.yaml"
    if rec.is_file():
        r = yaml.safe_load(rec.read_text())
        line += (f"; rectified fx {r['fx']:.3f}, baseline {r['baseline']:.5f} m, "
                 f"{r['width']}x{r['height']}")
    return line


def _drift(traj: dict | None) -> str:
    if not traj:
        return "no trajectory against the LiDAR"
    e = traj["estimated"]
    return (f"against the LiDAR chain: ATE {e['ate_rmse_m']:.3f} m, endpoint drift "
            f"{e['endpoint_drift_pct']:.2f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drive", nargs="?", type=Path, default=DEFAULT_DRIVE)
    ap.add_argument("--frames", default="0,25,50", help="comma-separated positions")
    ap.add_argument("--out", type=Path, default=Path("runs/rectify_kitti"))
    ap.add_argument("--raw-scale", type=float, default=None,
                    help="resize of the raw cameras (default: rectified fx / raw fx)")
    ap.add_argument("--timing", action="store_true")
    ap.add_argument("--map", action="store_true")
    a = ap.parse_args()
    positions = [int(x) for x in a.frames.split(",")]
    folder = write_unrectified(a.drive, a.out / "frames", positions, a.raw_scale)
    for row in compare_frames(a.drive, folder, positions):
        print("  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in row.items()))
    if a.timing:
        for line in timing(a.drive, folder, positions, a.out):
            print(line)
    if a.map:
        whole = write_unrectified(a.drive, a.out / "all_frames", scale=a.raw_scale)
        for line in map_scores(a.drive, whole, a.out, a.raw_scale):
            print(line)


if __name__ == "__main__":
    main()
