"""Synthetic worlds that come back to their start (the block drive, the handheld orbit), and
the existing scenes' frames pinned to their bytes (small images, a few seconds)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from tsmap.app.datasets.synthetic import make_synthetic

# sha256 prefixes of (left, right, disparity, pose) of frames 0 and 7, taken from the renderer
# before the block and orbit scenes were added: any change to the existing scenes fails here
PINNED = {("street", 0): "9327d606d3f36f3e", ("street", 7): "0644e8718d79e5ec",
          ("handheld", 0): "100228b1b3813aef", ("handheld", 7): "15e1c3233e2d9859"}


def frame_hash(r) -> str:
    h = hashlib.sha256()
    for a in (r.left, r.right, r.disparity, r.world_from_cam.astype(np.float64)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("scene,kw", [
    ("street", dict(frames=8, height=96, width=160, seed=3)),
    ("handheld", dict(frames=8, height=96, width=128, seed=1))])
def test_existing_scenes_render_as_before(scene, kw):
    seq = make_synthetic(scene=scene, **kw)
    assert {i: frame_hash(seq.render(i)) for i in (0, 7)} == {
        i: PINNED[(scene, i)] for i in (0, 7)}
