"""LayerLabels: labels updated in the box around a mask change equal the full transform."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym.errors import InvalidParameterError
from psf_gym.interior import extend_interior, extend_interior_into
from psf_gym.layer_labels import LayerLabels, _changed_box, _layers


def _full(free: np.ndarray, cap: int) -> np.ndarray:
    label = np.empty(free.shape, dtype=np.int16)
    _layers(free, cap, label)
    return label


def _blob_change(rng, free: np.ndarray) -> np.ndarray:
    """``free`` with a few random boxes set free or blocked (an obstacle moving)."""
    out = free.copy()
    for _ in range(int(rng.integers(1, 4))):
        lo = [int(rng.integers(0, n)) for n in free.shape]
        hi = [min(n, a + int(rng.integers(1, 5))) for a, n in zip(lo, free.shape, strict=True)]
        out[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] = bool(rng.random() < 0.5)
    return out


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 100_000), st.integers(1, 10))
def test_box_updates_equal_the_full_transform(seed, cap):
    rng = np.random.default_rng(seed)
    # plane sizes both multiples of 8 (uint64 compares) and not
    shape = tuple(int(v) for v in rng.integers(1, 30, 3))
    free = rng.random(shape) < rng.uniform(0.3, 0.9)
    labels = LayerLabels()
    np.testing.assert_array_equal(labels.labels(free, cap), _full(free, cap))
    assert labels.last_update == "full"
    seen = set()
    for _ in range(6):
        free = _blob_change(rng, free)
        got = labels.labels(free, cap).copy()
        seen.add(labels.last_update)
        np.testing.assert_array_equal(got, _full(free, cap))
    assert seen <= {"box", "full", "same"}


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 100_000))
def test_masks_equal_agrees_with_numpy(seed):
    from psf_gym._mask_diff import masks_equal

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 24, 3))  # word-sized planes and not
    a = rng.random(shape) < 0.5
    assert masks_equal(a, a.copy())
    b = a.copy()
    flat = b.reshape(-1)
    for c in rng.integers(0, flat.size, int(rng.integers(1, 3))):
        flat[c] = not flat[c]
    assert masks_equal(a, b) == np.array_equal(a, b)


def test_the_box_path_runs_and_a_repeated_mask_is_free():
    rng = np.random.default_rng(0)
    free = rng.random((40, 36, 33)) < 0.7
    labels = LayerLabels()
    labels.labels(free, 9)
    moved = free.copy()
    moved[20:23, 10:12, 5:9] = False
    moved[3, 30, 30] = True
    np.testing.assert_array_equal(labels.labels(moved, 9), _full(moved, 9))
    assert labels.last_update == "box"
    before = labels.labels(moved, 9).copy()
    assert labels.last_update == "same"
    np.testing.assert_array_equal(labels.labels(moved, 9), before)
    far = moved.copy()  # changes at opposite corners: a box above FULL_FRACTION
    far[0, 0, 0] = not far[0, 0, 0]
    far[-1, -1, -1] = not far[-1, -1, -1]
    np.testing.assert_array_equal(labels.labels(far, 9), _full(far, 9))
    assert labels.last_update == "full"
    np.testing.assert_array_equal(labels.labels(far, 4), _full(far, 4))  # another cap
    assert labels.last_update == "full"
    labels.reset()
    labels.labels(far, 4)
    assert labels.last_update == "full"


def test_the_cached_mask_is_a_copy():
    free = np.ones((12, 12, 12), dtype=bool)
    free[5:7, 5:7, 5:7] = False
    labels = LayerLabels()
    labels.labels(free, 5)
    free[0, 0, 0] = False  # the caller reuses its array
    np.testing.assert_array_equal(labels.labels(free, 5), _full(free, 5))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 100_000))
def test_changed_box_is_the_bounding_box_of_the_differences(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 20, 3))
    a = rng.random(shape) < 0.5
    b = a.copy()
    for _ in range(int(rng.integers(0, 4))):
        b[tuple(int(rng.integers(0, n)) for n in shape)] ^= True
    box = _changed_box(a, b)
    diff = np.argwhere(a != b)
    if diff.size == 0:
        assert box is None
    else:
        np.testing.assert_array_equal(box[0], diff.min(0))
        np.testing.assert_array_equal(box[1], diff.max(0) + 1)


def test_extension_with_kept_labels_is_bitwise_the_plain_one():
    rng = np.random.default_rng(5)
    free = rng.random((30, 28, 26)) < 0.75
    labels = LayerLabels()
    for _ in range(4):
        h = np.where(free, rng.uniform(0.0, 1.0, free.shape), 0.0)
        plain = extend_interior(h, free, 6)
        np.testing.assert_array_equal(extend_interior(h, free, 6, labels=labels), plain)
        out = np.empty_like(h)
        assert extend_interior_into(h, free, 6, out, labels=labels) == 0
        np.testing.assert_array_equal(out, plain)
        free = _blob_change(rng, free)
    free[3, 3, 3] = True
    h = np.where(free, 0.5, 0.0)
    h[3, 3, 3] = np.nan  # the count of non-finite values reaches the caller, as without labels
    bad = extend_interior_into(h, free, 6, np.empty_like(h), labels=labels)
    assert bad >= 1 and bad == extend_interior_into(h, free, 6, np.empty_like(h))


def test_bad_arguments_are_named():
    labels = LayerLabels()
    with pytest.raises(InvalidParameterError, match="cap"):
        labels.labels(np.ones((3, 3, 3), dtype=bool), 0)
    with pytest.raises(InvalidParameterError, match="bool"):
        labels.labels(np.ones((3, 3, 3)), 3)


def test_pipeline_labels_follow_a_moving_obstacle_and_pickle_empty():
    import pickle

    from psf_gym.geometry import Sphere
    from psf_gym.grid import VoxelGrid
    from psf_gym.pipeline import PSFPipeline

    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (60, 60, 60))  # the box: ~30% of the grid
    pipe = PSFPipeline(grid, 0.05, interior_layers=8, warm_tol=3e-3)
    for k in range(4):
        pipe.build_from_shapes([Sphere([0.02 * k, 0.0, 1.0], 0.2)], t=0.01 * k)
        assert pipe._labels.last_update == ("full" if k == 0 else "box")
        np.testing.assert_array_equal(pipe.psf.h, extend_interior(pipe.solution, pipe.free, 8))
    clone = pickle.loads(pickle.dumps(pipe._labels))
    assert clone._label is None
