"""Depth estimator selection for the pipeline (``--depth``, ``--weights``, ``--mode``).

Every estimator keeps the protocol of tsmap.depth.base.DepthEstimator: it is called as
``estimator(frame, cur_from_prev) -> DepthFrame | None`` (None: no depth for this frame, e.g.
ground truth missing there) and has ``reset()`` and ``reanchor()``.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from tsmap.core import ConfigError, DepthFrame, StereoFrame, WeightsError
from tsmap.core.geometry import disparity_to_depth
from tsmap.depth.base import DepthEstimatorBase

log = logging.getLogger("tsmap.app")

#: Weights shipped in the package: what ``--depth temporalstereo`` runs without --weights.
BUNDLED_WEIGHTS = Path(__file__).resolve().parents[1] / "depth" / "weights" / "default.pt"


class GroundTruthDepth(DepthEstimatorBase):
    """The source's own ground-truth disparity (``--depth gt``), to evaluate pose and fusion
    alone. Frames without ground truth yield None (nothing is fused for them)."""

    name = "gt"

    def __call__(self, frame: StereoFrame, cur_from_prev: np.ndarray | None = None):
        if frame.gt_disparity is None:
            return None
        disp = np.asarray(frame.gt_disparity, dtype=np.float32)
        valid = disp > 0
        return DepthFrame(disparity=disp,
                          depth_m=disparity_to_depth(disp, frame.calib.fx, frame.calib.baseline_m),
                          valid=valid)



def resolve_method(method: str, weights: str | None) -> str:
    """'auto' becomes temporalstereo when --weights are given, else sgbm.

    The bundled weights do not count: they do not beat SGBM on real data yet (docs/training.md),
    so they run only when asked for with ``--depth temporalstereo``.
    """
    if method != "auto":
        return method
    return "temporalstereo" if weights else "sgbm"


def make_estimator(depth_cfg, device: str = "auto", sequence=None):
    """Build the estimator named by ``depth_cfg.method`` (see AppConfig.depth)."""
    method = resolve_method(depth_cfg.method, depth_cfg.weights)
    if method == "sgbm":
        from tsmap.depth.sgbm import SgbmEstimator

        return SgbmEstimator(depth_cfg.sgbm)
    if method == "gt":
        return GroundTruthDepth()
    if method == "temporalstereo":
        from tsmap.depth.estimator import TemporalStereoEstimator

        weights = depth_cfg.weights or (str(BUNDLED_WEIGHTS) if BUNDLED_WEIGHTS.is_file()
                                        else None)
        if weights is None:
            raise WeightsError(
                "--depth temporalstereo needs trained weights: pass --weights PATH (a tsmap "
                f"checkpoint or the authors' .ckpt); the bundled {BUNDLED_WEIGHTS} is missing"
            )
        net_cfg = dataclasses.replace(depth_cfg.network, weights=weights, device=device)
        if depth_cfg.adapt.enabled:
            return _adapting_estimator(net_cfg, depth_cfg)
        return TemporalStereoEstimator(net_cfg)
    raise ConfigError(f"--depth {method!r} is not valid; expected temporalstereo, sgbm, gt or auto")


def _adapting_estimator(net_cfg, depth_cfg):
    """TemporalStereo with an OnlineAdapter: the weights as loaded (fp32 master, BatchNorm
    kept) are what it trains and saves; the estimator runs their prepared copy."""
    from tsmap.core.device import torch_device
    from tsmap.depth.adapt import OnlineAdapter
    from tsmap.depth.checkpoint import load_checkpoint
    from tsmap.depth.estimator import TemporalStereoEstimator
    from tsmap.depth.precision import resolve_precision
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.depth.types import TemporalStereoConfig

    device = torch_device(net_cfg.device, "depth.network.device")
    precision = resolve_precision(net_cfg.precision, device)
    expected = TemporalStereoConfig.named(net_cfg.config) if net_cfg.config else None
    model = load_checkpoint(net_cfg.weights, expected_config=expected)
    # The labels are chosen by the spread confidence their threshold was set for: with the
    # texture term too, the road's labels fall under it and adaptation does worse
    # (docs/experiments/online-adaptation.md).
    sgbm = (SgbmEstimator(dataclasses.replace(depth_cfg.sgbm, confidence_texture_grey=None))
            if depth_cfg.adapt.proxy > 0 else None)
    adapter = OnlineAdapter(model, depth_cfg.adapt, device, precision, sgbm=sgbm)
    est = TemporalStereoEstimator(dataclasses.replace(net_cfg, device=device.type,
                                                      precision=precision),
                                  model=adapter.inference_model)
    est.adapter = adapter
    return est
