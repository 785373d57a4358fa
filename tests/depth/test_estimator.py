"""TemporalStereoEstimator: sizes, disparity/intrinsics scaling, state keeping, reanchoring."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from tsmap.core.errors import ConfigError
from tsmap.core.types import StereoCalib, StereoFrame
from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator, lr_disagreement
from tsmap.depth.model import TemporalStereo
from tsmap.depth.types import StereoOutput, StereoState, TemporalStereoConfig


class ConstantNet(torch.nn.Module):
    """Stand-in network: disparity = 10 px everywhere at its input size; records its calls."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, left, right, state=None, cur_from_prev=None, K=None, baseline=None):
        self.calls.append(dict(size=tuple(left.shape[-2:]), state=state, T=cur_from_prev, K=K,
                               left=left))
        d = torch.full((left.shape[0], 1, *left.shape[-2:]), 10.0)
        st = StereoState(prev_disparity=d, image_size=tuple(left.shape[-2:]),
                         frames=(state.frames if state else 0) + 1)
        return StereoOutput(disparity=d, state=st)


def _frame(h=100, w=150, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)
    calib = StereoCalib(fx=100.0, fy=100.0, cx=74.5, cy=49.5, baseline_m=0.5, width=w,
                        height=h)
    return StereoFrame(index=0, timestamp_s=0.0, left=img, right=img.copy(), calib=calib)


def test_resize_scales_disparity_and_intrinsics():
    net = ConstantNet()
    est = TemporalStereoEstimator(EstimatorConfig(network_size=(96, 192)), model=net)
    fr = _frame()
    out = est(fr)
    assert out.disparity.shape == (100, 150) and out.valid.shape == (100, 150)
    # 10 px at width 192 is 10 * 150 / 192 px at width 150.
    assert np.allclose(out.disparity, 10 * 150 / 192, atol=1e-5)
    assert np.allclose(out.depth_m[out.valid], 100.0 * 0.5 / (10 * 150 / 192), rtol=1e-5)
    K = net.calls[0]["K"].cpu().numpy()
    ref = fr.calib.resized(192, 96)
    assert np.allclose(K, ref.K)
    assert net.calls[0]["size"] == (96, 192)


def test_pad_keeps_intrinsics_and_values():
    net = ConstantNet()
    est = TemporalStereoEstimator(EstimatorConfig(resize_mode="pad"), model=net)
    fr = _frame(100, 150)
    out = est(fr)
    assert net.calls[0]["size"] == (128, 160)
    assert np.allclose(out.disparity, 10.0)
    assert np.allclose(net.calls[0]["K"].cpu().numpy(), fr.calib.K)
    # The image is at the top-left, padded by repeating the last row/column.
    left = net.calls[0]["left"][0].permute(1, 2, 0).cpu().numpy()
    assert np.allclose(left[:100, :150] * 255, fr.left, atol=1e-3)
    assert np.allclose(left[110, 155] * 255, fr.left[-1, -1], atol=1e-3)


def test_valid_mask_from_disparity_range():
    net = ConstantNet()
    est = TemporalStereoEstimator(EstimatorConfig(network_size=(96, 192), max_disp=12.0),
                                  model=net)
    assert est(_frame()).valid.all()
    est2 = est.with_config(max_disp=9.0)
    out = est2(_frame())
    assert not out.valid.any() and (out.depth_m == 0).all()


def test_state_kept_in_temporal_mode_only():
    net = ConstantNet()  # no left-right check: every call below is one frame's forward
    est = TemporalStereoEstimator(EstimatorConfig(network_size=(96, 192), lr_check=False),
                                  model=net)
    T = np.eye(4)
    est(_frame())
    est(_frame(), T)
    assert net.calls[0]["state"] is None
    assert net.calls[1]["state"] is not None and net.calls[1]["T"] is not None
    assert est.state.frames == 2
    est(_frame(), None)  # unknown motion: single pair, state restarts
    assert net.calls[2]["state"] is None and est.state.frames == 1
    est.reset()
    assert est.state is None
    single = TemporalStereoEstimator(EstimatorConfig(network_size=(96, 192), mode="single",
                                                     lr_check=False), model=net)
    single(_frame())
    single(_frame(), T)
    assert net.calls[-1]["state"] is None and single.state is None


class TwoViewNet(torch.nn.Module):
    """Stand-in: the frame's forward answers ``left_px`` (a step to ``step_px`` from column
    ``step_col`` on), the mirrored pair's forward (every second call) ``right_px``."""

    def __init__(self, left_px, right_px, step_col=None, step_px=None, width=None):
        super().__init__()
        self.values, self.step_col, self.step_px = (left_px, right_px), step_col, step_px
        self.width = width  # answers are px at this input width, scaled to the actual one
        self.n = 0
        self.sizes = []

    def forward(self, left, right, state=None, cur_from_prev=None, K=None, baseline=None):
        self.sizes.append(tuple(left.shape[-2:]))
        v = float(self.values[self.n % 2])
        if self.width is not None:
            v *= left.shape[-1] / self.width
        d = torch.full((left.shape[0], 1, *left.shape[-2:]), v)
        if self.step_col is not None and self.n % 2 == 0:
            d[..., self.step_col:] = self.step_px
        self.n += 1
        return StereoOutput(disparity=d, state=StereoState(prev_disparity=d))


def test_left_right_disagreement_scales_the_confidence():
    cfg = EstimatorConfig(resize_mode="pad", mode="single", neighbourhood_spread_px=None,
                          lr_scale=1.0)
    out = TemporalStereoEstimator(cfg, model=TwoViewNet(10.0, 10.8))(_frame(100, 150))
    assert out.valid.all()  # dense: the check weighs, it does not cut
    # e = 0.8 px: 1 / (1 + (0.8 / 0.5)^2); x - 10 outside the right image: nothing.
    assert np.allclose(out.confidence[:, 11:], 1 / (1 + 1.6 ** 2), atol=1e-5)
    assert (out.confidence[:, :10] == 0).all()
    cut = TemporalStereoEstimator(replace(cfg, lr_threshold=0.5), model=TwoViewNet(10.0, 10.8))
    assert not cut(_frame(100, 150)).valid.any()
    agree = TemporalStereoEstimator(cfg, model=TwoViewNet(10.0, 10.0))(_frame(100, 150))
    assert np.allclose(agree.confidence[:, 11:], 1.0)


def test_mirrored_pair_at_a_smaller_size_answers_in_frame_pixels():
    # 200 x 300 padded to 224 x 320; the mirrored pair runs at half that, 128 x 160.
    cfg = EstimatorConfig(resize_mode="pad", mode="single", neighbourhood_spread_px=None)
    net = TwoViewNet(10.0, 10.8, width=320)
    out = TemporalStereoEstimator(cfg, model=net)(_frame(200, 300))
    assert net.sizes == [(224, 320), (128, 160)]
    assert np.allclose(out.confidence[5:-5, 15:-5], 1 / (1 + 1.6 ** 2), atol=1e-4)


def test_neighbourhood_spread_lowers_the_confidence_at_a_step():
    cfg = EstimatorConfig(resize_mode="pad", mode="single", lr_check=False)
    out = TemporalStereoEstimator(cfg, model=TwoViewNet(10.0, 0.0, 75, 20.0))(_frame(100, 150))
    c = out.confidence
    assert np.allclose(c[:, 10:70], 1.0) and np.allclose(c[:, 80:], 1.0)
    # Two columns either side of the step see both surfaces (s = 4-5 px): under 2 %.
    assert (c[:, 73:77] < 0.02).all()


def test_config_errors():
    with pytest.raises(ConfigError, match="mode"):
        EstimatorConfig(mode="video")
    with pytest.raises(ConfigError, match="network_size"):
        EstimatorConfig(network_size=(100, 200))
    with pytest.raises(ConfigError, match="lr_scale"):
        EstimatorConfig(lr_scale=1.5)
    with pytest.raises(ConfigError, match="lr_spread_px"):
        EstimatorConfig(lr_spread_px=0.0)
    with pytest.raises(ConfigError, match="neighbourhood_spread_px"):
        EstimatorConfig(neighbourhood_spread_px=-1.0)
    with pytest.raises(ConfigError, match="weights"):
        TemporalStereoEstimator(EstimatorConfig())


def test_lr_consistency():
    dl = np.full((4, 20), 3.0, dtype=np.float32)
    dr = np.full((4, 20), 3.0, dtype=np.float32)
    ok = lr_disagreement(dl, dr) <= 1.0
    assert ok[:, 4:].all() and not ok[:, :3].any()  # x - 3 falls outside for x < 3
    dr[:, 10] = 9.0
    ok = lr_disagreement(dl, dr) <= 1.0
    assert not ok[:, 13].any() and ok[:, 15].all()


@pytest.fixture(scope="module")
def tiny_estimator():
    torch.manual_seed(0)
    model = TemporalStereo(TemporalStereoConfig.tiny())
    return TemporalStereoEstimator(EstimatorConfig(network_size=(96, 160), lr_check=True),
                                   model=model)


def test_real_network_end_to_end(tiny_estimator):
    est = tiny_estimator
    est.reset()
    T = np.eye(4)
    T[2, 3] = -0.1
    for i in range(3):
        out = est(_frame(seed=i), None if i == 0 else T)
        assert out.disparity.shape == (100, 150)
        assert out.disparity.dtype == np.float32
        assert np.isfinite(out.disparity).all()
    assert est.state.frames == 3 and len(est.state.local_map) == 2


def test_reanchor_warps_local_map(tiny_estimator):
    est = tiny_estimator
    est.reset()
    T = np.eye(4)
    est(_frame(seed=3))
    est(_frame(seed=4), T)
    before = [m.clone() for m in est.state.local_map]
    est.reanchor(np.eye(4))
    assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(before, est.state.local_map,
                                                               strict=True))
    with pytest.raises(ConfigError, match="4, 4"):
        est.reanchor(np.eye(3))


def test_reanchor_moves_plane_by_correction():
    # Local map of a fronto-parallel plane; a correction of 1 m forward must turn its
    # disparity into fx8 * b / (Z - 1).
    net = ConstantNet()
    est = TemporalStereoEstimator(EstimatorConfig(network_size=(96, 128)), model=net)
    fx, b, Z = 80.0, 0.5, 5.0
    K = torch.tensor([[fx, 0, 63.5], [0, fx, 47.5], [0, 0, 1]], dtype=torch.float64)[None]
    d8 = (fx / 8) * b / Z
    est._state = StereoState(prev_disparity=torch.ones(1, 1, 96, 128), image_size=(96, 128),
                             local_map=[torch.full((1, 1, 12, 16), d8)], K=K,
                             baseline=torch.tensor([b], dtype=torch.float64), frames=1,
                             key_from_prev=torch.eye(4, dtype=torch.float64)[None])
    corr = np.eye(4)
    corr[2, 3] = -1.0
    est.reanchor(corr)
    centre = est.state.local_map[0][0, 0, 4:8, 5:11]
    assert torch.allclose(centre, torch.full_like(centre, (fx / 8) * b / (Z - 1)), atol=1e-3)
    # The keyframe motion absorbs the correction: key_from_cur = key_from_used @ inv(corr).
    assert np.allclose(est.state.key_from_prev[0].numpy(), np.linalg.inv(corr))
