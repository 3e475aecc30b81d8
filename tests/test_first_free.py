"""FirstFreeRows: the kept first-free layer and its mean equal the dense kernel's, bitwise."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym.errors import InvalidParameterError
from psf_gym.first_free import FirstFreeRows
from psf_gym.interior import _first_free_mean
from psf_gym.layer_labels import LayerLabels


def _layer(free: np.ndarray) -> np.ndarray:
    """Free cells with a blocked 6-neighbour inside the grid (numpy reference)."""
    near = np.zeros_like(free)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(1, None), slice(None, -1)
        near[tuple(lo)] |= ~free[tuple(hi)]
        near[tuple(hi)] |= ~free[tuple(lo)]
    return free & near


def _listed(rows: FirstFreeRows) -> np.ndarray:
    out = np.zeros(rows.shape, dtype=bool)
    for (i, j), n in np.ndenumerate(rows.cnt):
        ks = rows.ks[i, j, :n]
        assert np.all(np.diff(ks) > 0)  # ascending, as the mean's order needs
        out[i, j, ks] = True
    return out


def _moved(rng, free: np.ndarray) -> np.ndarray:
    out = free.copy()
    for _ in range(int(rng.integers(1, 4))):
        lo = [int(rng.integers(0, n)) for n in free.shape]
        hi = [min(n, a + int(rng.integers(1, 4))) for a, n in zip(lo, free.shape, strict=True)]
        out[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] = bool(rng.random() < 0.5)
    return out


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 100_000))
def test_kept_layer_and_mean_follow_mask_changes_bitwise(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 24, 3))  # faces, thin grids, single cells
    free = rng.random(shape) < rng.uniform(0.3, 0.95)
    labels = LayerLabels()
    for step in range(6):
        if step:
            free = _moved(rng, free)
        labels.labels(free, 5)
        h = rng.uniform(0.0, 1.0, shape) * free  # 0 on blocked cells, like a solve
        np.testing.assert_array_equal(_listed(labels._first), _layer(free))
        got = labels.first_free_mean(h)
        want = float(_first_free_mean(h, free.view(np.uint8)))
        assert got == want or (got != got and want != want)  # bitwise (NaN: none here)
        if _layer(free).any():
            assert got == pytest.approx(h[_layer(free)].mean(), rel=1e-12)


def test_rows_are_recomputed_only_near_the_change():
    rng = np.random.default_rng(1)
    free = rng.random((30, 28, 26)) < 0.8
    labels = LayerLabels()
    labels.labels(free, 4)
    kept = labels._first
    before = kept.ks.copy()
    moved = free.copy()
    moved[10, 5, 7] = not moved[10, 5, 7]
    labels.labels(moved, 4)
    assert labels._first is kept  # updated in place, not rebuilt
    np.testing.assert_array_equal(_listed(kept), _layer(moved))
    far = np.ones((30, 28), dtype=bool)
    for i, j in ((10, 5), (9, 5), (11, 5), (10, 4), (10, 6)):
        far[i, j] = False
    np.testing.assert_array_equal(kept.ks[far], before[far])
    assert kept.size == int(_layer(moved).sum())


def test_mean_of_an_empty_layer_and_bad_calls():
    labels = LayerLabels()
    with pytest.raises(InvalidParameterError, match="labels"):
        labels.first_free_mean(np.zeros((4, 4, 4)))
    free = np.ones((5, 6, 7), dtype=bool)  # all free: no first free layer
    labels.labels(free, 3)
    assert labels.first_free_mean(np.ones((5, 6, 7))) == 0.0
    assert float(_first_free_mean(np.ones((5, 6, 7)), free.view(np.uint8))) == 0.0
    with pytest.raises(InvalidParameterError, match=r"\(5, 6, 7\)"):
        labels.first_free_mean(np.ones((5, 6, 8)))
