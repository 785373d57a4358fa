"""SGBM baseline: exact synthetic ground truth, the synthetic world, and real KITTI LiDAR."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tsmap.core import ConfigError, StereoCalib, StereoFrame
from tsmap.depth.metrics import disparity_metrics
from tsmap.depth.sgbm import SgbmConfig, SgbmEstimator, lr_consistent

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
DRIVE = DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0009_sync"


def _texture(h: int, w: int, rng: np.random.Generator):
    """A smooth-but-detailed random texture, evaluable at fractional columns."""
    from scipy.ndimage import gaussian_filter, map_coordinates

    field = sum(gaussian_filter(rng.random((h, w)), s) * (s ** 0.5) for s in (0.7, 2.0, 5.0))
    field = (field - field.min()) / (field.max() - field.min()) * 220 + 15

    def sample(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return map_coordinates(field, [y, x], order=3, mode="reflect")
    return sample


def planar_pair(h=120, w=320, seed=0):
    """(left, right, gt disparity, occlusion): a tilted background plane (disparity 12..26 px)
    and a fronto-parallel box at 40 px in front of it, each with its own texture; the right
    view is rendered surface by surface so occlusions are exact."""
    rng = np.random.default_rng(seed)
    tex_bg, tex_fg = _texture(h, w + 64, rng), _texture(h, w + 64, rng)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    a, b, c = 12.0, 0.03, 0.04  # background d = a + b x_left + c y
    d_fg, bx0, bx1, by0, by1 = 40.0, 150, 230, 30, 95
    in_box = (x >= bx0) & (x < bx1) & (y >= by0) & (y < by1)
    gt = np.where(in_box, d_fg, a + b * x + c * y)
    left = np.where(in_box, tex_fg(x, y), tex_bg(x, y))

    # Right pixel xr sees the box when xr + d_fg falls inside it, else the background point
    # whose left column x_l satisfies x_l - d(x_l) = xr.
    xl_bg = (x + a + c * y) / (1.0 - b)
    xl_fg = x + d_fg
    sees_box = (xl_fg >= bx0) & (xl_fg < bx1) & (y >= by0) & (y < by1)
    right = np.where(sees_box, tex_fg(xl_fg, y), tex_bg(xl_bg, y))

    # A left pixel is occluded when its right-view column is out of the image or covered by
    # the box (background only).
    xr_left = x - gt
    xr_i = np.clip(np.rint(xr_left).astype(int), 0, w - 1)
    covered = ~in_box & sees_box[np.arange(h)[:, None], xr_i]
    occlusion = (xr_left < 0) | covered

    def rgb(img):
        return np.repeat(np.clip(np.rint(img), 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return rgb(left), rgb(right), gt.astype(np.float32), occlusion


def _frame(left, right, gt=None, occ=None, fx=300.0, baseline=0.5):
    h, w = left.shape[:2]
    calib = StereoCalib(fx, fx, w / 2, h / 2, baseline, w, h)
    return StereoFrame(0, 0.0, left, right, calib, gt_disparity=gt, gt_occlusion=occ)


@pytest.fixture(scope="module")
def pair():
    return planar_pair()


def test_lr_consistent_by_hand():
    dl = np.array([[0.0, 1.0, 2.0, 2.0, 3.0]], dtype=np.float32)
    dr = np.array([[1.0, 1.0, 2.0, 0.0, 5.0]], dtype=np.float32)
    # x=1 -> xr 0 (1 vs 1 ok); x=2 -> 0 (2 vs 1 ok at 1); x=3 -> 1 (2 vs 1 ok); x=4 -> 1 (3 vs 1)
    got = lr_consistent(dl, dr, 1.0)
    np.testing.assert_array_equal(got, [[False, True, True, True, False]])
    np.testing.assert_array_equal(lr_consistent(dl, dr, 0.5), [[False, True, False, False, False]])


def test_synthetic_planar_pair_accuracy_and_occlusions(pair):
    left, right, gt, occ = pair
    est = SgbmEstimator(SgbmConfig(num_disparities=64))
    out = est(_frame(left, right))
    assert out.disparity.shape == gt.shape and out.disparity.dtype == np.float32
    m = disparity_metrics(out.disparity, gt, pred_valid=out.valid, occlusion=occ)
    assert m["noc"]["epe"] < 1.0, m["noc"]
    assert m["noc"]["d1"] < 2.0, m["noc"]
    # Past the search border nearly every visible pixel gets a value.
    beyond = np.zeros_like(occ)
    beyond[:, 64:] = True
    dens = disparity_metrics(out.disparity, np.where(beyond & ~occ, gt, 0),
                             pred_valid=out.valid)["all"]["density"]
    assert dens > 85.0
    # The left-right check removes pixels hidden behind the box (SGBM's uniqueness test
    # already drops many) but not visible ones.
    no_lr = SgbmEstimator(SgbmConfig(num_disparities=64, lr_check=False))(_frame(left, right))
    occ_box = occ & beyond
    assert occ_box.sum() > 300
    assert out.valid[occ_box].mean() < 0.1
    assert out.valid[occ_box].mean() < 0.6 * no_lr.valid[occ_box].mean()
    m_no = disparity_metrics(no_lr.disparity, gt, pred_valid=no_lr.valid, occlusion=occ)
    assert m["noc"]["density"] > m_no["noc"]["density"] - 1.0
    # OpenCV's SGBM leaves the first num_disparities columns without values.
    plain = SgbmEstimator(SgbmConfig(num_disparities=64, fill_left_border=False))
    assert plain(_frame(left, right)).valid[:, :60].mean() < 0.05


def test_one_estimator_in_two_threads_at_once_gives_each_frame_its_own_depth():
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    if not DRIVE.is_dir():
        pytest.skip(f"real KITTI drive not found at {DRIVE}")
    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    # Real frames: two threads sharing one matcher overwrite each other's buffers there.
    seq = KittiRawSequence(DRIVE)
    frames = [seq[i] for i in range(0, 40, 5)]
    est = SgbmEstimator()
    alone = [est(f).disparity for f in frames]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # as the pipeline runs them: each call in its own thread only
    try:
        with ThreadPoolExecutor(2) as pool:  # the matcher's scratch buffers are not shared
            together = list(pool.map(est, frames * 3))
    finally:
        cv2.setNumThreads(threads)
    for k, out in enumerate(together):
        np.testing.assert_array_equal(out.disparity, alone[k % len(frames)])
    # A race shows only now and then; which matcher each thread holds, always.
    with ThreadPoolExecutor(1) as pool:
        other = pool.submit(est._matcher, 192).result()
    assert est._matcher(192) is est._matcher(192) and other is not est._matcher(192)


def test_left_border_is_matched_over_the_range_the_right_image_holds(pair):
    left, right, gt, occ = pair
    out = SgbmEstimator(SgbmConfig(num_disparities=64))(_frame(left, right))
    assert out.partial_search_columns == 64
    assert SgbmEstimator(SgbmConfig(num_disparities=64, fill_left_border=False))(
        _frame(left, right)).partial_search_columns == 0
    x = np.arange(gt.shape[1])[None, :].repeat(gt.shape[0], 0)
    border = (x < 64) & ~occ
    # The background's disparity there is 12..15 px: everything right of it can be matched.
    assert out.valid[border & (x >= 20)].mean() > 0.85
    m = disparity_metrics(np.where(border, out.disparity, 0), np.where(border, gt, 0),
                          pred_valid=out.valid & border)["all"]
    assert m["epe"] < 1.0, m
    # No match may land left of the right image's first column.
    assert (out.disparity[out.valid] < x[out.valid]).all()
    # The border's confidence carries the share of the range that was searched, squared.
    inner = out.valid & (x >= 80) & (x < 140)
    edge = out.valid & (x >= 20) & (x < 32)
    assert out.confidence[edge].max() <= (32 / 64) ** 2 + 1e-6
    assert np.median(out.confidence[inner]) > 0.9
    assert (out.confidence[~out.valid] == 0).all()


def test_spread_confidence_drops_at_depth_edges():
    from tsmap.depth.sgbm import spread_confidence

    d = np.full((20, 40), 20.0, np.float32)
    d[:, 20:] = 30.0  # a 10 px depth edge at column 20
    valid = np.ones_like(d, bool)
    valid[5, 5] = False
    c = spread_confidence(d, valid, 0.5)
    assert c[10, 5] == pytest.approx(1.0) and c[10, 35] == pytest.approx(1.0)
    assert c[10, 19] < 0.05 and c[10, 20] < 0.05  # the 5x5 window straddles the edge
    assert c[5, 5] == 0.0


def test_texture_confidence_by_hand():
    from tsmap.depth.sgbm import texture_confidence

    y, x = np.mgrid[0:30, 0:60].astype(np.float32)
    ramp = 2.0 * x  # 2 grey levels per px along the epipolar line
    c = texture_confidence(np.repeat(ramp[..., None], 3, axis=2).astype(np.uint8), 1.0)
    assert c[15, 10:50] == pytest.approx(4.0 / 5.0, abs=1e-4)  # t = 4, 4 / (4 + 1)
    rows = (y % 8 < 4) * 200.0  # horizontal stripes: texture across the line only
    assert np.abs(texture_confidence(rows.astype(np.uint8), 1.0)).max() == 0.0
    assert texture_confidence(np.full((30, 60), 255, np.uint8), 1.0).max() == 0.0


def test_kitti_blown_out_sky_gets_no_confidence():
    if not DRIVE.is_dir():
        pytest.skip(f"real KITTI drive not found at {DRIVE}")
    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    frame = KittiRawSequence(DRIVE)[30]
    sky = (slice(0, 10), slice(900, 1240))  # saturated at 255 in both eyes
    assert (frame.left[sky] == 255).all()
    plain = SgbmEstimator(SgbmConfig(confidence_texture_grey=None))(frame)
    out = SgbmEstimator()(frame)
    # SGBM propagates a disparity of ~30 px (13 m) into it, with a confident spread.
    assert plain.valid[sky].mean() > 0.9 and np.median(plain.confidence[sky]) > 0.5
    assert out.confidence[sky].max() < 0.01
    assert (out.confidence <= plain.confidence + 1e-6).all()
    road = (slice(300, 370), slice(400, 800))
    v = plain.valid[road]
    assert np.median(out.confidence[road][v] / plain.confidence[road][v]) > 0.9


def test_depth_follows_disparity_and_invalid_is_zero(pair):
    left, right, _, _ = pair
    frame = _frame(left, right, fx=300.0, baseline=0.5)
    out = SgbmEstimator(SgbmConfig(num_disparities=64))(frame, np.eye(4))
    v = out.valid
    np.testing.assert_allclose(out.depth_m[v], 150.0 / out.disparity[v], rtol=1e-6)
    assert (out.depth_m[~v] == 0).all() and (out.disparity[~v] == 0).all()
    assert (out.disparity[v] > 0).all()


def test_downscale_keeps_full_resolution_and_accuracy(pair):
    left, right, gt, occ = pair
    out = SgbmEstimator(SgbmConfig(num_disparities=64, downscale=0.5))(_frame(left, right))
    assert out.disparity.shape == gt.shape
    m = disparity_metrics(out.disparity, gt, pred_valid=out.valid, occlusion=occ)["noc"]
    assert m["epe"] < 2.0 and m["density"] > 50.0, m


@pytest.mark.parametrize("kw", [dict(num_disparities=100), dict(block_size=4),
                                dict(mode="fast"), dict(downscale=0.0), dict(lr_max_diff=-1),
                                dict(confidence_texture_grey=0.0)])
def test_config_validation(kw):
    with pytest.raises(ConfigError):
        SgbmConfig(**kw)


def test_synthetic_world_street():
    synthetic = pytest.importorskip("tsmap.app.datasets.synthetic",
                                    reason="the synthetic world is not in this checkout")
    seq = synthetic.make_synthetic(synthetic.SyntheticConfig(scene="street", frames=2,
                                                             height=160, width=384))
    frame = seq[1]
    out = SgbmEstimator(SgbmConfig(num_disparities=64))(frame)
    m = disparity_metrics(out.disparity, frame.gt_disparity, pred_valid=out.valid,
                          occlusion=frame.gt_occlusion, max_disp=64.0)
    # Measured at 384x160: NOC EPE 0.51 px, D1 1.1 %, density 76 %.
    key = "noc" if "noc" in m else "all"
    assert m[key]["epe"] < 1.5, m[key]
    assert m[key]["density"] > 60.0, m[key]


def test_kitti_frame0_against_velodyne():
    if not DRIVE.is_dir():
        pytest.skip(f"real KITTI drive not found at {DRIVE}")
    from tsmap.app.datasets.kitti_raw import KittiRawSequence

    frame = KittiRawSequence(DRIVE)[0]
    assert frame.gt_disparity is not None
    out = SgbmEstimator()(frame)
    m = disparity_metrics(out.disparity, frame.gt_disparity, pred_valid=out.valid)["all"]
    assert m["n_gt"] > 10000
    assert m["epe"] < 2.5 and m["d1"] < 10.0 and m["density"] > 60.0, m


def test_search_range_is_clamped_to_narrow_images():
    # 64 px wide: 192 disparities cannot be searched; the matcher must shrink, not crash.
    rng = np.random.default_rng(5)
    left = rng.integers(0, 255, size=(32, 64, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    disp, valid = SgbmEstimator(SgbmConfig()).disparity(left, right)
    assert disp.shape == (32, 64) and valid.dtype == bool
    assert np.all(disp[valid] < 64)
