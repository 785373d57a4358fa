"""The bundled weights' accuracy, asserted on data they were never trained on.

The weights are loaded the way ``tsmap run --depth temporalstereo`` loads them
(app/estimators.py: the bundled file, ``--precision auto``, the network at 384 x 1248) and
scored with depth/metrics.py over every ground-truth pixel: a held-out synthetic street in
temporal mode with its exact poses, and the KITTI 2015 pair in ../shared/data (single pair).
Each bound is the value measured with the repository's CPU (2-core AVX2 EPYC, fp32) plus the
margin written beside it, which covers other CPUs' summation orders and bf16 where
``--precision auto`` picks it (bf16 moves these weights' disparities by 0.01 px on average,
tests/depth/test_precision.py).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
KITTI2015 = ROOT / ".." / "shared" / "data" / "kitti2015_sample"
HELD_OUT_SEED = 90_000_002
"""tsmap train draws its scenes from seeds below 1e6 + 1e4 x sources and keeps 90,000,000 + k
for validation; the bundled weights' run validated on k = 0 and 1 (docs/training.md), so this
street was never seen in training nor used to pick anything."""
FRAMES = 4


def _estimator(mode: str):
    from tsmap.app.config import AppConfig
    from tsmap.app.estimators import make_estimator

    depth = AppConfig().depth
    # The left-right pass only adds a confidence term: the disparities are the same without it.
    network = dataclasses.replace(depth.network, mode=mode, lr_check=False)
    return make_estimator(dataclasses.replace(depth, method="temporalstereo", network=network),
                          device="cpu")


def held_out_street_metrics() -> dict:
    """Pooled metrics of the bundled weights over the held-out street, temporal mode."""
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic
    from tsmap.core.geometry import relative_pose
    from tsmap.depth.metrics import aggregate, disparity_metrics

    seq = make_synthetic(SyntheticConfig(scene="street", frames=FRAMES, height=375, width=1242,
                                         seed=HELD_OUT_SEED))
    est = _estimator("temporal")
    per, prev = [], None
    for i in range(len(seq)):
        f = seq[i]
        d = est(f, None if prev is None else relative_pose(f.gt_world_from_cam, prev))
        prev = f.gt_world_from_cam
        per.append(disparity_metrics(d.disparity, f.gt_disparity, occlusion=f.gt_occlusion))
    return aggregate(per)


def kitti2015_metrics() -> dict:
    """Metrics of the bundled weights on the KITTI 2015 pair (single pair, LiDAR-based
    ground truth of every labelled pixel)."""
    from tsmap.depth.metrics import disparity_metrics

    # bench/depth_eval.py holds the one reader of this folder's layout.
    spec = importlib.util.spec_from_file_location("depth_eval", ROOT / "bench" / "depth_eval.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    frame = mod.Kitti2015Pair(KITTI2015)[0]
    d = _estimator("single")(frame)
    return disparity_metrics(d.disparity, frame.gt_disparity)


MARGIN_EPE = 0.05
"""px added to a measured EPE for its bound (bf16 against fp32 moved these EPEs by <= 0.01)."""
MARGIN_D1 = 0.5
"""Percentage points added to a measured D1 for its bound (bf16: <= 0.1)."""


def test_bundled_weights_on_a_held_out_street():
    m = held_out_street_metrics()
    assert m["all"]["density"] == 100.0  # every pixel has an answer, every one is scored
    # Each bound: the measured figure + the margin (NOC: the pixels the right view also sees).
    assert m["all"]["epe"] < 0.780 + MARGIN_EPE, m["all"]
    assert m["all"]["d1"] < 4.05 + MARGIN_D1, m["all"]
    assert m["noc"]["epe"] < 0.675 + MARGIN_EPE, m["noc"]
    assert m["noc"]["d1"] < 2.79 + MARGIN_D1, m["noc"]


@pytest.mark.skipif(not (KITTI2015 / "gt_disparity.png").is_file(),
                    reason=f"KITTI 2015 sample not found at {KITTI2015} (../shared/data absent)")
def test_bundled_weights_on_the_kitti2015_pair():
    m = kitti2015_metrics()["all"]
    assert m["n"] > 50_000
    # Real data: far from the synthetic figures (docs/training.md, Against SGBM).
    assert m["epe"] < 2.68 + MARGIN_EPE, m
    assert m["d1"] < 20.65 + MARGIN_D1, m
