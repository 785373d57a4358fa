"""Every online pose source on the held-out synthetic streets and a handheld room, SGBM depth.

The sequences are the trainer's validation streets (tsmap.app.train.held_out_synthetic: seeds
no training or tuning run used) at full KITTI resolution, 40 frames, and a 40-frame room.
Each bound is the measured drift (endpoint error, % of the path) with a margin; ``vo+kiss``
is held to VO's own drift on the same sequence. bench/kiss_kitti.py --synthetic 3 measures
the same figures with timings, and ``--draws`` their spread when a few pixels of each image
move by one grey level: the bounds hold every draw, so they are not set at one lucky figure.

kiss's bounds hold its drift whether or not its estimate of the pair's disparity offset is
applied: on these exactly rectified streets the estimate settles near the threshold of being
applied (``pose.kiss.disparity_offset_min_px``).

In the room (fx b = 38 px m, disparities of ~10 px at 4 m) SGBM's 0.3 px of noise is 3 % of
the depth and ICP on it does not hold a pose, so kiss has no drift bound there: the test
asserts that it fails by far (the docs tell users to take vo or vo+kiss in such scenes), and
that vo+kiss, which weighs ICP against VO, stays at VO's drift.
"""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.pose import endpoint_drift

pytest.importorskip("kiss_icp")
pytest.importorskip("cv2")

SOURCES = ("vo", "kiss", "vo+kiss")
SEQUENCES = ("street 90000000", "street 90000001", "street 90000002", "room 90000000")

# Largest drift (%) accepted per sequence and source: measured x 1.5 + 0.1 (vo), + 0.5
# (kiss, whose drift moves by ~0.1 point with the last bits of SGBM's output).
BOUNDS = {
    "street 90000000": {"vo": 0.32, "kiss": 1.43},
    "street 90000001": {"vo": 0.74, "kiss": 1.33},
    "street 90000002": {"vo": 0.29, "kiss": 1.69},
    "room 90000000": {"vo": 1.86},
}
# kiss's drift over vo's at least, where KISS-ICP does not hold the pose: measured 131x in
# room 90000000 (rooms 90000001 / 90000002: 9x / 106x; docs/experiments/kiss-icp-on-stereo.md).
KISS_FAILS = {"room 90000000": 5.0}
# vo+kiss against VO on the same sequence: at most +0.05 points is the aim, and the measured
# excess stays well inside it on every draw; the margin adds room for SGBM's last bits.
VO_KISS_MARGIN = {"street 90000000": 0.08, "street 90000001": 0.08, "street 90000002": 0.08,
                  "room 90000000": 0.1}


def _sequences():
    from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic
    from tsmap.app.train import held_out_synthetic

    streets = held_out_synthetic(3, 40, (375, 1242))
    room = make_synthetic(SyntheticConfig(scene="handheld", frames=40, seed=90_000_000))
    return dict(zip(SEQUENCES, [*streets, room], strict=True))


def measure_drifts() -> dict:
    """{sequence: {source: drift %, "path_m": ...}} with SGBM depth computed once each."""
    from tsmap.depth.sgbm import SgbmEstimator
    from tsmap.pose import make_pose_source, update_with_depth

    sgbm = SgbmEstimator()
    out = {}
    for name, seq in _sequences().items():
        frames = [seq[i] for i in range(len(seq))]
        depths = [sgbm(f) for f in frames]
        gt = np.asarray(seq.gt_poses())
        out[name] = {"path_m": endpoint_drift(gt, gt)["path_length_m"]}
        for spec in SOURCES:
            src = make_pose_source(spec)
            est = [update_with_depth(src, f, d).world_from_cam
                   for f, d in zip(frames, depths, strict=True)]
            out[name][spec] = endpoint_drift(np.stack(est), gt)["percent"]
    return out


@pytest.fixture(scope="module")
def drifts() -> dict:
    return measure_drifts()


@pytest.mark.slow
@pytest.mark.parametrize("sequence", SEQUENCES)
def test_every_pose_source_on_held_out_sequences(drifts, sequence):
    d = drifts[sequence]
    for spec, bound in BOUNDS[sequence].items():
        assert d[spec] < bound, (sequence, spec, d)
    if sequence in KISS_FAILS:
        # Should kiss ever hold such a scene, this fails: give it a bound and fix the docs.
        assert d["kiss"] > KISS_FAILS[sequence] * d["vo"], (sequence, d)
    else:
        assert "kiss" in BOUNDS[sequence]
    assert d["vo+kiss"] <= d["vo"] + VO_KISS_MARGIN[sequence], (sequence, d)
