"""tsmap.depth: TemporalStereo, its state, checkpoints and the numpy-frame estimator.

Exports are lazy (module ``__getattr__``) so ``import tsmap.depth`` does not import torch.
"""

from __future__ import annotations

from tsmap.core.lazy import lazy_exports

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
    "DepthEstimator": ".base",
    "DepthEstimatorBase": ".base",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
