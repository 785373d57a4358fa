"""tsmap.depth: TemporalStereo, its state, checkpoints and the numpy-frame estimator.

Exports are lazy (module ``__getattr__``) so ``import tsmap.depth`` does not import torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "TemporalStereo": ".model",
    "TemporalStereoConfig": ".types",
    "StereoOutput": ".types",
    "StereoState": ".types",
    "StageOutput": ".types",
    "load_checkpoint": ".checkpoint",
    "save_checkpoint": ".checkpoint",
    "TemporalStereoEstimator": ".estimator",
    "EstimatorConfig": ".estimator",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
