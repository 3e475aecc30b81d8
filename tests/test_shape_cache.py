"""ShapeCache: the occupancy of the shapes that stayed put is reused, and the result is
always exactly the fresh rasterization."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym import VoxelGrid
from psf_gym.errors import InvalidInputError, InvalidParameterError
from psf_gym.geometry import Box, Capsule, PointCloud, Sphere
from psf_gym.pipeline import PSFPipeline
from psf_gym.shape_cache import ShapeCache

GRID = VoxelGrid((-1, -1, 0), (1, 1, 2), (40, 40, 40))


def _scene(rng, n):
    out = []
    for k in range(n):
        c = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8])
        if k % 3 == 0:
            out.append(Sphere(c, float(rng.uniform(0.05, 0.2))))
        elif k % 3 == 1:
            out.append(Box(c, rng.uniform(0.03, 0.2, 3)))
        else:
            out.append(Capsule(c, c + rng.uniform(-0.2, 0.2, 3), float(rng.uniform(0.03, 0.1))))
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_cached_rasterization_equals_the_fresh_one(seed):
    rng = np.random.default_rng(seed)
    shapes = _scene(rng, int(rng.integers(1, 7)))
    cache = ShapeCache()
    inflate = 0.1
    for _ in range(6):
        # Each shape moves, stays, disappears or comes back at random; the inflation changes
        # now and then, and a point cloud rides along uncached.
        step = []
        for s in shapes:
            u = rng.random()
            if u < 0.4:
                step.append(s)
            elif u < 0.8:
                step.append(Sphere(rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8]), 0.1))
        if rng.random() < 0.2:
            inflate = float(rng.choice([0.0, 0.1, 0.15]))
        if rng.random() < 0.3:
            step.append(PointCloud(rng.uniform([-1, -1, 0], [1, 1, 2], (20, 3))))
        got = cache.rasterize(GRID, step, inflate)
        np.testing.assert_array_equal(got, GRID.rasterize(step, inflate=inflate))


def test_static_shapes_are_rasterized_once():
    table = Box((0.0, 0.0, 0.1), (0.8, 0.8, 0.05))
    cache = ShapeCache()
    calls = []
    real = GRID.rasterize

    class Spy(VoxelGrid):
        def rasterize(self, shapes, inflate=0.0, out=None):
            calls.append([type(s).__name__ for s in shapes])
            return real(shapes, inflate=inflate, out=out)

    grid = Spy(GRID.lower, GRID.upper, GRID.shape)
    for k in range(5):
        ball = Sphere((0.1 * k - 0.2, 0.0, 1.0), 0.1)
        occ = cache.rasterize(grid, [table, ball], 0.05)
        np.testing.assert_array_equal(occ, real([table, ball], inflate=0.05))
        occ[...] = False  # the caller owns the result: the cache is not touched
    # call 1: all; call 2: the table (now known to stay) alone, then the ball; then the ball.
    assert calls == [["Box", "Sphere"], ["Box"], ["Sphere"], ["Sphere"], ["Sphere"],
                     ["Sphere"]]
    assert cache.hits == 3
    cache = pickle.loads(pickle.dumps(cache))
    np.testing.assert_array_equal(cache.rasterize(GRID, [table], 0.05),
                                  real([table], inflate=0.05))


def test_bad_input_still_gets_the_grid_errors():
    cache = ShapeCache()
    with pytest.raises(InvalidInputError, match="inflate"):
        cache.rasterize(GRID, [Sphere((0, 0, 1), 0.1)], float("nan"))
    with pytest.raises(InvalidParameterError, match="inflate"):
        cache.rasterize(GRID, [Sphere((0, 0, 1), 0.1)], -0.1)
    cache.rasterize(GRID, [Sphere((0, 0, 1), 0.1)], 0.1)
    with pytest.raises(InvalidInputError, match=r"shapes\[1\]"):
        cache.rasterize(GRID, [Sphere((0, 0, 1), 0.1), "box"], 0.1)
    with pytest.raises(InvalidParameterError, match="out must be"):
        GRID.rasterize([], out=np.zeros((40, 40, 39), bool))


def test_pipeline_builds_match_uncached_builds():
    rng = np.random.default_rng(4)
    table = Box((0.0, 0.0, 0.1), (0.9, 0.9, 0.05))
    pipe = PSFPipeline(GRID, 0.05, warm_tol=1e-3)
    for k in range(4):
        shapes = [table, Sphere(rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]), 0.15)]
        pipe.build_from_shapes(shapes, t=0.1 * k)
        fresh = ~GRID.rasterize(shapes, inflate=pipe.radius) & pipe._border(pipe.radius)
        np.testing.assert_array_equal(pipe.free, fresh)
    assert pipe._shapes.hits == 2
