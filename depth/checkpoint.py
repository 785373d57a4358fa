"""Reading and writing TemporalStereo weights: our format and the authors' Lightning .ckpt.

Our format: ``torch.save`` of ``{"format": "tsmap-temporalstereo", "version": 1,
"config": TemporalStereoConfig.to_dict(), "state_dict": {...}}`` (floating tensors fp32, or
fp16 with ``half=True``; loading always returns an fp32 model).

The authors' released checkpoints are PyTorch Lightning files whose ``state_dict`` holds
1,334 tensors named ``backbone.*`` and ``aggregation.*`` (see depth/model.py for what each
group is). Key map from a released name to ours, applied in order:

1. a leading ``model.`` or ``module.`` (DataParallel / wrapper prefixes) is removed;
2. every remaining ``backbone.*`` and ``aggregation.*`` name is kept as is: our module tree
   reproduces the released one, including the trunk regrouping ``backbone.block3.0.<i>`` =
   timm ``blocks.3.<i>``, ``backbone.block3.1.<i>`` = timm ``blocks.4.<i>``,
   ``backbone.block{0,1,2,4}.0.<i>`` = timm ``blocks.{0,1,2,5}.<i>``;
3. ``aggregation.fine.phi`` maps to the (unused) buffer of the same name;
4. names outside ``backbone.``/``aggregation.`` (e.g. loss modules) are ignored.

Loading is strict: a missing name, a left-over name or a shape that differs raises
WeightsError naming the tensor. Released checkpoints use the full architecture with the
residual temporal shift fraction p = 0.5.
"""

from __future__ import annotations

import os
import pickle
import types
from pathlib import Path
from typing import Any

from tsmap.core.errors import ConfigError, WeightsError
from tsmap.core.io import atomic_write

from .types import TemporalStereoConfig

FORMAT = "tsmap-temporalstereo"
VERSION = 1
_PREFIXES = ("model.", "module.")
_GROUPS = ("backbone.", "aggregation.")


class _Stub(dict):
    """Stands in for classes a Lightning checkpoint pickles but we do not have (configs):
    it accepts constructor arguments, item assignment (dict-like configs) and state."""

    def __init__(self, *args, **kwargs):
        super().__init__()
        self.args = args

    def __setstate__(self, state):
        self.state = state


class _LenientUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (_Stub,), {"__module__": "tsmap.depth.checkpoint._stubs"})


_lenient = types.SimpleNamespace(Unpickler=_LenientUnpickler, load=pickle.load,
                                 __name__="tsmap_lenient_pickle")


def _read(path: Path) -> Any:
    import torch

    if not path.is_file():
        raise WeightsError(f"weights file {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - fall back to the lenient reader below
        pass
    try:
        # Lightning files pickle their hyper-parameters (e.g. a yacs CfgNode); unknown classes
        # become stubs so the tensors can still be read.
        return torch.load(path, map_location="cpu", weights_only=False,
                          pickle_module=_lenient)
    except Exception as err:  # noqa: BLE001
        raise WeightsError(f"{path} is not a readable PyTorch checkpoint ({err})") from err


def map_official_keys(state_dict: dict[str, Any]) -> dict[str, Any]:
    """Apply the key map of the module docstring to a released ``state_dict``."""
    out: dict[str, Any] = {}
    for key, value in state_dict.items():
        k = key
        for p in _PREFIXES:
            if k.startswith(p):
                k = k[len(p):]
        if k.startswith(_GROUPS):
            out[k] = value
    return out


def _load_strict(model, state: dict[str, Any], path: Path) -> None:
    import torch

    own = model.state_dict()
    missing = [k for k in own if k not in state]
    if missing:
        raise WeightsError(f"{path}: tensor {missing[0]!r} is missing ({len(missing)} missing "
                           "in all); expected a TemporalStereo checkpoint of this architecture")
    extra = [k for k in state if k not in own]
    if extra:
        raise WeightsError(f"{path}: unexpected tensor {extra[0]!r} ({len(extra)} left over); "
                           "expected a TemporalStereo checkpoint of this architecture")
    fixed = {}
    for k, ref in own.items():
        v = state[k]
        if not isinstance(v, torch.Tensor):
            raise WeightsError(f"{path}: entry {k!r} is not a tensor")
        if tuple(v.shape) != tuple(ref.shape):
            raise WeightsError(f"{path}: tensor {k!r} has shape {tuple(v.shape)}; expected "
                               f"{tuple(ref.shape)}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            # e.g. a BatchNorm variance saved in fp16 past its range: the network would run
            # and quietly give wrong disparities.
            raise WeightsError(f"{path}: tensor {k!r} holds non-finite values (inf/nan); "
                               "expected finite weights (re-save it in float32)")
        fixed[k] = v.to(ref.dtype)
    model.load_state_dict(fixed, strict=True)


def checkpoint_config(path: str | os.PathLike) -> TemporalStereoConfig:
    """The architecture a checkpoint file holds (full for the authors' files)."""
    obj = _read(Path(path))
    return _classify(obj, Path(path))[0]


def _classify(obj: Any, path: Path) -> tuple[TemporalStereoConfig, dict[str, Any], str]:
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        if obj.get("version") != VERSION:
            raise WeightsError(f"{path}: checkpoint version {obj.get('version')}; expected "
                               f"{VERSION}")
        try:
            cfg = TemporalStereoConfig.from_dict(obj["config"])
        except (ConfigError, KeyError, TypeError) as err:
            raise WeightsError(f"{path}: invalid config in checkpoint ({err})") from err
        return cfg, obj["state_dict"], "tsmap"
    sd = obj.get("state_dict") if isinstance(obj, dict) else None
    if isinstance(sd, dict) and any(str(k).startswith(_GROUPS) or
                                    str(k).startswith(tuple(p + g for p in _PREFIXES
                                                            for g in _GROUPS)) for k in sd):
        return TemporalStereoConfig.full(), map_official_keys(sd), "official"
    raise WeightsError(f"{path} is not a TemporalStereo checkpoint (expected a tsmap "
                       "checkpoint or the authors' Lightning .ckpt with backbone./aggregation. "
                       "tensors)")


def load_checkpoint(path: str | os.PathLike, device=None,
                    expected_config: TemporalStereoConfig | None = None):
    """Build a TemporalStereo from our checkpoint or the authors' Lightning ``.ckpt``.

    ``expected_config``: when given, a checkpoint of another architecture raises
    WeightsError naming the fields that differ. Returns the model in eval mode on ``device``.
    """
    from .model import TemporalStereo

    path = Path(path)
    cfg, state, kind = _classify(_read(path), path)
    if expected_config is not None:
        diff = cfg.differences(expected_config)
        if kind == "official":
            # The released files carry no config: only the shapes can disagree (checked below).
            diff = [d for d in diff if d not in _BEHAVIOUR_FIELDS]
            cfg = expected_config
        if diff:
            raise WeightsError(f"{path}: checkpoint config differs from the expected one in "
                               f"{diff}")
    model = TemporalStereo(cfg)
    _load_strict(model, state, path)
    model.eval()
    if device is not None:
        model.to(device)
    return model


# Fields that change behaviour but no tensor shape (an official file is compatible with any).
_BEHAVIOUR_FIELDS = {"candidate_sampling", "sampling_sigma", "search_radius", "offsets",
                     "temporal_shift", "shift_fraction", "local_map", "local_map_size",
                     "past_costs", "keyframe_translation_m", "keyframe_rotation_deg",
                     "topk", "offset_delta", "max_disp"}


def save_checkpoint(model, path: str | os.PathLike, half: bool = False) -> Path:
    """Write ``model`` in our format (atomically: temp file + rename). Returns the path."""
    import torch

    from .precision import PREPARED_ATTR

    path = Path(path)
    if getattr(model, PREPARED_ATTR, None):
        raise WeightsError(f"{path}: this model was prepared for inference (BatchNorm folded, "
                           "weights cast); save the model as loaded or trained instead")
    sd = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu().contiguous()  # channels-last training weights: plain files
        if v.is_floating_point():
            # BatchNorm statistics, and anything else fp16 cannot hold, stay float32: a running
            # variance past fp16's 65504 became inf and silently broke the network (its KITTI
            # error, docs/training.md).
            h = v.half() if half and not k.endswith(("running_mean", "running_var")) else None
            v = h if h is not None and bool(torch.isfinite(h).all()) else v.float()
        sd[k] = v
    obj = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(),
           "state_dict": sd}
    atomic_write(path, lambda fh: torch.save(obj, fh))
    return path
