"""Validation: the network scored on held-out sequences in single-pair and temporal mode."""

from __future__ import annotations

from tsmap.core.geometry import relative_pose

from .cache import FrameCache
from .config import TrainConfig
from .sources import held_out_synthetic


def validation_sets(cfg: TrainConfig, cache: FrameCache) -> list[tuple[str, object]]:
    """(name, sequence) pairs: the held-out synthetic streets (through the frame cache) and
    the ``val_kitti`` drive when given."""
    sets = [("synthetic", cache.wrap(seq)) for seq in held_out_synthetic(
        cfg.val_synthetic, cfg.val_frames, cfg.synthetic_size)]
    if cfg.val_kitti:
        from ..datasets.detect import open_sequence

        sets.append(("kitti", open_sequence(cfg.val_kitti)))
    return sets


def evaluate(model, val_sets: list[tuple[str, object]], device, precision: str) -> dict:
    """EPE, D1 and bad-3 per set name, mode and region, keyed ``{set}_{mode}_{region}_{metric}``.

    Sequences of one name are pooled. The frames are scored at their own size (rounded up to
    a multiple of 32), disparity only (no left-right pass). ``model`` is left in eval mode.
    """
    from tsmap.depth.estimator import EstimatorConfig, TemporalStereoEstimator
    from tsmap.depth.metrics import aggregate, disparity_metrics

    results: dict = {}
    model.eval()
    for mode in ("single", "temporal"):
        est = TemporalStereoEstimator(EstimatorConfig(mode=mode, device=device.type,
                                                      network_size=None, precision=precision,
                                                      lr_check=False),
                                      model=model)
        per_set: dict[str, list] = {}
        for name, seq in val_sets:
            est.reset()
            per = per_set.setdefault(name, [])
            poses = seq.gt_poses()
            for i in range(len(seq)):
                f = seq[i]
                rel = None if i == 0 or poses is None else relative_pose(poses[i], poses[i - 1])
                d = est(f, rel)
                if f.gt_disparity is not None:
                    per.append(disparity_metrics(d.disparity, f.gt_disparity,
                                                 pred_valid=d.valid, occlusion=f.gt_occlusion))
        for name, per in per_set.items():
            if per:
                for region, vals in aggregate(per).items():
                    for metric in ("epe", "d1", "bad3"):
                        results[f"{name}_{mode}_{region}_{metric}"] = vals[metric]
    return results
