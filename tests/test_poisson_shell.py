"""Shell over-relaxation of a warm start (psf_gym.poisson._shell): exact dilation, exact SOR
passes in the split layout, and a first cycle that removes more of the warm start's residual."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from psf_gym import poisson
from psf_gym.poisson import _shell, multigrid
from psf_gym.poisson import _split as sp
from psf_gym.poisson import _split_io as sio


def _scene(n, offset):
    c = (np.arange(n) + 0.5) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    free = (x - 0.4 - offset) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.1**2
    free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = False
    return free


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 5))
def test_dilation_is_the_city_block_ball_around_the_cells(seed, radius):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 12, 3))
    seeds = rng.random(shape) < 0.03
    seeds.flat[rng.integers(0, seeds.size)] = True
    idx = np.argwhere(seeds).astype(np.int64) + 1
    mark = np.zeros(tuple(n + 2 for n in shape), dtype=np.uint8)
    out = np.empty((seeds.size, 3), dtype=np.int64)
    n = _shell.dilate(idx, len(idx), mark, radius, out)
    got = np.zeros(shape, dtype=bool)
    got[tuple((out[:n] - 1).T)] = True
    ball = ndimage.generate_binary_structure(3, 1)
    expected = ndimage.binary_dilation(seeds, ball, iterations=radius) if radius else seeds
    np.testing.assert_array_equal(got, expected)
    assert n == expected.sum()  # each cell listed once
    _shell.unmark(mark, out, n)
    assert not mark.any()
    small = np.empty((max(n - 1, 0), 3), dtype=np.int64)
    assert _shell.dilate(idx, len(idx), mark, radius, small) == -1  # does not fit


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 7))
def test_row_lists_are_the_dilation_and_its_flat_cells(seed, radius):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 14, 3))
    free = rng.random(shape) < 0.7
    seeds = rng.random(shape) < 0.03
    seeds.flat[rng.integers(0, seeds.size)] = True
    idx = np.argwhere(seeds).astype(np.int64) + 1
    m = np.zeros(sp.split_shape(shape), dtype=np.uint8)
    sio.load_mask(m, free)
    cells = np.empty((seeds.size, 3), dtype=np.int64)
    mark = np.zeros(tuple(n + 2 for n in shape), dtype=np.uint8)
    n = _shell.dilate(idx, len(idx), mark, radius, cells)
    _shell.unmark(mark, cells, n)
    lin, kn = np.empty(seeds.size, np.int64), np.empty((seeds.size, 2), np.int64)
    red, count = _shell.flat_cells(cells, n, m, lin, kn)
    sh = _shell.Shell(shape)
    lin2, kn2 = np.empty(seeds.size, np.int64), np.empty((seeds.size, 2), np.int64)
    got_red, got = _shell.shell_lists(idx, len(idx), radius, *shape, m, sh.bits, sh.rows,
                                       lin2, kn2, n)
    assert (got_red, got) == (red, count)
    # The same cells of each colour with the same neighbours (order within a colour is free:
    # the cells of one colour update independently).
    for lo, hi in ((0, red), (red, count)):
        want = sorted(zip(lin[lo:hi], kn[lo:hi, 0], kn[lo:hi, 1], strict=True))
        have = sorted(zip(lin2[lo:hi], kn2[lo:hi, 0], kn2[lo:hi, 1], strict=True))
        assert want == have
    assert not sh.bits.any()  # left clean for the next call
    if n:  # one cell over the cap: nothing listed, buffers still clean
        assert _shell.shell_lists(idx, len(idx), radius, *shape, m, sh.bits, sh.rows,
                                  lin2, kn2, n - 1) == (-1, -1)
        assert not sh.bits.any()


def _split_problem(seed, shape, free_fraction, changed_fraction):
    """A random split mask, a float32 iterate on it and padded changed-cell indices."""
    rng = np.random.default_rng(seed)
    free = rng.random(shape) < free_fraction
    m = np.zeros(sp.split_shape(shape), dtype=np.uint8)
    sio.load_mask(m, free)
    x = rng.random(m.shape).astype(np.float32) * m
    idx = np.argwhere(rng.random(shape) < changed_fraction).astype(np.int64) + 1
    return free, m, x, idx


def test_both_listers_relax_the_same_shell(monkeypatch):
    shape = (24, 22, 21)
    _, m, x0, idx = _split_problem(5, shape, 0.85, 0.004)
    monkeypatch.setattr(_shell, "MAX_WORK", 10.0)  # (a small grid: let the shell fit)
    out = []
    for work in (1e9, 0.0):  # row lists, then breadth first
        monkeypatch.setattr(_shell, "ROW_LISTS_WORK", work)
        x = x0.copy()
        assert _shell.Shell(shape).relax(x, m, -1.0, 1e-3, idx, len(idx), loose=True)
        out.append(x)
    np.testing.assert_array_equal(out[0], out[1])
    assert not np.array_equal(out[0], x0)


def test_serial_passes_are_bitwise_the_parallel_ones():
    shape = (20, 18, 17)
    free, m, x, idx = _split_problem(2, shape, 0.8, 0.01)
    sh = _shell.Shell(shape)
    lin, kn = np.empty(free.size, np.int64), np.empty((free.size, 2), np.int64)
    red, count = _shell.shell_lists(idx, len(idx), 4, *shape, m, sh.bits, sh.rows,
                                    lin, kn, free.size)
    assert count > 100
    a, b = x.copy(), x.copy()
    args = (lin, kn, red, count, x.shape[2] * x.shape[3], x.shape[3], -4e-4, 1.3, 3)
    _shell.sor_passes(a.reshape(-1), *args)
    _shell.sor_passes_ser(b.reshape(-1), *args)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, x)


def test_passes_are_red_black_sor_on_the_listed_free_cells():
    rng = np.random.default_rng(1)
    shape = (9, 8, 7)
    free = rng.random(shape) < 0.8
    x0 = np.where(free, rng.uniform(0.0, 1.0, shape), 0.0)
    cells = np.argwhere(rng.random(shape) < 0.5).astype(np.int64) + 1
    s2, bc, omega, passes = 0.01, -1.0, 1.3, 3
    m = np.zeros(sp.split_shape(shape), dtype=np.uint8)
    x = np.zeros(sp.split_shape(shape))
    sio.load_mask(m, free)
    sio.load(x, x0, m, -np.inf)
    lin, kn = np.empty(len(cells), np.int64), np.empty((len(cells), 2), np.int64)
    red, count = _shell.flat_cells(cells, len(cells), m, lin, kn)
    _shell.sor_passes(x.reshape(-1), lin, kn, red, count, x.shape[2] * x.shape[3], x.shape[3],
                      s2 * bc, omega, passes)
    got = np.empty(shape)
    sio.store(got, x)
    # reference: the same passes cell by cell in the natural layout
    ref = np.pad(x0, 1)
    listed = [tuple(c) for c in cells if free[tuple(c - 1)]]
    for _ in range(passes):
        for color in (0, 1):
            for i, j, k in listed:
                if (i + j + k) % 2 != color:
                    continue
                g = (ref[i - 1, j, k] + ref[i + 1, j, k] + ref[i, j - 1, k] + ref[i, j + 1, k]
                     + ref[i, j, k - 1] + ref[i, j, k + 1] - s2 * bc) / 6.0
                ref[i, j, k] += omega * (g - ref[i, j, k])
    assert count == len(listed) and red == sum((i + j + k) % 2 == 0 for i, j, k in listed)
    np.testing.assert_allclose(got, ref[1:-1, 1:-1, 1:-1], rtol=0, atol=1e-15)


def test_first_warm_cycle_removes_more_residual_with_the_shell(monkeypatch):
    n = 48  # above the parallel threshold: the split finest level, as at 100^3
    free0, free1 = _scene(n, 0.0), _scene(n, 0.5 / n)
    ref = poisson.solve(free0, 1.0 / n, tol=1e-8)
    out = {}
    for shell in (False, True):
        monkeypatch.setattr(multigrid, "SHELL", shell)
        poisson.solve(free0, 1.0 / n, tol=1e-8, initial=ref.h)  # cache the previous mask
        out[shell] = poisson.solve(free1, 1.0 / n, tol=1e-12, initial=ref.h, max_iter=1)
        assert np.all(out[shell].h[~free1] == 0.0)
    assert out[True].residual < 0.5 * out[False].residual
    exact = poisson.solve(free1, 1.0 / n, tol=1e-10).h
    for shell in (False, True):
        err = np.abs(out[shell].h - exact).max() / exact.max()
        assert err < 0.05


def test_loose_warm_update_uses_the_smaller_shell(monkeypatch):
    from psf_gym.poisson import mixed

    n = 48
    free0, free1 = _scene(n, 0.0), _scene(n, 0.5 / n)
    ref = poisson.solve(free0, 1.0 / n, tol=1e-8)
    radii = []
    # (Whichever lister the change's size picks: row lists or breadth first.)
    rows, bfs = _shell.shell_lists, _shell.dilate
    monkeypatch.setattr(_shell, "shell_lists", lambda *a: radii.append(a[2]) or rows(*a))
    monkeypatch.setattr(_shell, "dilate", lambda *a: radii.append(a[3]) or bfs(*a))
    for tol, loose, radius in ((3e-3, True, _shell.LOOSE_RADIUS), (1e-4, True, _shell.RADIUS),
                               (3e-3, False, _shell.RADIUS)):
        monkeypatch.setattr(mixed, "LOOSE", loose)
        poisson.solve(free0, 1.0 / n, tol=1e-8, initial=ref.h)
        radii.clear()
        out = poisson.solve(free1, 1.0 / n, tol=tol, initial=ref.h)
        assert radii == [radius] and out.converged and out.residual <= tol
    assert _shell.LOOSE_RADIUS < _shell.RADIUS and _shell.LOOSE_PASSES < _shell.PASSES
