"""Negative interior extension of the PSF: sign, layering, slope and the discrete guarantee."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import psf_gym.pipeline as pipeline_mod
from psf_gym.errors import InvalidParameterError, PSFError
from psf_gym.field import SafetyFunction
from psf_gym.geometry import Sphere
from psf_gym.grid import VoxelGrid
from psf_gym.interior import INTERIOR_LAYERS, extend_interior
from psf_gym.pipeline import PSFPipeline
from psf_gym.poisson import solve


def test_layers_grade_the_occupied_cells_and_keep_the_free_ones():
    free = np.ones((12, 1, 1), dtype=bool)
    free[6:] = False  # occupied cells 6..11: layers 1..6
    h = np.where(free, 0.02, 0.0)
    out = extend_interior(h, free, layers=3)
    np.testing.assert_array_equal(out[:6], h[:6])
    np.testing.assert_allclose(out[6:, 0, 0], -0.02 * np.array([1, 2, 3, 3, 3, 3]))


def test_no_occupied_cells_is_the_identity():
    h = np.random.default_rng(0).uniform(0, 1, (4, 5, 6))
    np.testing.assert_array_equal(extend_interior(h, np.ones(h.shape, bool)), h)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_positive_value_still_needs_a_free_cell_in_the_footprint(seed):
    rng = np.random.default_rng(seed)
    n = 14
    grid = VoxelGrid((0, 0, 0), (0.28,) * 3, (n, n, n))
    free = rng.uniform(size=(n, n, n)) > 0.35
    h = solve(free, grid.spacing).h
    psf = SafetyFunction(grid, extend_interior(h, free))
    assert np.all(psf.h[~free] <= 0.0)
    pts = rng.uniform(0.0, 0.28, (400, 3))
    val, _ = psf.evaluate(pts)
    u = (pts - grid.lower) / grid.spacing - 0.5
    m = np.floor(u + 0.5).astype(int)  # the quadratic B-spline footprint: m-1..m+1 per axis
    for p, v, c in zip(pts, val, m, strict=True):
        if v > 0.0:
            lo, hi = np.maximum(c - 1, 0), np.minimum(c + 2, n)
            assert free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].any(), p


def test_gradient_inside_a_buffered_obstacle_points_out():
    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (50, 50, 50))
    centre = np.array([0.0, 0.0, 1.0])
    flat = PSFPipeline(grid, 0.1)
    graded = PSFPipeline(grid, 0.1, interior_layers=INTERIOR_LAYERS)
    for pipe in (flat, graded):
        pipe.build_from_shapes([Sphere(centre, 0.2)])
    # 0.26 m from the centre: inside the 0.2 + 0.1 + margin buffer, outside the sphere
    y = centre + np.array([[0.26, 0.0, 0.0], [0.0, -0.26, 0.0], [0.0, 0.0, 0.26]])
    v0, g0 = flat.psf.evaluate(y)
    v1, g1 = graded.psf.evaluate(y)
    assert np.all(v0 == 0.0) and np.all(g0 == 0.0)
    assert np.all(v1 < 0.0)
    outward = (y - centre) / 0.26
    assert np.all(np.einsum("ij,ij->i", g1, outward) > 0.5 * np.linalg.norm(g1, axis=1))


def test_pipeline_rejects_bad_layer_counts():
    grid = VoxelGrid((0, 0, 0), (1, 1, 1), (10, 10, 10))
    with pytest.raises(InvalidParameterError, match="interior_layers"):
        PSFPipeline(grid, 0.1, interior_layers=-1)
    with pytest.raises(InvalidParameterError, match="interior_layers"):
        PSFPipeline(grid, 0.1, interior_layers=2.5)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 12))
def test_layers_are_the_capped_city_block_distance(seed, layers):
    from scipy import ndimage

    from psf_gym.layer_labels import _layers

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 14, 3))
    free = rng.random(shape) < rng.uniform(0.02, 0.6)
    free.flat[rng.integers(0, free.size)] = True
    label = np.empty(shape, dtype=np.int16)
    _layers(free, layers + 1, label)
    exact = ndimage.distance_transform_cdt(~free, metric="taxicab")
    np.testing.assert_array_equal(label, np.minimum(exact, layers + 1))


def test_slope_is_the_mean_of_the_first_free_layer_and_out_is_filled():
    rng = np.random.default_rng(3)
    free = rng.random((9, 8, 7)) < 0.6
    h = np.where(free, rng.uniform(0.1, 1.0, free.shape), 0.0)
    occ = np.pad(~free, 1, constant_values=False)  # outside the grid does not count
    near = np.zeros_like(free)
    for a in range(3):
        for s in (-1, 1):
            near |= np.roll(occ, s, axis=a)[1:-1, 1:-1, 1:-1]
    g = h[free & near].mean()
    out = np.full(h.shape, np.nan)
    got = extend_interior(h, free, layers=2, out=out)
    assert got is out
    np.testing.assert_array_equal(out[free], h[free])
    assert set(np.round(out[~free] / -g, 9)) <= {1.0, 2.0}
    with pytest.raises(InvalidParameterError, match="out must be"):
        extend_interior(h, free, out=h)
    with pytest.raises(InvalidParameterError, match="out must be"):
        extend_interior(h, free, out=np.empty((9, 8, 6)))
    with pytest.raises(InvalidParameterError, match="layers"):
        extend_interior(h, free, layers=0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_first_free_layer_mean_on_any_shape(seed):
    from psf_gym.interior import _first_free_mean

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 9, 3))
    free = rng.random(shape) < rng.uniform(0.1, 0.9)
    h = np.where(free, rng.uniform(0.1, 1.0, shape), 0.0)
    occ = np.pad(~free, 1, constant_values=False)
    near = np.zeros_like(free)
    for a in range(3):
        for s in (-1, 1):
            near |= np.roll(occ, s, axis=a)[1:-1, 1:-1, 1:-1]
    first = free & near
    expected = h[first].mean() if first.any() else 0.0
    assert _first_free_mean(h, free.view(np.uint8)) == pytest.approx(expected, rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 12))
def test_fused_extension_is_bitwise_the_separate_passes(seed, layers):
    from psf_gym.interior import extend_interior_into

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 14, 3))
    free = rng.random(shape) < rng.uniform(0.05, 0.95)
    h = np.where(free, rng.uniform(0.01, 1.0, shape), 0.0)
    out = np.empty(shape)
    assert extend_interior_into(h, free, layers, out) == 0
    np.testing.assert_array_equal(out, extend_interior(h, free, layers))
    # A non-finite solution value (it also reaches the slope, hence every graded cell) is
    # counted exactly as it lands in out.
    h[tuple(rng.integers(0, n) for n in shape)] = np.inf
    want_bad = np.count_nonzero(~np.isfinite(extend_interior(h, free, layers)))
    assert extend_interior_into(h, free, layers, out) == want_bad
    with pytest.raises(InvalidParameterError, match="out has shape"):
        extend_interior_into(h, free, layers, out.reshape(-1))


def test_field_advance_takes_the_fused_producer_and_checks_its_input():
    from functools import partial

    from psf_gym.errors import InvalidInputError
    from psf_gym.interior import extend_interior_into

    grid = VoxelGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (16, 16, 16))
    free = ~grid.rasterize([Sphere((0.5, 0.5, 0.5), 0.2)])
    free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = False
    h0 = solve(free, grid.spacing).h
    moved = ~grid.rasterize([Sphere((0.55, 0.5, 0.5), 0.2)])
    moved[[0, -1]] = moved[:, [0, -1]] = moved[:, :, [0, -1]] = False
    h1 = solve(moved, grid.spacing).h
    a = SafetyFunction(grid, extend_interior(h0, free), t=0.0)
    b = SafetyFunction(grid, extend_interior(h0, free), t=0.0)
    a.advance(0.1, partial(extend_interior_into, h1, moved, INTERIOR_LAYERS))
    b.update(extend_interior(h1, moved), 0.1)
    np.testing.assert_array_equal(a.h, b.h)
    np.testing.assert_array_equal(a.dhdt_field, b.dhdt_field)
    assert a.t == 0.1 and not a.h.flags.writeable and not a.dhdt_field.flags.writeable
    with pytest.raises(InvalidParameterError, match="must increase"):
        a.advance(0.1, partial(extend_interior_into, h1, moved, INTERIOR_LAYERS))
    bad = h1.copy()
    bad[moved] = np.nan
    with pytest.raises(InvalidInputError, match="non-finite"):
        a.advance(0.2, partial(extend_interior_into, bad, moved, INTERIOR_LAYERS))
    assert a.t == 0.1  # a failed advance leaves the field as it was


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 12))
def test_in_place_extension_is_bitwise_the_fill_and_keeps_its_labels(seed, layers):
    from psf_gym.interior import extend_interior_in_place
    from psf_gym.layer_labels import LayerLabels

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 14, 3))
    kept = LayerLabels()
    for _ in range(3):  # a sequence of masks: the kept labels are updated in between
        free = rng.random(shape) < rng.uniform(0.05, 0.95)
        h = np.where(free, rng.uniform(0.01, 1.0, shape), 0.0)
        want = extend_interior(h, free, layers)
        assert extend_interior_in_place(h, free, layers, kept) == 0
        np.testing.assert_array_equal(h, want)
    with pytest.raises(InvalidParameterError, match="writeable C-contiguous float64"):
        extend_interior_in_place(h.astype(np.float32), free, layers, kept)


def test_field_advance_into_a_given_array_and_the_pipeline_solution():
    from functools import partial

    from psf_gym.interior import extend_interior_in_place
    from psf_gym.layer_labels import LayerLabels

    grid = VoxelGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (16, 16, 16))
    free = ~grid.rasterize([Sphere((0.5, 0.5, 0.5), 0.2)])
    free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = False
    moved = ~grid.rasterize([Sphere((0.55, 0.5, 0.5), 0.2)])
    moved[[0, -1]] = moved[:, [0, -1]] = moved[:, :, [0, -1]] = False
    h0, h1 = solve(free, grid.spacing).h, solve(moved, grid.spacing).h
    a = SafetyFunction(grid, extend_interior(h0, free), t=0.0)
    b = SafetyFunction(grid, extend_interior(h0, free), t=0.0)
    labels = LayerLabels()
    labels.labels(free, INTERIOR_LAYERS + 1)
    mine = h1.copy()
    a.advance(0.1, partial(extend_interior_in_place, free=moved, layers=INTERIOR_LAYERS,
                           labels=labels), out=mine)
    b.update(extend_interior(h1, moved), 0.1)
    assert a.h is mine and not mine.flags.writeable
    np.testing.assert_array_equal(a.h, b.h)
    np.testing.assert_array_equal(a.dhdt_field, b.dhdt_field)
    for bad in (mine, h1[::2], h1.astype(np.float32)):  # read-only, a view, another dtype
        with pytest.raises(PSFError, match="out"):
            a.advance(0.2, lambda h: 0, out=bad)
    assert a.t == 0.1
    # The pipeline's warm builds hand the solve's own array over; its solution property
    # undoes the extension.
    pipe = PSFPipeline(grid, 0.02, interior_layers=INTERIOR_LAYERS, warm_tol=3e-3)
    for k in range(3):
        pipe.build_from_shapes([Sphere((0.45 + 0.01 * k, 0.5, 0.5), 0.15)], t=0.1 * k)
        sol = pipe.solution
        assert not sol[~pipe.free].any() and np.all(sol[pipe.free] > 0)
        np.testing.assert_array_equal(pipe.psf.h, extend_interior(sol, pipe.free))
        assert pipe.psf.h is pipe._result.h or k == 0


def test_warm_builds_leave_the_box_outside_to_the_interior(monkeypatch):
    """The pipeline's warm builds solve on the free cells' box without zeroing its outside
    (the graded interior writes every occupied cell): the field is bitwise that of builds
    whose solve zeroed it, and finite everywhere."""
    from psf_gym.poisson import _crop

    grid = VoxelGrid((0, 0, 0), (1.0, 1.0, 1.0), (40, 40, 40))
    zeroed = []
    real = _crop.zero_outside
    monkeypatch.setattr(_crop, "zero_outside", lambda *a: zeroed.append(1) or real(*a))

    def chain():
        pipe = PSFPipeline(grid, 0.12, interior_layers=INTERIOR_LAYERS, warm_tol=3e-3)
        fields = []
        for k in range(4):
            pipe.build_from_shapes([Sphere((0.45 + 0.013 * k, 0.5, 0.5), 0.1)], t=0.1 * k)
            fields.append(pipe.psf.h.copy())
        return fields

    ours = chain()
    assert zeroed == [1]  # the cold build only: the box is a crop (the border is buffered)
    monkeypatch.setattr(_crop, "outside_left_unset", contextlib.nullcontext)
    monkeypatch.setattr(pipeline_mod, "outside_left_unset", contextlib.nullcontext)
    zeroed.clear()
    reference = chain()
    assert zeroed == [1, 1, 1, 1]
    for a, b in zip(ours, reference, strict=True):
        assert np.all(np.isfinite(a))
        np.testing.assert_array_equal(a, b)
