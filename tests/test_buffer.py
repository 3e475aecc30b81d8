"""Exact EDT against scipy and brute force, buffering semantics, and the safety guarantee."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from psf_gym.buffer import (
    buffer,
    buffer_shapes,
    discretization_margin,
    distance_transform,
    safety_radius,
    squared_edt,
)
from psf_gym.errors import (
    EmptyFreeSpaceError,
    InvalidInputError,
    InvalidParameterError,
    UnknownOptionError,
)
from psf_gym.field import SafetyFunction
from psf_gym.geometry import Box, Capsule, Cylinder, PointCloud, Sphere
from psf_gym.grid import VoxelGrid


def _cube_distance(occ):
    """Brute force: distance (cells) from every centre to the union of occupied unit cubes."""
    c = np.stack(np.indices(occ.shape), -1).reshape(-1, 3).astype(float)
    o = c[occ.ravel()]
    if len(o) == 0:
        return np.full(occ.shape, np.inf)
    gap = np.maximum(np.abs(c[:, None] - o[None]) - 0.5, 0.0)
    return np.sqrt(np.min(np.sum(gap**2, axis=2), axis=1)).reshape(occ.shape)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.tuples(*[st.integers(1, 23)] * 3),
       st.sampled_from([0.0005, 0.01, 0.1, 0.6]))
def test_squared_edt_equals_scipy_exactly(seed, shape, density):
    occ = np.random.default_rng(seed).random(shape) < density
    if not occ.any():
        occ[tuple(s // 2 for s in shape)] = True
    d2 = squared_edt(occ)
    ref = ndimage.distance_transform_edt(~occ)
    np.testing.assert_array_equal(np.sqrt(d2), ref)
    np.testing.assert_array_equal(d2, np.round(ref**2))


def test_squared_edt_large_grid_and_empty():
    occ = np.random.default_rng(3).random((60, 70, 50)) < 0.002
    np.testing.assert_array_equal(np.sqrt(squared_edt(occ)), ndimage.distance_transform_edt(~occ))
    assert np.all(np.isinf(squared_edt(np.zeros((4, 5, 6), bool))))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.tuples(*[st.integers(1, 12)] * 3),
       st.sampled_from([0.02, 0.1, 0.4]))
def test_cells_kind_is_exact_cube_distance(seed, shape, density):
    occ = np.random.default_rng(seed).random(shape) < density
    d = distance_transform(occ, 0.5, occupancy_kind="cells")
    np.testing.assert_allclose(d, 0.5 * _cube_distance(occ), rtol=1e-15, atol=0)


def test_border_planes():
    occ = np.zeros((6, 7, 8), bool)
    i, j, k = np.indices(occ.shape) + 0.5
    n = np.array(occ.shape)[:, None, None, None]
    faces = np.stack([i, n[0] - i, j, n[1] - j, k, n[2] - k])
    d = distance_transform(occ, 0.1, border=True)
    np.testing.assert_allclose(d, 0.1 * faces.min(axis=0), rtol=1e-15)
    sel = (False, True, False, False, True, False)
    d = distance_transform(occ, 0.1, border=sel)
    np.testing.assert_allclose(d, 0.1 * faces[[1, 4]].min(axis=0), rtol=1e-15)
    assert np.all(np.isinf(distance_transform(occ, 0.1, border=False)))


@pytest.mark.parametrize("kind", ["cells", "points"])
def test_buffer_is_threshold_of_distance(kind):
    rng = np.random.default_rng(5)
    occ = rng.random((20, 18, 16)) < 0.01
    d = distance_transform(occ, 0.05, occupancy_kind=kind, border=True)
    free = buffer(occ, 0.05, 0.12, occupancy_kind=kind)
    np.testing.assert_array_equal(free, d >= 0.12)
    assert not free[occ].any()
    # The error names the exact largest feasible radius.
    dmax = float(d.max())
    assert buffer(occ, 0.05, dmax, occupancy_kind=kind).any()
    with pytest.raises(EmptyFreeSpaceError, match=f"{dmax * 1.001:.6g} m.*{dmax:.6g} m"):
        buffer(occ, 0.05, dmax * 1.001, occupancy_kind=kind)


def test_buffer_shapes_matches_definition():
    grid = VoxelGrid((0, 0, 0), (1.0, 0.8, 0.6), (50, 40, 30))
    shapes = [Sphere([0.3, 0.4, 0.3], 0.1), Box([0.7, 0.3, 0.2], [0.1, 0.05, 0.1])]
    r = 0.071
    free = buffer_shapes(grid, shapes, r)
    c = grid.points().reshape(-1, 3)
    sd = np.min([s.signed_distance(c) for s in shapes], axis=0)
    wall = np.min(np.concatenate([c - grid.lower, grid.upper - c], axis=1), axis=1)
    np.testing.assert_array_equal(free.ravel(), (sd > r) & (wall >= r))
    with pytest.raises(EmptyFreeSpaceError, match=r"0\.31 m leaves no .* within 0\.29 m"):
        buffer_shapes(grid, [], 0.31)


@pytest.mark.parametrize("border", [True, False, (True, False, False, True, True, False),
                                    (False, False, False, False, False, True)])
@pytest.mark.parametrize("r", [0.005, 0.02, 0.071, 0.15])
def test_buffer_shapes_border_faces_match_definition(border, r):
    # Each enabled face clears the layers whose centre is closer than r; the others none.
    grid = VoxelGrid((0, 0, 0), (0.7, 0.4, 0.9), (35, 20, 45))
    shapes = [Sphere([0.3, 0.2, 0.3], 0.08)]
    free = buffer_shapes(grid, shapes, r, border=border)
    c = grid.points().reshape(-1, 3)
    faces = np.broadcast_to(np.asarray(border), (6,)).reshape(3, 2)
    # Centre i lies (i + 0.5) and (n - 1 - i + 0.5) cells from the two faces (so a tie at
    # either face is decided alike, as in distance_transform).
    idx = np.indices(grid.shape).reshape(3, -1).T
    n = np.asarray(grid.shape)
    walls = np.stack([(idx + 0.5) * grid.spacing, (n - 1 - idx + 0.5) * grid.spacing], axis=2)
    wall = np.where(faces, walls, np.inf).min(axis=(1, 2))
    expect = (shapes[0].signed_distance(c) > r) & (wall >= r)
    np.testing.assert_array_equal(free.ravel(), expect)


def test_margin_and_safety_radius():
    assert discretization_margin(0.02) == pytest.approx(0.03 * math.sqrt(3), rel=1e-15)
    assert safety_radius(0.05, 0.02) == pytest.approx(0.05 + 0.03 * math.sqrt(3), rel=1e-15)
    grid = VoxelGrid()
    sf = SafetyFunction(grid, np.zeros(grid.shape))
    assert sf.footprint_radius == pytest.approx(discretization_margin(grid.spacing), rel=1e-15)


@pytest.mark.parametrize(
    ("call", "err", "match"),
    [
        (lambda o: buffer(o, 0.1, 0.0), InvalidParameterError, "radius must be > 0"),
        (lambda o: buffer(o, 0.1, np.nan), InvalidInputError, "radius contains"),
        (lambda o: buffer(o, -0.1, 0.2), InvalidParameterError, "spacing must be > 0"),
        (lambda o: buffer(o.astype(np.uint8), 0.1, 0.2), InvalidInputError, "bool array"),
        (lambda o: buffer(o[0], 0.1, 0.2), InvalidInputError, "3-D grid"),
        (lambda o: buffer(o, 0.1, 0.2, border=(True, False)), InvalidParameterError, "6 bools"),
        (lambda o: buffer(o, 0.1, 0.2, border=1), InvalidParameterError, "6 bools"),
        (lambda o: buffer(o, 0.1, 0.2, occupancy_kind="cube"), UnknownOptionError, "'cells'"),
        (lambda o: safety_radius(-0.1, 0.02), InvalidParameterError, "coverage_radius"),
    ],
)
def test_bad_input(call, err, match):
    with pytest.raises(err, match=match):
        call(np.zeros((5, 5, 5), bool))


def _worst_case_field(grid, free, rng):
    # Any h >= 0 that vanishes off the free set: the guarantee may use nothing else.
    h = np.where(free, rng.uniform(0.01, 1.0, grid.shape), 0.0)
    return SafetyFunction(grid, h)


def _probe_points(grid, rng, anchors, spread, n=40_000):
    near = anchors[rng.integers(len(anchors), size=n)] + rng.normal(size=(n, 3)) * spread
    return np.concatenate([near, rng.uniform(grid.lower - 0.05, grid.upper + 0.05, (n, 3))])


def _wall_clearance(grid, y):
    return np.min(np.concatenate([y - grid.lower, grid.upper - y], axis=1), axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_guarantee_shapes_path(seed):
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((0, 0, 0), (0.8, 0.8, 0.8), (40, 40, 40))
    shapes = [Sphere(rng.uniform(0.2, 0.6, 3), 0.08),
              Box(rng.uniform(0.2, 0.6, 3), [0.1, 0.05, 0.08]),
              Capsule(rng.uniform(0.2, 0.6, 3), rng.uniform(0.2, 0.6, 3), 0.03),
              Cylinder(rng.uniform(0.2, 0.6, 3), 0.05, 0.1)]
    r = 0.04
    sf = _worst_case_field(grid, buffer_shapes(grid, shapes, safety_radius(r, grid.spacing)), rng)
    y = _probe_points(grid, rng, np.array([s.aabb()[0] for s in shapes]), 0.15)
    val, _ = sf.evaluate(y)
    pos = val > 0
    clearance = np.min([s.signed_distance(y[pos]) for s in shapes], axis=0)
    assert pos.sum() > 1000
    assert clearance.min() >= r and _wall_clearance(grid, y[pos]).min() >= r
    # The probes do reach the certified boundary, so the check above is not vacuous.
    assert clearance.min() < r + 2 * sf.footprint_radius


@pytest.mark.parametrize("kind", ["cells", "points"])
def test_guarantee_voxel_path(kind):
    rng = np.random.default_rng(11)
    grid = VoxelGrid((0, 0, 0), (0.8, 0.8, 0.8), (40, 40, 40))
    cloud = rng.uniform(0.15, 0.65, (60, 3))
    if kind == "points":
        # The "points" model is exact only for obstacles sitting on cell centres.
        cloud = grid.index_to_world(np.round(grid.world_to_index(cloud)))
    occ = grid.rasterize_points(cloud)
    r = 0.05
    free = buffer(occ, grid.spacing, safety_radius(r, grid.spacing), occupancy_kind=kind)
    sf = _worst_case_field(grid, free, rng)
    y = _probe_points(grid, rng, cloud, 0.1)
    val, _ = sf.evaluate(y)
    pos = val > 0
    dist = PointCloud(cloud).signed_distance(y[pos])
    assert pos.sum() > 1000 and dist.min() >= r
    assert _wall_clearance(grid, y[pos]).min() >= r
    if kind == "cells":
        # Stronger: clear of every occupied cube, not only of the points inside them.
        lo = grid.lower + np.argwhere(occ) * grid.spacing
        gap = np.maximum(np.maximum(lo[None] - y[pos][:, None], y[pos][:, None] - lo[None]
                                    - grid.spacing), 0.0)
        assert np.sqrt(np.min(np.sum(gap**2, axis=2), axis=1)).min() >= r


def test_guarantee_fails_without_margin():
    # Buffering by r alone lets the interpolated field reach inside the r-ball.
    rng = np.random.default_rng(4)
    grid = VoxelGrid((0, 0, 0), (0.8, 0.8, 0.8), (40, 40, 40))
    ball = Sphere([0.4, 0.4, 0.4], 0.1)
    r = 0.05
    sf = _worst_case_field(grid, buffer_shapes(grid, [ball], r), rng)
    y = _probe_points(grid, rng, ball.center[None], 0.2)
    val, _ = sf.evaluate(y)
    assert ball.signed_distance(y[val > 0]).min() < r - 0.5 * grid.spacing


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.tuples(*[st.integers(1, 30)] * 3),
       st.sampled_from([0.002, 0.02, 0.2]), st.floats(0.01, 1.5),
       st.sampled_from(["cells", "points"]), st.booleans())
def test_windowed_buffer_equals_exact_threshold(seed, shape, density, radius_cells, kind, border):
    """buffer()'s windowed transform gives exactly the threshold of the exact distances."""
    import importlib

    mod = importlib.import_module("psf_gym.buffer")
    occ = np.random.default_rng(seed).random(shape) < density
    if not occ.any():
        occ[tuple(s // 2 for s in shape)] = True
    spacing = 0.05
    radius = radius_cells * spacing * 10.0  # 0.5 .. 15 cells: window half-widths 2 .. 16
    d = distance_transform(occ, spacing, occupancy_kind=kind, border=border)
    expect = d >= radius
    assert math.ceil(radius / spacing) + 1 <= mod.WINDOW_MAX_TAPS
    if expect.any():
        np.testing.assert_array_equal(
            buffer(occ, spacing, radius, occupancy_kind=kind, border=border), expect)
    else:
        with pytest.raises(EmptyFreeSpaceError, match=f"{float(d.max()):.6g} m"):
            buffer(occ, spacing, radius, occupancy_kind=kind, border=border)


def test_windowed_transform_exact_below_window_and_bounded_above():
    import importlib

    mod = importlib.import_module("psf_gym.buffer")
    occ = np.random.default_rng(2).random((40, 35, 30)) < 0.001
    for cells in (True, False):
        exact = mod._edt(occ, cells)
        for w in (1, 3, 7):
            win = mod._edt_window(occ, cells, w).astype(np.float64)
            below = exact < (w + 0.5) ** 2
            np.testing.assert_array_equal(win[below], exact[below])
            assert np.all(win[~below] >= (w + 0.5) ** 2)
            assert np.all(win >= exact)
    # Radii beyond the window use the exact transform: same contract.
    occ = np.zeros((64, 60, 62), bool)
    occ[10, 20, 30] = occ[50, 40, 12] = True
    radius = (mod.WINDOW_MAX_TAPS + 2) * 0.01
    for kind in ("cells", "points"):
        d = distance_transform(occ, 0.01, occupancy_kind=kind, border=False)
        got = buffer(occ, 0.01, radius, occupancy_kind=kind, border=False)
        np.testing.assert_array_equal(got, d >= radius)


def test_exact_transform_takes_the_window_only_when_provably_exact(monkeypatch):
    import importlib

    mod = importlib.import_module("psf_gym.buffer")
    calls = []
    real = mod._edt
    monkeypatch.setattr(mod, "_edt", lambda occ, cells: calls.append(cells) or real(occ, cells))
    rng = np.random.default_rng(4)
    dense = rng.random((30, 28, 26)) < 0.05  # every centre within a few cells of an obstacle
    sparse = np.zeros((60, 50, 40), bool)
    sparse[3, 4, 5] = True  # distances far beyond the tried window
    for occ, fallback in ((dense, False), (sparse, True)):
        calls.clear()
        np.testing.assert_array_equal(np.sqrt(squared_edt(occ)),
                                      ndimage.distance_transform_edt(~occ))
        np.testing.assert_array_equal(distance_transform(occ, 1.0), np.sqrt(real(occ, True)))
        assert (len(calls) == 2) == fallback
