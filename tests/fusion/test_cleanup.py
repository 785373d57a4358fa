"""The clean-up's component labelling piece by piece against the whole mesh's."""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.fusion.cleanup import PieceComponents, small_components


def _strip_pieces(rng, pieces: int, per_piece: int):
    """Pieces like a rolled-out route's: each adds ``per_piece`` vertices and triangles over
    them and the previous piece's last vertices (its seam), plus a few lone floaters."""
    out, start = [], 0
    for j in range(pieces):
        lo = max(0, start - 30) if j else 0
        ids = np.arange(lo, start + per_piece)
        tris = []
        for _ in range(3 * per_piece):
            a = rng.integers(0, len(ids) - 2)
            tris.append(ids[[a, a + 1, a + 2]])
        # Every new vertex on a triangle, as in a rolled-out piece.
        new = np.arange(start, start + per_piece)
        tris += [[v, v, v] for v in new]
        # A cut: vertices on no earlier or later triangle split the strip into components.
        t = np.array(tris)
        if j % 3 == 1:
            cut = start + per_piece // 2
            t = t[~((t.min(1) < cut) & (t.max(1) >= cut))]
            t = np.concatenate([t, [[cut - 1, cut - 1, cut - 1], [cut, cut, cut]]])
        out.append((rng.permutation(t), per_piece))
        start += per_piece
    return out, start


def test_piece_labels_give_the_whole_meshs_components():
    rng = np.random.default_rng(4)
    pieces, n_vertices = _strip_pieces(rng, pieces=40, per_piece=120)
    lows = [int(t.min()) for t, _ in pieces]
    low = np.minimum.accumulate(np.array(lows[::-1]))[::-1]
    comps = PieceComponents(low)
    labels = [comps.add(t, n) for t, n in pieces]
    tris = np.concatenate([t for t, _ in pieces])
    for min_tri in (2, 60, 400, 5000):
        keep_label, removed = comps.resolve(min_tri)
        keep_tri, _, expected = small_components(tris, n_vertices, min_tri)
        np.testing.assert_array_equal(np.concatenate([keep_label[lab] for lab in labels]),
                                      keep_tri)
        assert removed == expected
    assert 0 < small_components(tris, n_vertices, 400)[2] < small_components(
        tris, n_vertices, 5000)[2]  # the thresholds split the components differently
    # Only the seam and one piece are held, however many pieces arrive.
    assert comps.widest <= 120 + 30


def test_a_piece_naming_a_vertex_outside_its_window_is_refused():
    comps = PieceComponents(np.array([0, 5]))
    comps.add(np.array([[0, 1, 2], [2, 3, 4]]), 5)
    with pytest.raises(ValueError, match="window"):
        comps.add(np.array([[1, 5, 6]]), 2)
