"""Checkpoints: the authors' Lightning layout (every released name and shape) and ours."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from tsmap.core.errors import WeightsError
from tsmap.depth.checkpoint import load_checkpoint, map_official_keys, save_checkpoint
from tsmap.depth.model import TemporalStereo
from tsmap.depth.types import TemporalStereoConfig

KEYS_FILE = (Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" /
             "official_state_dict_keys.txt")


def official_names_and_shapes() -> dict[str, tuple[int, ...]]:
    if not KEYS_FILE.is_file():
        pytest.skip(f"{KEYS_FILE} (the released checkpoint's key list) is absent")
    out = {}
    for line in KEYS_FILE.read_text().splitlines():
        if line.strip():
            name, shape = line.split(" ", 1)
            out[name] = tuple(ast.literal_eval(shape.strip()))
    return out


def fake_official_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for name, shape in official_names_and_shapes().items():
        if name.endswith("num_batches_tracked"):
            sd[name] = torch.tensor(1000, dtype=torch.long)
        elif name.endswith("running_var"):
            sd[name] = torch.rand(shape, generator=g) + 0.5
        else:
            sd[name] = torch.randn(shape, generator=g) * 0.05
    return sd


@pytest.fixture(scope="module")
def official_ckpt(tmp_path_factory):
    sd = fake_official_state()
    path = tmp_path_factory.mktemp("ckpt") / "TemporalStereo-kitti.ckpt"
    torch.save({"epoch": 7, "global_step": 1234, "pytorch-lightning_version": "1.5.10",
                "state_dict": sd, "hyper_parameters": {"MAX_DISP": 192}}, path)
    return path, sd


def test_key_list_has_1334_tensors():
    assert len(official_names_and_shapes()) == 1334


def test_official_checkpoint_loads_strictly_and_runs(official_ckpt):
    path, sd = official_ckpt
    model = load_checkpoint(path)
    own = model.state_dict()
    assert set(own) == set(sd)  # every released tensor maps, none left over
    for k, v in sd.items():
        assert torch.equal(own[k].to(v.dtype), v), k
    assert not model.training
    with torch.no_grad():
        x = torch.rand(1, 3, 96, 128)
        out = model(x, x.roll(-3, dims=-1))
    assert out.disparity.shape == (1, 1, 96, 128)
    assert torch.isfinite(out.disparity).all()


def test_prefixed_official_keys_map():
    sd = {"model.backbone.conv_stem.weight": 1, "module.aggregation.fine.phi": 2,
          "smooth_l1_loss.weight": 3}
    assert map_official_keys(sd) == {"backbone.conv_stem.weight": 1,
                                     "aggregation.fine.phi": 2}


def test_official_wrong_shape_raises(tmp_path):
    sd = fake_official_state()
    key = "aggregation.coarse.init3d.0.conv.0.weight"
    sd[key] = torch.zeros(32, 350, 1, 3, 3)
    path = tmp_path / "bad.ckpt"
    torch.save({"state_dict": sd}, path)
    with pytest.raises(WeightsError, match=key.replace(".", r"\.")):
        load_checkpoint(path)


def test_official_missing_key_raises(tmp_path):
    sd = fake_official_state()
    key = "backbone.block3.1.4.se.conv_expand.bias"
    del sd[key]
    path = tmp_path / "missing.ckpt"
    torch.save({"state_dict": sd}, path)
    with pytest.raises(WeightsError, match=key.replace(".", r"\.")):
        load_checkpoint(path)


def test_official_extra_key_raises(tmp_path):
    sd = fake_official_state()
    sd["aggregation.fine.extra_tensor"] = torch.zeros(3)
    path = tmp_path / "extra.ckpt"
    torch.save({"state_dict": sd}, path)
    with pytest.raises(WeightsError, match="extra_tensor"):
        load_checkpoint(path)


def test_lightning_file_with_unknown_pickled_classes(tmp_path):
    # Lightning pickles its hyper-parameters object; a class we cannot import must not stop
    # the tensors from loading.
    import pickle
    import types

    mod = types.ModuleType("authors_config_module")

    class CfgNode(dict):
        pass

    CfgNode.__module__ = "authors_config_module"
    CfgNode.__qualname__ = "CfgNode"
    mod.CfgNode = CfgNode
    import sys

    sys.modules["authors_config_module"] = mod
    try:
        path = tmp_path / "lightning.ckpt"
        torch.save({"state_dict": fake_official_state(), "hyper_parameters": CfgNode(a=1)},
                   path, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    finally:
        del sys.modules["authors_config_module"]
    model = load_checkpoint(path)
    assert isinstance(model, TemporalStereo)


def test_our_format_round_trip(tmp_path):
    torch.manual_seed(0)
    model = TemporalStereo(TemporalStereoConfig.tiny())
    p32 = save_checkpoint(model, tmp_path / "w32.pt")
    p16 = save_checkpoint(model, tmp_path / "w16.pt", half=True)
    a = load_checkpoint(p32)
    b = load_checkpoint(p16, expected_config=TemporalStereoConfig.tiny())
    assert a.cfg == model.cfg
    for k, v in model.state_dict().items():
        assert torch.equal(a.state_dict()[k], v), k
        if v.is_floating_point():
            assert b.state_dict()[k].dtype == torch.float32
            assert torch.allclose(b.state_dict()[k], v, rtol=1e-3, atol=1e-4), k
    assert p16.stat().st_size < 0.6 * p32.stat().st_size


def test_half_checkpoint_keeps_what_fp16_cannot_hold(tmp_path):
    # A trained BatchNorm variance can pass fp16's 65504 (the bundled weights had two that
    # did); stored in fp16 it became inf and the network ran on, quietly wrong.
    torch.manual_seed(0)
    model = TemporalStereo(TemporalStereoConfig.tiny())
    sd = model.state_dict()
    var_key = next(k for k in sd if k.endswith("running_var"))
    weight_key = next(k for k in sd if k.endswith(".weight") and sd[k].dim() == 4)
    with torch.no_grad():
        sd[var_key].fill_(2.5e5)
        sd[weight_key].view(-1)[0] = 1e5
    path = save_checkpoint(model, tmp_path / "w16.pt", half=True)
    stored = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    assert stored[var_key].dtype == torch.float32  # statistics always
    assert stored[weight_key].dtype == torch.float32  # out of fp16's range
    back = load_checkpoint(path).state_dict()
    assert torch.equal(back[var_key], sd[var_key]) and torch.equal(back[weight_key],
                                                                    sd[weight_key])
    # A file that already holds inf is refused with its name and the tensor's.
    stored[var_key] = torch.full_like(stored[var_key], float("inf"))
    bad = tmp_path / "broken.pt"
    torch.save({**torch.load(path, map_location="cpu", weights_only=False),
                "state_dict": stored}, bad)
    with pytest.raises(WeightsError, match=f"broken.pt.*{var_key}.*non-finite"):
        load_checkpoint(bad)


def test_config_mismatch_names_fields(tmp_path):
    model = TemporalStereo(TemporalStereoConfig.tiny())
    path = save_checkpoint(model, tmp_path / "tiny.pt")
    with pytest.raises(WeightsError, match="fpn_channels"):
        load_checkpoint(path, expected_config=TemporalStereoConfig.small())


def test_not_a_checkpoint_names_file(tmp_path):
    junk = tmp_path / "notes.pt"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(WeightsError, match="notes.pt"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(WeightsError, match="other.pt"):
        load_checkpoint(other)
    with pytest.raises(WeightsError, match="absent.pt"):
        load_checkpoint(tmp_path / "absent.pt")


def test_official_checkpoint_same_answer_after_folding(official_ckpt, make_pair):
    """The inference form (BatchNorm folded, channels-last weights) of a released-format
    checkpoint gives the loaded model's disparity, single-pair and temporal.

    Run in float64: random weights make an ill-conditioned network (cost-head scores near
    1e4 whose top-k choice moves with any reordering of fp32 sums, channels-last alone
    shifts its fp32 output by tenths of a pixel), so fp32 cannot tell a folding error from
    rounding there. float64 checks the folding itself; the fp32 agreement of folded and
    unfolded trained weights is measured by bench/network.py --agreement, and on random but
    well-conditioned networks by tests/depth/test_precision.py.
    """
    from tsmap.depth.precision import prepare_for_inference

    def as_float64(model):
        # The coarse stage builds its candidates (and so its past-cost embedding's input)
        # in float32 whatever the features' dtype: that one layer stays float32.
        model.double()
        model.aggregation.coarse.past_conv.float()
        return model

    path, _ = official_ckpt
    ref = as_float64(load_checkpoint(path))
    fast = prepare_for_inference(as_float64(load_checkpoint(path)), "fp32")
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
                   for m in fast.modules())
    left, right, _ = make_pair(96, 128)
    left, right = left.double(), right.double()
    K = torch.tensor([[90.0, 0, 64], [0, 90, 48], [0, 0, 1]])
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = -0.4
    with torch.inference_mode():
        a, b = ref(left, right), fast(left, right)
        a2 = ref(left, right, a.state, T, K, 0.54).disparity
        b2 = fast(left, right, b.state, T, K, 0.54).disparity
    assert float((a.disparity - b.disparity).abs().max()) <= 1e-3
    assert float((a2 - b2).abs().max()) <= 1e-3
