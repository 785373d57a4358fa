"""Shared fixtures of the depth tests: small configs, procedurally textured stereo pairs."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def _few_threads():
    # The tests run on small inputs on a shared machine: keep torch from oversubscribing.
    old = torch.get_num_threads()
    torch.set_num_threads(min(old, 2))
    yield
    torch.set_num_threads(old)


def textured_pair(h: int, w: int, disparities=(6.0, 14.0), seed: int = 0):
    """(left, right, gt) B=1: a multi-scale random texture; the right view is the left one
    shifted by a piecewise-constant disparity (a near box on a far plane), sampled at
    x + d so that left(x) = right(x - d) exactly on the grid (integer disparities)."""
    g = torch.Generator().manual_seed(seed)
    wide = w + int(max(disparities)) + 8
    tex = torch.zeros(1, 3, h, wide)
    for s in (2, 4, 8, 16):
        n = torch.rand(1, 3, h // s + 1, wide // s + 1, generator=g)
        tex += torch.nn.functional.interpolate(n, size=(h, wide), mode="bilinear",
                                               align_corners=False) / 4
    far, near = disparities
    gt = torch.full((1, 1, h, w), far)
    gt[..., h // 4: 3 * h // 4, w // 3: 2 * w // 3] = near
    # Right image pixel x shows the scene point at left pixel x + d(x + d); build the right
    # image from two layers so occlusion is handled: far plane, then the near box on top.
    right = torch.zeros(1, 3, h, w)
    xs = torch.arange(w)
    right[..., :] = tex[..., xs + int(far)]
    box_l = tex[..., h // 4: 3 * h // 4, :]
    x0, x1 = w // 3 - int(near), 2 * w // 3 - int(near)
    src = torch.arange(max(x0, 0), x1) + int(near)
    right[..., h // 4: 3 * h // 4, max(x0, 0):x1] = box_l[..., src]
    left = tex[..., :w].clone()
    return left.clamp(0, 1), right.clamp(0, 1), gt


@pytest.fixture
def make_pair():
    """The :func:`textured_pair` factory."""
    return textured_pair
