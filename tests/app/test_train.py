"""tsmap train end to end at toy size: files, checkpoint, resume, and flag errors."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from tsmap.app.cli import main
from tsmap.app.train import TrainConfig, train


def tiny_config(steps: int) -> TrainConfig:
    return TrainConfig(network="tiny", steps=steps, batch=1, crop=(96, 128),
                       synthetic_size=(96, 320), synthetic_frames=3, synthetic_pool=1,
                       window=2, single_fraction=0.5, val_every=0, ckpt_every=1, log_every=1,
                       val_synthetic=1, val_frames=2, threads=2)


def test_train_writes_checkpoints_logs_and_resumes(tmp_path):
    from tsmap.depth.checkpoint import load_checkpoint

    out = tmp_path / "train"
    val = train(tiny_config(2), out)
    for name in ("last.pt", "step_000002.pt", "trainer_state.pt", "train_log.csv",
                 "val_log.csv", "curve.png", "train_config.yaml"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [r["phase"] for r in rows] == ["single", "temporal"]
    assert all(math.isfinite(float(r["loss"])) for r in rows)
    # Validation ran in both modes on the held-out sequence and on its occlusion split.
    for key in ("synthetic_single_all_epe", "synthetic_temporal_all_epe",
                "synthetic_temporal_occ_epe"):
        assert math.isfinite(val[key])
    model = load_checkpoint(out / "last.pt")
    assert model.cfg.fpn_channels == (16, 32, 64, 80)  # the tiny architecture was kept

    # Resuming continues from the saved step instead of starting over.
    train(tiny_config(3), out, resume=True)
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3]


def test_train_refuses_a_non_empty_folder_without_resume(tmp_path):
    from tsmap.core import OutputError

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="--resume"):
        train(tiny_config(1), tmp_path)
    assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("args,culprit", [(["--crop", "100x128"], "--crop"),
                                          (["--network", "huge"], "--network"),
                                          (["--teacher", "oracle"], "--teacher"),
                                          (["--init", "missing.pt"], "missing.pt"),
                                          (["--precision", "fp8"], "--precision")])
def test_train_flag_errors(capsys, tmp_path, args, culprit):
    code = main(["train", "--out", str(tmp_path / "t"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and culprit in err[0]


def _weights(path):
    import torch

    return torch.load(path, map_location="cpu", weights_only=False)["fp32_state_dict"]


def test_train_is_deterministic_for_a_seed(tmp_path):
    import dataclasses

    import torch

    cfg = dataclasses.replace(tiny_config(2), val_synthetic=0, ckpt_every=0)
    train(cfg, tmp_path / "a")
    train(cfg, tmp_path / "b")
    train(dataclasses.replace(cfg, seed=1), tmp_path / "c")
    a, b, c = (_weights(tmp_path / n / "trainer_state.pt") for n in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_train_model_overrides_reach_the_checkpoint_and_init(tmp_path):
    import dataclasses

    from tsmap.core import ConfigError
    from tsmap.depth.checkpoint import load_checkpoint

    cfg = dataclasses.replace(tiny_config(1), val_synthetic=0,
                              model={"adaptive_shifting": False, "past_costs": False})
    train(cfg, tmp_path / "ablated")
    model = load_checkpoint(tmp_path / "ablated" / "last.pt")
    assert not model.cfg.adaptive_shifting and not model.cfg.past_costs
    assert model.cfg.fpn_channels == (16, 32, 64, 80)

    # Fine-tuning with a behaviour switch keeps the --init weights' architecture...
    init = str(tmp_path / "ablated" / "last.pt")
    train(dataclasses.replace(cfg, init=init, model={"past_costs": True}), tmp_path / "ft")
    assert load_checkpoint(tmp_path / "ft" / "last.pt").cfg.past_costs
    # ...and a switch that changes tensor shapes is refused, naming it.
    with pytest.raises(ConfigError, match="multi_level_cost"):
        train(dataclasses.replace(cfg, init=init, model={"multi_level_cost": False}),
              tmp_path / "bad")
    assert not (tmp_path / "bad").exists()  # nothing half-made
    with pytest.raises(ConfigError, match="unknown"):
        train(dataclasses.replace(cfg, model={"no_such_switch": True}), tmp_path / "bad2")


def _cache_frames(root):
    return sorted(p.relative_to(root) for p in root.rglob("*.npz"))


def test_frame_cache_serves_what_the_renderer_gives(tmp_path):
    import numpy as np
    from tsmap.app.datasets.synthetic import make_synthetic
    from tsmap.app.train import FrameCache

    cache = FrameCache(tmp_path / "c", max_gb=1.0)
    seq = make_synthetic(scene="street", frames=2, height=96, width=160, seed=3)
    cached = cache.wrap(seq)
    first = cached[1]
    assert (cache.hits, cache.misses) == (0, 1)
    again = cached[1]
    assert (cache.hits, cache.misses) == (1, 1)
    ref = seq[1]
    for name in ("left", "right", "gt_disparity", "gt_occlusion", "gt_dynamic",
                 "gt_world_from_cam"):
        assert np.array_equal(getattr(again, name), getattr(ref, name)), name
        assert np.array_equal(getattr(first, name), getattr(ref, name)), name
    assert again.timestamp_s == ref.timestamp_s and again.calib == ref.calib
    # Another seed or size is another folder; an unreadable file is rendered again.
    other = cache.wrap(make_synthetic(scene="street", frames=2, height=96, width=192, seed=3))
    assert other.folder != cached.folder
    bad = cached.folder / "000001.npz"
    bad.write_bytes(b"truncated")
    assert np.array_equal(cached[1].left, ref.left)
    assert cache.misses == 2


def test_frame_cache_key_follows_every_renderer_module(tmp_path, monkeypatch):
    """The renderer is a package: an edit to any of its modules (not only its __init__) must
    move the cache to a new folder."""
    import shutil
    from pathlib import Path

    from tsmap.app.datasets import synthetic
    from tsmap.app.datasets.synthetic import SyntheticConfig
    from tsmap.app.train import FrameCache

    copy = tmp_path / "renderer"
    shutil.copytree(Path(synthetic.__file__).parent, copy,
                    ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(synthetic, "__file__", str(copy / "__init__.py"))
    config = SyntheticConfig(frames=2, height=96, width=160)
    before = FrameCache(tmp_path / "c").key(config)
    assert FrameCache(tmp_path / "c").key(config) == before
    shading = copy / "shading.py"
    shading.write_text(shading.read_text() + "\n# edited\n")
    assert FrameCache(tmp_path / "c").key(config) != before


def test_frame_cache_stops_growing_with_one_message(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from tsmap.app.datasets.synthetic import make_synthetic
    from tsmap.app.train import FrameCache

    messages = []
    seq = make_synthetic(scene="street", frames=3, height=96, width=160, seed=4)
    capped = FrameCache(tmp_path / "cap", max_gb=3e-4, notify=messages.append)  # 300 kB
    cached = capped.wrap(seq)
    for i in range(3):
        cached[i]
    assert len(messages) == 1 and "cap of 0.0003 GB" in messages[0]
    assert len(_cache_frames(tmp_path / "cap")) == 1  # one frame (~190 kB) fitted
    # A disk that is nearly full: nothing is stored, one message names the free space.
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 10**12, 10**9))
    messages.clear()
    short = FrameCache(tmp_path / "short", max_gb=10.0, notify=messages.append)
    sc = short.wrap(seq)
    sc[0], sc[1]
    assert len(messages) == 1 and "1.0 GB free" in messages[0]
    assert _cache_frames(tmp_path / "short") == []


def test_training_reuses_cached_frames(tmp_path):
    import dataclasses

    cfg = dataclasses.replace(tiny_config(2), val_synthetic=0, ckpt_every=0, synthetic_scenes=1,
                              cache_dir=str(tmp_path / "cache"))
    train(cfg, tmp_path / "a")
    stored = _cache_frames(tmp_path / "cache")
    assert stored  # one scene's frames, rendered once
    train(dataclasses.replace(cfg, seed=1), tmp_path / "b")
    assert _cache_frames(tmp_path / "cache") == stored  # the same scene: nothing new
    train(dataclasses.replace(cfg, cache_dir="none"), tmp_path / "c")
    assert _cache_frames(tmp_path / "cache") == stored


def test_camera_effects_differ_per_eye_and_keep_a_window_consistent():
    from tsmap.app.train.samples import camera_effects

    base = np.full((3, 64, 96, 3), 128, np.uint8)
    base[:, :, 40:56] = 200  # an edge, so blur has something to soften
    left, right = camera_effects(base, base.copy(), np.random.default_rng(5))
    assert left.shape == base.shape and left.dtype == np.uint8
    # The eyes get their own gains / vignetting, so they no longer match.
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 0.5
    # Optics and exposure hold over the window: frames differ only by their noise.
    frame_diff = np.abs(left[0].astype(int) - left[1].astype(int)).mean()
    eye_diff = np.abs(left.astype(int) - base.astype(int)).mean()
    assert frame_diff < eye_diff
    # Same generator state, same result (training stays reproducible for a seed).
    again = camera_effects(base, base.copy(), np.random.default_rng(5))
    assert np.array_equal(again[0], left) and np.array_equal(again[1], right)


def test_warmup_ramps_the_learning_rate_then_hands_over_to_the_schedule(tmp_path):
    import dataclasses

    cfg = dataclasses.replace(tiny_config(4), warmup_steps=3, lr=1e-3, decay_at=(0.75,),
                              single_fraction=1.0, cache_dir="none")
    train(cfg, tmp_path / "w")
    lrs = [float(r["lr"]) for r in csv.DictReader((tmp_path / "w" / "train_log.csv").open())]
    # Steps 1-3 ramp to the full rate; the decay at 75 % of 4 steps applies from step 4.
    assert lrs == pytest.approx([1e-3 / 3, 2e-3 / 3, 1e-3, 1e-4])
