"""A CI-sized soak: 300 frames of the synthetic street at 96x320 with the defaults (SGBM depth,
stereo VO, rolling TSDF streamed to the run folder). It must run to the end, its resident
memory must stay flat after frame 100, and the exported map must hold the whole route.
bench/soak.py is the full-size version (1,000 frames per pose source)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

FRAMES = 300
RSS_GROWTH = 0.10
"""Largest growth of resident memory after frame 100 (the issue's target)."""
RSS_BOUND_MIB = 900
"""Bound on the peak resident memory of this run (measured ~400 MiB, mostly libraries)."""


def _ply_count(path: Path, element: str) -> int:
    head = path.read_bytes()[:2000].split(b"end_header")[0].decode("ascii", "replace")
    for line in head.splitlines():
        if line.startswith(f"element {element}"):
            return int(line.split()[-1])
    raise AssertionError(f"{path}: no {element} element")


@pytest.mark.slow
def test_300_frame_soak_runs_to_the_end_in_flat_memory(tmp_path):
    cfg = tmp_path / "soak.yaml"
    cfg.write_text("source:\n  synthetic:\n"
                   f"    scene: street\n    frames: {FRAMES}\n    height: 96\n    width: 320\n"
                   "    seed: 5\n")
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "tsmap.app.cli", "run", "synthetic", "--config",
                          str(cfg), "--pose", "vo", "--depth", "sgbm", "--out", str(out)],
                         capture_output=True, text=True, timeout=1500)
    assert res.returncode == 0, res.stderr[-3000:]
    with (out / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == FRAMES
    rss = np.array([float(r["rss_mib"]) for r in rows])
    assert rss[100:].max() <= rss[99] * (1 + RSS_GROWTH), (rss[99], rss[100:].max())
    assert rss.max() < RSS_BOUND_MIB
    # The grid rolled (parts on disk) and the exported map still spans the whole route.
    assert len(list((out / "map_parts").glob("part_*.npz"))) >= 2
    poses = np.loadtxt(out / "poses_kitti.txt").reshape(-1, 3, 4)
    route = poses[:, :, 3]
    from tsmap.fusion.export import read_ply

    cloud = read_ply(out / "cloud.ply").points
    assert len(cloud) == _ply_count(out / "cloud.ply", "vertex")
    # Every stretch of the route has map within reach (the first stretch rolled out long ago).
    for centre in route[:: FRAMES // 10]:
        near = np.linalg.norm(cloud - centre, axis=1) < 15.0
        assert near.sum() > 1000, centre
    assert _ply_count(out / "mesh.ply", "face") > 10_000
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == FRAMES
    assert metrics["trajectory"]["endpoint_drift_pct"] < 5.0
