"""Fusion of the synthetic street with ground-truth depth and poses, scored against the exact
surfaces of the world (accuracy) and the surface the cameras saw (completeness)."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.fusion import TsdfConfig, TsdfMap, map_accuracy

synthetic = pytest.importorskip("tsmap.app.datasets.synthetic")


@pytest.fixture(scope="module")
def street():
    seq = synthetic.make_synthetic(synthetic.SyntheticConfig(scene="street", frames=12,
                                                             height=125, width=414))
    return seq, [seq[i] for i in range(len(seq))]


def _gt_depth(frame, calib) -> np.ndarray:
    disp = frame.gt_disparity.astype(np.float64)
    depth = np.where(disp > 0, calib.fx_baseline / np.maximum(disp, 1e-9), 0.0)
    depth[frame.gt_dynamic] = 0.0  # the static map: moving cars stay out
    return depth.astype(np.float32)


def _fuse(seq, frames, cfg: TsdfConfig) -> dict:
    tsdf = TsdfMap(cfg)
    for f in frames:
        tsdf.integrate(_gt_depth(f, seq.calib), f.left, seq.calib, f.gt_world_from_cam)
    mesh = tsdf.extract_mesh()
    samples = seq.visible_surface_samples(stride=4, max_depth=cfg.depth_max)
    return map_accuracy(mesh.vertices, seq.scene.surface_distance, samples, cfg.voxel_size,
                        mesh_triangles=mesh.triangles)


@pytest.mark.parametrize("weighting", ["uniform", "stereo"])
def test_gt_depth_and_poses_give_an_accurate_complete_map(street, weighting):
    seq, frames = street
    # Stereo weighting models 0.5 px of disparity noise at KITTI's full width (1242 px),
    # which is 0.5/3 px at this third-resolution image.
    sigma = 0.5 * seq.calib.width / 1242
    r = _fuse(seq, frames, TsdfConfig(voxel_size=0.1, weighting=weighting,
                                      sigma_disparity_px=sigma))
    assert r["num_vertices"] > 10000 and r["num_samples"] > 5000
    assert r["accuracy_mean_vox"] <= 0.5, r
    assert r["completeness"] >= 0.90, r
    assert r["accuracy_within_2vox"] >= 0.95, r


def test_dynamic_objects_would_pollute_the_static_map(street):
    """Control: fusing the moving cars too puts map surface where no static surface is."""
    seq, frames = street
    cfg = TsdfConfig(voxel_size=0.1)
    clean, dirty = TsdfMap(cfg), TsdfMap(cfg)
    for f in frames:
        d = _gt_depth(f, seq.calib)
        raw = np.where(f.gt_disparity > 0, seq.calib.fx_baseline
                       / np.maximum(f.gt_disparity, 1e-9), 0.0).astype(np.float32)
        clean.integrate(d, f.left, seq.calib, f.gt_world_from_cam)
        dirty.integrate(raw, f.left, seq.calib, f.gt_world_from_cam)
    if not any(f.gt_dynamic.any() for f in frames):
        pytest.skip("no moving object in view in this synthetic drive")
    far = [float(np.mean(seq.scene.surface_distance(m.extract_mesh().vertices) > 0.5))
           for m in (clean, dirty)]
    assert far[1] > far[0]
