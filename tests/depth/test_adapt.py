"""Online adaptation (depth/adapt.py): the self-supervised loss on exact stereo pairs, the
step order, the collapse guard, saving and continuing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tsmap.app.estimators import BUNDLED_WEIGHTS
from tsmap.core.errors import ConfigError
from tsmap.core.types import StereoCalib, StereoFrame
from tsmap.depth.adapt import (
    AdaptConfig,
    AdaptRecord,
    OnlineAdapter,
    image_moments,
    photometric_error,
    self_supervised_loss,
    ssim_distance,
    visible_mask,
    warp_right_to_left,
)
from tsmap.depth.checkpoint import load_checkpoint, save_checkpoint
from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator
from tsmap.depth.model import TemporalStereo
from tsmap.depth.types import TemporalStereoConfig


def test_warp_with_the_true_disparity_reproduces_the_left_image(make_pair):
    left, right, gt = make_pair(64, 128)
    warped = warp_right_to_left(right, gt)
    visible = visible_mask(gt)
    assert visible.float().mean() > 0.8
    err = (warped - left).abs().amax(1, keepdim=True)[visible]
    assert float(err.max()) < 1e-5


def test_visible_mask_marks_out_of_view_and_occluded_pixels():
    # One row: background at 2 px, a near block (6 px) at x = 10..15. The block lands at
    # x - 6 = 4..9 in the right image, where the background pixels 6..9 would land: hidden.
    d = torch.full((1, 1, 1, 24), 2.0)
    d[..., 10:16] = 6.0
    m = visible_mask(d)[0, 0, 0].numpy()
    expected = np.ones(24, bool)
    expected[:2] = False  # x - d < 0: outside the right image
    expected[6:10] = False  # hidden behind the block
    assert (m == expected).all(), m.astype(int)
    # A slanted surface (0.3 px more disparity per column) hides nothing.
    slope = 5.0 + 0.3 * torch.arange(24.0).view(1, 1, 1, 24)
    assert visible_mask(slope)[0, 0, 0, 8:].all()  # x < 8 lands left of the image


def test_ssim_distance_matches_the_windowed_definition():
    # SSIM written out window by window (3x3, the border reflected) in float64 numpy.
    rng = np.random.default_rng(3)
    a = rng.random((1, 3, 7, 9))
    b = np.clip(a + 0.2 * rng.standard_normal(a.shape), 0, 1)
    pa = np.pad(a, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="reflect")
    pb = np.pad(b, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="reflect")
    expected = np.zeros_like(a)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    for c in range(3):
        for y in range(7):
            for x in range(9):
                wa, wb = pa[0, c, y:y + 3, x:x + 3], pb[0, c, y:y + 3, x:x + 3]
                ma, mb = wa.mean(), wb.mean()
                va, vb = wa.var(), wb.var()
                cov = ((wa - ma) * (wb - mb)).mean()
                ssim = (2 * ma * mb + c1) * (2 * cov + c2) / \
                    ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
                expected[0, c, y, x] = np.clip((1 - ssim) / 2, 0, 1)
    ta, tb = torch.from_numpy(a).float(), torch.from_numpy(b).float()
    got = ssim_distance(ta, tb).numpy()
    np.testing.assert_allclose(got, expected, atol=2e-5)
    again = ssim_distance(ta, tb, image_moments(ta)).numpy()  # the left's moments reused
    np.testing.assert_array_equal(again, got)
    assert expected.max() > 0.05  # the images differ: the check is not of zeros


def test_photometric_error_is_lowest_at_the_true_disparity(make_pair):
    left, right, gt = make_pair(64, 128)
    mask = visible_mask(gt).float()
    errs = {}
    for shift in (-1.0, 0.0, 1.0, 3.0):
        e = photometric_error(left, right, gt + shift, 0.85)
        errs[shift] = float((e * mask).sum() / mask.sum())
    # At the truth only the SSIM windows across the box's edges are off (L1 alone is 0).
    assert errs[0.0] < 0.005
    assert float((photometric_error(left, right, gt, 0.0) * mask).sum()) < 1e-4
    assert min(errs[-1.0], errs[1.0]) > 20 * errs[0.0]
    assert errs[3.0] > 2 * errs[1.0]


def test_loss_parts_and_gradient(make_pair):
    left, right, gt = make_pair(64, 128)
    d = (gt + 0.5).requires_grad_(True)
    total, parts = self_supervised_loss([d], left, right, AdaptConfig(smoothness=0.1))
    total.backward()
    assert set(parts) == {"photometric", "smoothness", "total"}
    assert parts["total"] == pytest.approx(parts["photometric"] + 0.1 * parts["smoothness"],
                                           rel=1e-5)
    assert d.grad is not None and float(d.grad.abs().sum()) > 0
    # Proxy labels at the true disparity pull towards it.
    proxy = gt.clone()
    _, with_proxy = self_supervised_loss([gt + 2.0], left, right, AdaptConfig(proxy=1.0),
                                         proxy, proxy > 0)
    assert with_proxy["proxy"] == pytest.approx(1.5, abs=1e-4)  # smooth L1 of 2 px


def test_config_checks():
    for bad in ({"every": 0}, {"lr": 0.0}, {"train": "trunk"}, {"levels": 5},
                {"warmup": -1}, {"ssim_alpha": 1.5}, {"proxy": -1.0}):
        with pytest.raises(ConfigError):
            AdaptConfig(**bad)


def _frame(left, right, index=0):
    h, w = left.shape[-2:]
    img = lambda t: (t[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)  # noqa: E731
    calib = StereoCalib(fx=100.0, fy=100.0, cx=(w - 1) / 2, cy=(h - 1) / 2, baseline_m=0.5,
                        width=w, height=h)
    return StereoFrame(index=index, timestamp_s=0.1 * index, left=img(left), right=img(right),
                       calib=calib)


def _tiny(seed=0):
    torch.manual_seed(seed)
    return TemporalStereo(TemporalStereoConfig.tiny()).eval()


def _estimator(model, cfg: AdaptConfig):
    adapter = OnlineAdapter(model, cfg, "cpu", "fp32")
    est = TemporalStereoEstimator(EstimatorConfig(network_size=None, precision="fp32",
                                                  device="cpu"),
                                  model=adapter.inference_model)
    est.adapter = adapter
    return est


@pytest.mark.parametrize("levels", [1, 2])
def test_steps_lower_the_photometric_loss_of_the_pair(make_pair, levels):
    left, right, _ = make_pair(96, 192, disparities=(4.0, 10.0))
    # The bundled weights (a random network has no gradient worth following yet).
    adapter = OnlineAdapter(load_checkpoint(BUNDLED_WEIGHTS),
                            AdaptConfig(warmup=0, train="all", lr=3e-4, proxy=0.0,
                                        levels=levels), "cpu", "fp32")
    frame = _frame(left, right)
    losses = []
    for _ in range(10):
        with torch.enable_grad():
            out = adapter.model(left, right, intermediate=True)
        losses.append(adapter.step(out, left, right, frame).loss["photometric"])
    # Measured with the bundled small weights at the default lr: 0.062 -> 0.023 after 8 steps
    # and 0.017 after 12, falling at every step, with one level or two. (At 1e-3 on every
    # weight Adam overshoots again and again, 0.062 -> 0.097 at step 9, and where the spikes
    # fall moves with rounding at the 1e-6 level: no test of descent there.)
    assert all(b < a for a, b in zip(losses, losses[1:], strict=False)), losses
    assert losses[-1] < 0.5 * losses[0], losses



def test_proxy_labels_pull_the_aggregation_towards_them_and_leave_the_trunk(make_pair):
    from tsmap.core.types import DepthFrame

    left, right, gt = make_pair(96, 192, disparities=(4.0, 10.0))
    frame = _frame(left, right)
    g = gt[0, 0].numpy()
    labelled = np.zeros_like(g, dtype=bool)
    labelled[:, 40:] = True  # labels on part of the image, as SGBM leaves holes
    calls = []

    def sgbm(f):  # a stand-in for SGBM: the exact disparity where it answers
        calls.append(f.index)
        return DepthFrame(disparity=np.where(labelled, g, 0).astype(np.float32),
                          depth_m=np.zeros_like(g), valid=labelled,
                          confidence=np.ones_like(g))

    model = load_checkpoint(BUNDLED_WEIGHTS)
    trunk = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    adapter = OnlineAdapter(model, AdaptConfig(warmup=0), "cpu", "fp32", sgbm=sgbm)
    assert adapter.config.train == "aggregation" and adapter.config.proxy > 0

    def epe():
        with torch.no_grad():
            d = adapter.model(left, right).disparity[0, 0].numpy()
        return float(np.abs(d - g)[labelled].mean())

    before, proxies = epe(), []
    for _ in range(8):
        with torch.enable_grad():
            out = adapter.model(left, right, intermediate=True)
        proxies.append(adapter.step(out, left, right, frame).loss["proxy"])
    assert len(calls) == 8
    assert epe() < 0.8 * before, (before, epe())
    assert proxies[-1] < 0.8 * proxies[0], proxies
    for k, v in adapter.model.backbone.state_dict().items():
        assert torch.equal(v, trunk[k]), k  # aggregation only: the trunk is as loaded

def test_the_frame_is_answered_before_its_step_and_weights_change_after(make_pair):
    left, right, _ = make_pair(96, 192, disparities=(4.0, 10.0))
    frame = _frame(left, right)
    model = _tiny()
    plain = TemporalStereoEstimator(EstimatorConfig(network_size=None, precision="fp32",
                                                    device="cpu", mode="single"),
                                    model=load_via_file(model))
    est = _estimator(model, AdaptConfig(every=1, warmup=0, lr=1e-3))
    est.config.mode = "single"
    before = plain(frame).disparity
    first = est(frame)
    assert est.last_adapt is not None and est.last_adapt.index == 0
    np.testing.assert_allclose(first.disparity, before, atol=1e-4)
    second = est(_frame(left, right, index=1))
    assert np.abs(second.disparity - before).mean() > 1e-3  # the step changed the weights
    assert est.adapter.steps == 2


def load_via_file(model, tmp=None):
    """An independent copy of ``model`` through a checkpoint round trip."""
    import io

    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    copy = TemporalStereo(model.cfg).eval()
    copy.load_state_dict(torch.load(buf))
    return copy


def test_every_and_warmup(make_pair):
    left, right, _ = make_pair(96, 192, disparities=(4.0, 10.0))
    est = _estimator(_tiny(), AdaptConfig(every=3, warmup=2))
    for i in range(7):
        est(_frame(left, right, index=i))
    adapted = [r.index for r in est.adapter.records]
    assert adapted == [0, 3, 6]
    assert est.adapter.steps == 2 + 3  # warm-up steps are steps, not records
    # A frame already stepped on (a run resumed after that frame's step) is not again.
    est(_frame(left, right, index=6))
    assert [r.index for r in est.adapter.records] == [0, 3, 6]


def test_a_frozen_trunk_is_the_prepared_one_computed_once_in_the_warm_up(make_pair,
                                                                          monkeypatch):
    from tsmap.depth.backbone import Backbone

    left, right, _ = make_pair(96, 192, disparities=(4.0, 10.0))
    cfg = AdaptConfig(warmup=3, lr=1e-3, proxy=0.0)
    fast = OnlineAdapter(_tiny(), cfg, "cpu", "fp32")
    plain = OnlineAdapter(_tiny(), cfg, "cpu", "fp32")
    calls = []
    trunk_forward = Backbone.forward

    def counted(self, *args, **kwargs):
        calls.append(1)
        return trunk_forward(self, *args, **kwargs)

    monkeypatch.setattr(Backbone, "forward", counted)
    fast.warm_up(left, right, _frame(left, right))
    assert len(calls) == 1 and "forward" not in vars(fast.model.backbone)
    for _ in range(3):  # the same steps, the prepared trunk run every time
        with torch.enable_grad(), plain.prepared_trunk():
            plain._update(plain.model(left, right, intermediate=True), left, right, None)
    assert len(calls) == 4
    for (name, a), b in zip(fast.model.aggregation.state_dict().items(),
                            plain.model.aggregation.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6), name
    # What the prepared trunk stands in for: the master's own features, BatchNorm folded
    # (float32 rounding only).
    with torch.no_grad():
        imgs = fast.model.backbone.normalise(torch.cat([left, right]))
        own = fast.model.backbone(imgs)
        with fast.prepared_trunk():
            prepared = fast.model.backbone(imgs)
    assert "forward" not in vars(fast.model.backbone)
    flat = lambda out: [*out[0], *out[1]]  # noqa: E731  (features, shift caches)
    assert len(flat(own)) == len(flat(prepared)) > 1
    for a, b in zip(flat(own), flat(prepared), strict=True):
        assert torch.allclose(a, b, atol=1e-5 * float(a.abs().max())), a.shape
    # The whole network trained: the trunk is not frozen, so it runs at every step.
    calls.clear()
    every = OnlineAdapter(_tiny(), AdaptConfig(warmup=2, train="all", proxy=0.0), "cpu", "fp32")
    every.warm_up(left, right, _frame(left, right))
    assert len(calls) == 2


def test_guard_restores_the_last_good_weights_when_the_loss_rises():
    adapter = OnlineAdapter(_tiny(), AdaptConfig(guard_window=2, guard_rise=0.25, warmup=0),
                            "cpu", "fp32")
    p = next(adapter.model.parameters())

    def record(i, loss):
        rec = AdaptRecord(index=i, loss={"photometric": loss}, ms=0.0)
        adapter.records.append(rec)
        adapter._guard(rec)

    record(0, 0.10)
    record(1, 0.10)  # first window: reference 0.10, weights kept as good
    good = p.detach().clone()
    with torch.no_grad():
        p.add_(1.0)  # what a run of bad steps would do
    record(2, 0.10)
    record(3, 0.20)  # window mean 0.15 > 0.10 * 1.25: restore
    assert torch.equal(p.detach(), good)
    assert len(adapter.fallbacks) == 1
    fb = adapter.fallbacks[0]
    assert fb["frames"] == [2, 3] and fb["restored_frame"] == 1
    assert "restored the weights after frame 1" in fb["message"]
    # The new level is the reference: a harder scene is not rejected again and again.
    with torch.no_grad():
        p.add_(1.0)
    record(4, 0.16)
    record(5, 0.16)
    assert len(adapter.fallbacks) == 1 and not torch.equal(p.detach(), good)


def test_adapted_weights_save_load_and_continue(make_pair, tmp_path):
    left, right, _ = make_pair(96, 192, disparities=(4.0, 10.0))
    est = _estimator(_tiny(), AdaptConfig(every=1, warmup=0))
    for i in range(3):
        est(_frame(left, right, index=i))
    path = save_checkpoint(est.adapter.model, tmp_path / "adapted.pt")
    loaded = load_checkpoint(path)  # strict: the architecture as released
    for (k, a), b in zip(est.adapter.model.state_dict().items(),
                         loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    # The inference copy, refolded in place after each step, is the master prepared anew.
    fresh = est.adapter._prepared()
    with torch.no_grad():
        a = est.adapter.inference_model(left, right).disparity
        b = fresh(left, right).disparity
    assert float((a - b).abs().max()) <= 1e-3
    torch.save(est.adapter.state(), tmp_path / "adapt_state.pt")  # as a run saves it
    state = torch.load(tmp_path / "adapt_state.pt", weights_only=False)
    again = OnlineAdapter(loaded, AdaptConfig(every=1, warmup=0), "cpu", "fp32")
    again.load_state(state)
    assert again.steps == est.adapter.steps and again.frames_seen == 3
    assert [r.index for r in again.records] == [0, 1, 2]
    assert again.warmed_up
    # The same next step from the same weights and optimiser state.
    f = _frame(left, right, index=3)
    outs = []
    for ad in (est.adapter, again):
        with torch.enable_grad():
            out = ad.model(left, right, intermediate=True)
        ad.step(out, left, right, f)
        outs.append(next(ad.model.parameters()).detach().clone())
    torch.testing.assert_close(outs[0], outs[1])


def test_proxy_labels_are_chosen_by_the_spread_confidence():
    """The labels' threshold was set for SGBM's spread confidence; the texture term the map
    uses would drop the road's labels under it (KITTI 0009: D1 18.3 -> 20.0 %)."""
    from tsmap.app.config import DepthConfig
    from tsmap.app.estimators import make_estimator
    from tsmap.depth.adapt import AdaptConfig

    if not BUNDLED_WEIGHTS.is_file():
        pytest.skip("no bundled weights")
    cfg = DepthConfig(method="temporalstereo", adapt=AdaptConfig(enabled=True, compare=False))
    assert cfg.sgbm.confidence_texture_grey is not None
    est = make_estimator(cfg, device="cpu")
    assert est.adapter.sgbm.config.confidence_texture_grey is None
    assert est.adapter.sgbm.config.confidence_spread_px == cfg.sgbm.confidence_spread_px
