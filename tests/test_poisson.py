"""Tests of psf_gym.poisson.solve: analytic solutions, backend agreement, warm starts, errors."""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from psf_gym.errors import (
    EmptyFreeSpaceError,
    InvalidInputError,
    InvalidParameterError,
    UnknownOptionError,
)
from psf_gym.poisson import METHODS, solve

BACKENDS = [("multigrid", None), ("sor", None), ("torch", "cpu")]


def residual_rel(h, free, spacing, forcing):
    """Independent numpy recomputation of ||Δh - f|| / ||f|| over the free cells."""
    p = np.pad(h * free, 1)
    lap = (p[:-2, 1:-1, 1:-1] + p[2:, 1:-1, 1:-1] + p[1:-1, :-2, 1:-1] + p[1:-1, 2:, 1:-1]
           + p[1:-1, 1:-1, :-2] + p[1:-1, 1:-1, 2:] - 6.0 * p[1:-1, 1:-1, 1:-1]) / spacing**2
    f = np.broadcast_to(np.asarray(forcing, dtype=float), free.shape)
    return np.linalg.norm((lap - f)[free]) / np.linalg.norm(f[free])


def direct_solve(free, spacing, forcing=-1.0):
    """Sparse direct solve of the same discrete problem (reference)."""
    idx = -np.ones(free.shape, dtype=np.int64)
    idx[free] = np.arange(free.sum())
    cells = np.argwhere(free)
    rows, cols = [np.arange(len(cells))], [np.arange(len(cells))]
    vals = [np.full(len(cells), -6.0)]
    for axis in range(3):
        for step in (-1, 1):
            nb = cells.copy()
            nb[:, axis] += step
            ok = (nb[:, axis] >= 0) & (nb[:, axis] < free.shape[axis])
            j = np.full(len(cells), -1)
            j[ok] = idx[tuple(nb[ok].T)]
            keep = j >= 0
            rows.append(np.arange(len(cells))[keep])
            cols.append(j[keep])
            vals.append(np.ones(keep.sum()))
    a = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))))
    f = np.broadcast_to(np.asarray(forcing, dtype=float), free.shape)[free]
    h = np.zeros(free.shape)
    h[free] = spla.spsolve(a.tocsc(), f * spacing**2)
    return h


def ball(n, radius=0.4):
    """Ball of ``radius`` centred in the unit cube at n^3 cells; returns (free, r, spacing)."""
    s = 1.0 / n
    c = (np.arange(n) + 0.5) * s - 0.5
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    return r < radius, r, s


def scene(n=24, offset=0.0):
    """Unit box with a sphere and a slab, border cells blocked."""
    s = 1.0 / n
    c = (np.arange(n) + 0.5) * s
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    occ = (x - 0.35 - offset) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 < 0.18**2
    occ |= (np.abs(x - 0.75) < 0.06) & (y > 0.3) & (z < 0.7)
    free = ~occ
    free[[0, -1]] = False
    free[:, [0, -1]] = False
    free[:, :, [0, -1]] = False
    return free, s


def test_ball_error_order():
    """Max error against (R^2 - r^2)/6 decays at the staircase boundary's order ~O(s)."""
    errors = []
    for n in (16, 32, 64):
        free, r, s = ball(n)
        out = solve(free, s, tol=1e-10)
        assert out.converged
        exact = (0.4**2 - r**2) / 6.0
        errors.append(np.max(np.abs(out.h - exact)[free]))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < errors[0] / 2.5
    assert np.all(orders > 0.6) and np.all(orders < 2.0), orders
    assert abs(np.mean(orders) - 1.0) < 0.4, orders


def test_sine_eigenfunction_nonconstant_forcing():
    """A discrete Laplacian eigenfunction vanishing at the ghost cells is reproduced exactly."""
    shape = (13, 10, 7)  # odd sizes, non-cubic grid of cubic cells
    s = 0.05
    axes = [np.sin(np.pi * (np.arange(n) + 1) / (n + 1)) for n in shape]
    exact = axes[0][:, None, None] * axes[1][None, :, None] * axes[2][None, None, :]
    lam = sum((2.0 * np.cos(np.pi / (n + 1)) - 2.0) / s**2 for n in shape)
    free = np.ones(shape, dtype=bool)
    for method, device in BACKENDS:
        out = solve(free, s, forcing=lam * exact, tol=1e-11, method=method, device=device)
        assert out.converged
        np.testing.assert_allclose(out.h, exact, atol=1e-8)


@pytest.mark.parametrize(("method", "device"), BACKENDS)
def test_positive_on_free_zero_elsewhere_and_residual(method, device):
    free, s = scene()
    out = solve(free, s, tol=1e-8, method=method, device=device)
    assert out.converged and out.method == method
    assert out.h.shape == free.shape and out.h.dtype == np.float64
    assert np.all(out.h[free] > 0.0)
    assert np.all(out.h[~free] == 0.0)
    assert out.residual <= 1e-8
    assert out.residual == pytest.approx(residual_rel(out.h, free, s, -1.0), rel=1e-6, abs=1e-14)


def test_methods_agree_with_direct_solve():
    free, s = scene(20)
    ref = direct_solve(free, s)
    for method, device in BACKENDS:
        out = solve(free, s, tol=1e-12, method=method, device=device)
        assert np.max(np.abs(out.h - ref)) <= 1e-9 * np.max(ref), method


def test_torch_cpu_matches_numba():
    free, s = scene(22)
    a = solve(free, s, tol=1e-12, method="sor")
    b = solve(free, s, tol=1e-12, method="torch", device="cpu")
    m = solve(free, s, tol=1e-12, method="multigrid")
    scale = np.max(a.h)
    assert a.iterations == b.iterations  # same colour order, omega and checks
    assert np.max(np.abs(a.h - b.h)) <= 1e-8 * scale
    assert np.max(np.abs(m.h - b.h)) <= 1e-8 * scale


def test_warm_start_from_solution_needs_no_iteration():
    free, s = scene()
    for method, device in BACKENDS:
        ref = solve(free, s, tol=1e-10, method=method, device=device)
        again = solve(free, s, initial=ref.h, tol=1e-8, method=method, device=device)
        assert again.iterations == 0 and again.converged, method
        np.testing.assert_array_equal(again.h, ref.h * free)


def test_warm_start_after_obstacle_motion_is_faster():
    # 32^3 reaches multigrid's parallel kernels; SOR's sweeps to 1e-11 are cheaper at 20^3
    for method, n in (("multigrid", 32), ("sor", 20)):
        free0, s = scene(n)
        free1, _ = scene(n, offset=0.5 / n)
        assert np.count_nonzero(free0 != free1) > 0
        prev = solve(free0, s, tol=1e-8, method=method)
        cold = solve(free1, s, tol=1e-6, method=method)
        warm = solve(free1, s, initial=prev.h, tol=1e-6, method=method)
        assert cold.converged and warm.converged
        assert warm.iterations < cold.iterations, method
        assert np.all(warm.h[~free1] == 0.0)
        tight = solve(free1, s, initial=prev.h, tol=1e-11, method=method)
        np.testing.assert_allclose(tight.h, direct_solve(free1, s), atol=1e-9 * tight.h.max())


def test_initial_values_off_free_set_are_ignored():
    free, s = scene(16)
    ref = solve(free, s, tol=1e-10)
    junk = ref.h + 5.0 * (~free)
    out = solve(free, s, initial=junk, tol=1e-10)
    assert out.iterations == 0
    assert np.all(out.h[~free] == 0.0)


def test_max_iter_returns_unconverged_without_raising():
    free, s = scene()
    for method, device in BACKENDS:
        out = solve(free, s, tol=1e-12, max_iter=2, method=method, device=device)
        assert not out.converged and out.iterations == 2
        assert np.isfinite(out.residual) and np.all(np.isfinite(out.h))
    zero = solve(free, s, max_iter=0, method="sor")
    assert zero.iterations == 0 and zero.residual == pytest.approx(1.0)


def test_zero_forcing_gives_zero_and_auto_alias():
    free, s = scene(12)
    out = solve(free, s, forcing=0.0, initial=np.ones(free.shape))
    assert out.converged and np.all(out.h == 0.0)
    assert solve(free, s, method="auto").method == "multigrid"
    assert solve(free, s, method="auto", device="cpu").method == "torch"


def test_custom_omega_and_single_cell():
    free, s = scene(16)
    a = solve(free, s, tol=1e-10, method="sor", omega=1.5)
    b = solve(free, s, tol=1e-10, method="sor")
    assert a.converged and b.converged and a.iterations != b.iterations
    np.testing.assert_allclose(a.h, b.h, atol=1e-9 * b.h.max())
    one = np.zeros((3, 3, 3), dtype=bool)
    one[1, 1, 1] = True
    out = solve(one, 0.1, forcing=-2.0, tol=1e-12)
    assert out.h[1, 1, 1] == pytest.approx(2.0 * 0.01 / 6.0)


def test_errors():
    free, s = scene(8)
    with pytest.raises(UnknownOptionError, match="multigrid"):
        solve(free, s, method="jacobi")
    assert set(METHODS) >= {"multigrid", "sor", "torch", "auto"}
    with pytest.raises(InvalidInputError, match="bool"):
        solve(free.astype(np.uint8), s)
    with pytest.raises(InvalidInputError, match="3-D"):
        solve(free[0], s)
    with pytest.raises(InvalidInputError, match="non-empty"):
        solve(np.zeros((0, 3, 3), dtype=bool), s)
    with pytest.raises(EmptyFreeSpaceError):
        solve(np.zeros((4, 4, 4), dtype=bool), s)
    for bad in (0.0, -0.1, np.nan, "x"):
        with pytest.raises(InvalidParameterError, match="spacing"):
            solve(free, bad)
    with pytest.raises(InvalidParameterError, match="tol"):
        solve(free, s, tol=0.0)
    with pytest.raises(InvalidParameterError, match="max_iter"):
        solve(free, s, max_iter=-1)
    with pytest.raises(InvalidInputError, match="non-finite"):
        solve(free, s, forcing=np.nan)
    f = -np.ones(free.shape)
    f[0, 0, 0] = np.inf
    with pytest.raises(InvalidInputError, match="forcing"):
        solve(free, s, forcing=f)
    with pytest.raises(InvalidInputError, match="forcing must have shape"):
        solve(free, s, forcing=np.ones((2, 2, 2)))
    with pytest.raises(InvalidInputError, match="initial must have"):
        solve(free, s, initial=np.zeros((2, 2, 2)))
    bad_init = np.zeros(free.shape)
    bad_init[1, 1, 1] = np.nan
    for method, device in BACKENDS:
        with pytest.raises(InvalidInputError, match="initial contains 1 non-finite"):
            solve(free, s, initial=bad_init, method=method, device=device)
        with pytest.raises(InvalidParameterError, match="omega"):
            solve(free, s, omega=2.0, method=method, device=device)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)),
    density=st.floats(0.3, 1.0),
    seed=st.integers(0, 2**31 - 1),
    method=st.sampled_from(["multigrid", "sor"]),
)
def test_property_random_masks(shape, density, seed, method):
    rng = np.random.default_rng(seed)
    free = rng.random(shape) < density
    if not free.any():
        free.flat[rng.integers(free.size)] = True
    tol = 1e-9
    out = solve(free, 0.02, tol=tol, method=method)
    assert np.all(np.isfinite(out.h))
    assert np.all(out.h[~free] == 0.0)
    assert np.all(out.h >= 0.0)
    if out.converged:
        assert out.residual <= tol
        assert residual_rel(out.h, free, 0.02, -1.0) <= 1.01 * tol
        ref = direct_solve(free, 0.02)
        assert np.max(np.abs(out.h - ref)) <= 1e-6 * np.max(ref)


# --- windowed (local) warm update -------------------------------------------------------------


def two_spheres(n=56, shift=0.0, radius=0.07):
    """Unit box, border blocked, two small spheres; the first one moved by ``shift`` [m] in x."""
    s = 1.0 / n
    c = (np.arange(n) + 0.5) * s
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    occ = (x - 0.3 - shift) ** 2 + (y - 0.5) ** 2 + (z - 0.45) ** 2 < radius**2
    occ |= (x - 0.7) ** 2 + (y - 0.4) ** 2 + (z - 0.6) ** 2 < radius**2
    free = ~occ
    free[[0, -1]] = False
    free[:, [0, -1]] = False
    free[:, :, [0, -1]] = False
    return free, s


@pytest.fixture
def windows(monkeypatch):
    """Switch the windowed update on (off by default: see ``local.ENABLED``)."""
    from psf_gym.poisson import local

    monkeypatch.setattr(local, "ENABLED", True)


@pytest.fixture
def local_spy(record_calls, windows):
    """Records every outcome of the windowed update (None = it did not apply)."""
    from psf_gym.poisson import local

    return record_calls(local, "try_local")


def test_local_update_off_by_default(record_calls):
    """The default warm path is the global one, even at a tolerance the windows accept."""
    from psf_gym.poisson import local

    spy = record_calls(local, "try_local")
    free0, s = two_spheres()
    free1, _ = two_spheres(shift=0.5 / 56)
    prev = solve(free0, s, tol=1e-8)
    out = solve(free1, s, initial=prev.h, tol=1e-2)
    assert spy == [None] and out.converged


def check_warm(out, free, s, ref, tol):
    assert np.all(out.h[~free] == 0.0) and np.all(out.h >= 0.0)
    rel = residual_rel(out.h, free, s, -1.0)
    assert out.residual == pytest.approx(rel, rel=1e-6, abs=1e-14)
    assert out.converged and rel <= tol
    # Error ~ residual / smallest eigenvalue: 1e-3 at tol 1e-4 (the brief), ~tol / 3 above.
    assert np.max(np.abs(out.h - ref)) <= max(1e-3, tol / 3.0) * np.max(ref)


@pytest.mark.parametrize("tol", [1e-4, 1e-2])
def test_local_update_matches_full_solve(local_spy, tol, monkeypatch):
    from psf_gym.poisson import local

    free0, s = two_spheres()
    free1, _ = two_spheres(shift=0.5 / 56)
    prev = solve(free0, s, tol=1e-8)
    ref = solve(free1, s, tol=1e-10).h  # cold: full multigrid, no warm state used
    if tol < local.MIN_TOL:
        solve(free0, s, initial=prev.h, tol=1e-8)
        local_spy.clear()
        check_warm(solve(free1, s, initial=prev.h, tol=tol), free1, s, ref, tol)
        assert local_spy == []  # too tight for the windows: the composite update runs instead
        monkeypatch.setattr(local, "MIN_TOL", 0.0)  # still exercise windows + fallback
    solve(free0, s, initial=prev.h, tol=1e-8)  # cached mask = free0 again
    local_spy.clear()
    out = solve(free1, s, initial=prev.h, tol=tol)
    check_warm(out, free1, s, ref, tol)
    assert len(local_spy) == 1 and local_spy[0] is not None and local_spy[0].windows == 1
    if tol >= 1e-2:  # loose enough for the windows + one coarse correction alone
        assert local_spy[0].done and out.iterations == local_spy[0].iterations


@pytest.mark.parametrize("windows_at_any_tol", [False, True])
def test_local_update_blocked_cells_zeroed_and_nonnegative(windows_at_any_tol, monkeypatch,
                                                           windows):
    from psf_gym.poisson import local

    if windows_at_any_tol:
        monkeypatch.setattr(local, "MIN_TOL", 0.0)
    free0, s = two_spheres()
    prev = solve(free0, s, tol=1e-8)
    free1 = free0.copy()
    free1[10:14, 20:24, 20:24] = False  # a new obstacle where h was large
    out = solve(free1, s, initial=prev.h, tol=1e-4)
    check_warm(out, free1, s, solve(free1, s, tol=1e-10).h, 1e-4)
    assert np.all(out.h[10:14, 20:24, 20:24] == 0.0)


def test_local_update_falls_back_for_large_change(local_spy, monkeypatch):
    from psf_gym.poisson import local

    monkeypatch.setattr(local, "MIN_TOL", 0.0)  # the windowed update, not the composite one
    free0, s = two_spheres(radius=0.07)
    free1, _ = two_spheres(radius=0.3)  # most of the grid changes state
    prev = solve(free0, s, tol=1e-8)
    local_spy.clear()
    out = solve(free1, s, initial=prev.h, tol=1e-6)
    assert local_spy == [None]
    ref = solve(free1, s, tol=1e-10).h
    check_warm(out, free1, s, ref, 1e-6)


@pytest.mark.parametrize("windows_at_any_tol", [False, True])
def test_local_update_sequence_of_moves(windows_at_any_tol, monkeypatch, windows):
    from psf_gym.poisson import local

    if windows_at_any_tol:
        monkeypatch.setattr(local, "MIN_TOL", 0.0)
    n = 48
    free, s = two_spheres(n)
    h = solve(free, s, tol=1e-6).h
    for step in range(1, 21):
        free, _ = two_spheres(n, shift=0.3 * step / n)
        out = solve(free, s, initial=h, tol=1e-4)
        assert out.converged and np.all(out.h[~free] == 0.0) and np.all(out.h >= 0.0)
        assert residual_rel(out.h, free, s, -1.0) <= 1e-4
        h = out.h
    ref = solve(free, s, tol=1e-10).h
    assert np.max(np.abs(h - ref)) <= 1e-3 * np.max(ref)


def test_unrelated_initial_still_correct():
    free0, s = two_spheres()
    free1, _ = two_spheres(shift=1.0 / 56)
    solve(free0, s, tol=1e-8)  # cache: free0
    ref = solve(free1, s, tol=1e-10).h
    rng = np.random.default_rng(0)
    for initial in (np.zeros(free1.shape), rng.random(free1.shape), -ref):
        solve(free0, s, tol=1e-8)
        out = solve(free1, s, initial=initial, tol=1e-6)
        assert out.converged and out.residual <= 1e-6
        assert out.residual == pytest.approx(residual_rel(out.h, free1, s, -1.0), rel=1e-6)
        assert np.all(out.h[~free1] == 0.0)
        assert np.max(np.abs(out.h - ref)) <= 1e-5 * np.max(ref)


def test_window_boxes_cover_margin_and_merge():
    from psf_gym.poisson.local import BLOCK, window_boxes

    shape = (60, 50, 40)
    idx = np.array([[5, 5, 5], [6, 7, 5], [50, 40, 30]])
    boxes = window_boxes(idx, shape, margin=3)
    assert len(boxes) == 2
    for lo, hi in boxes:
        size = hi - lo
        assert np.all(lo >= 0) and np.all(hi <= shape)
        assert np.all((size % BLOCK == 0) | (size == np.asarray(shape)))
    for c in idx:  # every changed cell with its margin (clipped) is inside one box
        assert any(np.all(lo <= np.maximum(c - 3, 0)) and np.all(np.minimum(c + 4, shape) <= hi)
                   for lo, hi in boxes)
    merged = window_boxes(np.array([[5, 5, 5], [12, 5, 5]]), shape, margin=3)
    assert len(merged) == 1
    assert window_boxes(np.zeros((0, 3), dtype=np.int64), shape) == []


def test_thread_setting():
    from psf_gym.poisson import get_threads, set_threads
    from psf_gym.poisson._threads import thread_mode

    old = thread_mode()
    with pytest.raises(InvalidParameterError, match="threads"):
        set_threads(0)
    set_threads(1)
    assert get_threads() == 1
    set_threads(old)


# --- split (red-black contiguous) finest level -----------------------------------------------


def _natural_and_split(shape, seed):
    """A random masked problem loaded into a natural Level and its SplitFine twin."""
    from psf_gym.poisson.hierarchy import Level
    from psf_gym.poisson.split_level import SplitFine

    rng = np.random.default_rng(seed)
    free = rng.random(shape) < 0.8
    nat = Level(shape, 0.05)
    nat.parallel = False
    from psf_gym.poisson import _stencil as stn

    stn.load_mask(nat.m, free)
    spl = SplitFine(shape)
    spl.spacing = 0.05
    spl.load_mask(free)
    x0 = rng.normal(size=shape)
    stn.load_padded(nat.x, x0, nat.m)
    assert spl.load(spl.x, x0) == 0
    b0 = rng.normal(size=shape)
    stn.load_padded(nat.b, b0, nat.m)
    spl.load(spl.b, b0)
    return free, nat, spl


def _split_to_natural(spl):
    out = np.empty(spl.shape)
    spl.store(out)
    return out


@pytest.mark.parametrize("shape", [(9, 12, 11), (16, 15, 14), (5, 4, 1), (7, 6, 2)])
@pytest.mark.parametrize("parallel", [False, True])
def test_split_kernels_match_natural_layout(shape, parallel):
    """Same sweeps (bitwise), residual/restriction and prolongation as the natural kernels."""
    from psf_gym.poisson import _split_io as sp_
    from psf_gym.poisson import _stencil as stn
    from psf_gym.poisson.hierarchy import Level

    free, nat, spl = _natural_and_split(shape, seed=sum(shape))
    spl.parallel = parallel
    np.testing.assert_array_equal(_split_to_natural(spl), nat.x[1:-1, 1:-1, 1:-1])
    for const, bc in ((True, -1.3), (False, 0.0)):
        nat_b = stn.dummy_rhs() if const else nat.b
        spl_b = np.zeros((1, 1, 1, 1)) if const else spl.b
        for _ in range(2):
            nat.sweep(nat_b, bc, const, 1.15)
        spl.sweep(spl_b, bc, const, 1.15, 2)  # fused when serial
        np.testing.assert_array_equal(_split_to_natural(spl), nat.x[1:-1, 1:-1, 1:-1])
        cshape = tuple((n + 1) // 2 for n in shape)
        coarse_a, coarse_b = Level(cshape, 0.1, coarse=True), Level(cshape, 0.1, coarse=True)
        for c in (coarse_a, coarse_b):
            c.m[1:-1, 1:-1, 1:-1] = 1
        r2_nat = nat.restrict_residual(nat_b, bc, const, coarse_a)
        r2_spl = spl.restrict_residual(spl_b, bc, const, coarse_b)
        assert r2_spl == pytest.approx(r2_nat, rel=1e-12)
        np.testing.assert_allclose(coarse_b.b, coarse_a.b, rtol=1e-12, atol=1e-12)
        assert spl.residual_norm2(spl_b, bc, const) == pytest.approx(r2_nat, rel=1e-12)
        ec = np.random.default_rng(1).normal(size=coarse_a.x.shape)
        coarse_a.x[...] = ec
        coarse_b.x[...] = ec
        nat.add_prolonged(coarse_a)
        spl.add_prolonged(coarse_b)
        np.testing.assert_array_equal(_split_to_natural(spl), nat.x[1:-1, 1:-1, 1:-1])
    # Blocked cells hold 0 throughout; the ghost entries of the split arrays too.
    assert np.all(_split_to_natural(spl)[~free] == 0.0)
    assert np.all(spl.x[spl.m == 0] == 0.0)
    # Local Gauss-Seidel around changed cells: the split twin of the natural kernel.
    from psf_gym.poisson._warm import relax_around

    idx = np.argwhere(np.ones(shape, bool))[:: max(1, free.size // 7)] + 1
    relax_around(nat.x, nat.m, nat.b, 0.0, False, nat.s2, idx, len(idx))
    sp_.relax_around(spl.x, spl.m, spl.b, 0.0, False, spl.s2, idx, len(idx))
    np.testing.assert_array_equal(_split_to_natural(spl), nat.x[1:-1, 1:-1, 1:-1])


def test_split_load_counts_non_finite_and_clamps():
    from psf_gym.poisson.split_level import SplitFine

    free = np.ones((4, 5, 7), bool)
    free[1, 2, 3] = False
    spl = SplitFine(free.shape)
    spl.load_mask(free)
    src = np.arange(free.size, dtype=float).reshape(free.shape) - 10.0
    src[0, 0, 6] = np.nan
    src[1, 2, 3] = np.inf  # on a blocked cell: stored as 0, still counted (as natural)
    assert spl.load(spl.x, src, lo=0.0) == 2
    out = _split_to_natural(spl)
    expect = np.where(free, np.maximum(np.nan_to_num(src, nan=0.0, posinf=0.0), 0.0), 0.0)
    np.testing.assert_array_equal(out, expect)


def _split_reference(src, free, lo):
    """Split arrays (2, n0+2, n1+2, ceil(n2/2)+1) of a natural array, written with numpy:
    even k at E[k // 2], odd k at O[k // 2 + 1]; non-finite -> 0, clamp at lo, mask, ghosts 0."""
    n0, n1, n2 = src.shape
    nh = (n2 + 1) // 2
    v = np.where(np.isfinite(src), src, 0.0)
    v = np.where(free, np.maximum(v, lo), 0.0)
    out = np.zeros((2, n0 + 2, n1 + 2, nh + 1))
    out[0, 1:-1, 1:-1, : (n2 + 1) // 2] = v[:, :, 0::2]
    out[1, 1:-1, 1:-1, 1 : n2 // 2 + 1] = v[:, :, 1::2]
    return out


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shape=st.tuples(st.integers(1, 7), st.integers(1, 7), st.integers(1, 12)),
       seed=st.integers(0, 2**31 - 1), clamp=st.booleans())
def test_split_load_and_store_match_a_numpy_reference(shape, seed, clamp):
    from psf_gym.poisson import _split_io as sio
    from psf_gym.poisson.split_level import SplitFine

    rng = np.random.default_rng(seed)
    free = rng.random(shape) < 0.7
    src = rng.normal(size=shape)
    src[rng.random(shape) < 0.1] = 0.0
    src[rng.random(shape) < 0.1] = np.nan
    src[rng.random(shape) < 0.05] = -np.inf
    spl = SplitFine(shape)
    spl.load_mask(free)
    spl.x[...] = 9.0  # every entry the load owns must be written
    lo = 0.0 if clamp else -np.inf
    bad = sio.load(spl.x, src, spl.m, lo)
    assert bad == np.count_nonzero(~np.isfinite(src))
    want = _split_reference(src, free, lo)
    ghosts = np.zeros(spl.x.shape, bool)  # E[nh] and O[0] of each row are never written
    ghosts[0, :, :, -1] = ghosts[1, :, :, 0] = True
    ghosts[:, [0, -1]] = ghosts[:, :, [0, -1]] = True
    np.testing.assert_array_equal(spl.x[~ghosts], want[~ghosts])
    counted = SplitFine(shape)
    counted.load_mask(free)
    counts = np.zeros(shape[0], np.int64)
    assert sio.load_counting(counted.x, src, counted.m, counts) == bad
    np.testing.assert_array_equal(counted.x[~ghosts], _split_reference(src, free, -np.inf)[
        ~ghosts])
    # The rule: free now and <= 0 before, or blocked now and > 0 (or NaN) before.
    was_free = ~(src <= 0.0)
    assert counts.sum() == np.count_nonzero(free != was_free)
    x = rng.normal(size=spl.x.shape)
    out = np.full(shape, np.nan)
    sio.store(out, x)
    expect = np.empty(shape)
    expect[:, :, 0::2] = x[0, 1:-1, 1:-1, : (shape[2] + 1) // 2]
    expect[:, :, 1::2] = x[1, 1:-1, 1:-1, 1 : shape[2] // 2 + 1]
    np.testing.assert_array_equal(out, expect)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shape=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)),
       seed=st.integers(0, 2**31 - 1))
def test_split_load_counting_finds_what_find_changed_finds(shape, seed):
    from psf_gym.poisson import _split_io as sio
    from psf_gym.poisson import _stencil as stc
    from psf_gym.poisson._warm import find_changed
    from psf_gym.poisson.split_level import SplitFine

    rng = np.random.default_rng(seed)
    free = rng.random(shape) < 0.7
    old = rng.random(shape) < 0.7  # the mask the warm start was solved on
    src = np.where(old, rng.random(shape) + 0.1, 0.0)
    src[rng.random(shape) < 0.1] = np.nan
    spl = SplitFine(shape)
    spl.load_mask(free)
    ref = SplitFine(shape)
    ref.load_mask(free)
    counts = np.full(shape[0], -1, dtype=np.int64)
    bad = sio.load_counting(spl.x, src, spl.m, counts)
    assert bad == ref.load(ref.x, src) == np.count_nonzero(np.isnan(src))
    np.testing.assert_array_equal(spl.x, ref.x)
    m = np.zeros(tuple(n + 2 for n in shape), np.uint8)
    stc.load_mask(m, free)
    expect = np.empty((free.size, 3), np.int64)
    n = find_changed(src, m, expect)
    assert counts.sum() == n
    got = np.full((n, 3), -7, dtype=np.int64)
    sio.gather_changed(src, spl.m, counts, got)
    np.testing.assert_array_equal(got, expect[:n])  # same cells, same order


@settings(max_examples=40, deadline=None)
@given(shape=st.tuples(st.integers(1, 12), st.integers(1, 12), st.integers(1, 17)),
       seed=st.integers(0, 2**31 - 1), rate=st.sampled_from([0.0, 0.002, 0.05, 0.5]))
def test_parallel_mask_diff_lists_the_reference_cells_in_order(shape, seed, rate):
    from psf_gym.poisson._composite import diff_mask_par
    from psf_gym.poisson._warm import diff_mask

    rng = np.random.default_rng(seed)
    old = rng.random(shape) < 0.7
    new = old ^ (rng.random(shape) < rate)  # (planes of any size: word tails included)
    ref = np.full((new.size, 3), -1, dtype=np.int64)
    n = diff_mask(new, old, ref)
    got = np.full_like(ref, -1)
    assert diff_mask_par(new, old, got) == n
    np.testing.assert_array_equal(got[:n], ref[:n])
    if n:  # too many for the output: the count, and nothing stored
        small = np.full((n - 1, 3), -1, dtype=np.int64)
        assert diff_mask_par(new, old, small) == n
        assert (small == -1).all()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shape=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 12)),
       seed=st.integers(0, 2**31 - 1))
def test_hierarchy_patch_keeps_the_split_mask_current(shape, seed):
    from psf_gym.poisson._composite import diff_mask_par
    from psf_gym.poisson.hierarchy import Hierarchy
    from psf_gym.poisson.split_level import SplitFine

    rng = np.random.default_rng(seed)
    free0 = rng.random(shape) < 0.8
    free0.flat[0] = True
    free1 = free0 ^ (rng.random(shape) < 0.1)
    free1.flat[0] = True
    hier = Hierarchy(shape)
    hier.build(free0, 0.1)
    hier.split_fine()  # a valid split mask of free0, patched below instead of reloaded
    idx = np.empty((free0.size, 3), dtype=np.int64)
    count = int(diff_mask_par(free1, free0, idx))
    hier.patch(free1, idx, count)
    hier.build(free1, 0.1)
    fresh = SplitFine(shape)
    fresh.load_mask(free1)
    np.testing.assert_array_equal(hier.split_fine().m, fresh.m)


def test_thread_auto_mode(monkeypatch):
    import numba

    from psf_gym.poisson import _threads, get_threads, set_threads

    old = _threads.thread_mode()
    try:
        set_threads("auto")
        cores = min(len(os.sched_getaffinity(0)), numba.config.NUMBA_NUM_THREADS)
        monkeypatch.setattr(_threads, "RECHECK_S", 0.0)  # every call reads the load
        monkeypatch.setattr(_threads, "others_load", lambda: None)  # the 1-minute rule
        monkeypatch.setattr(_threads, "own_load", lambda: 0.0)  # an idle process (see below)
        monkeypatch.setattr(_threads, "_load", lambda: (0.2, 1))
        assert get_threads() == cores
        monkeypatch.setattr(_threads, "_load", lambda: (0.2, cores + 1))
        assert get_threads() == 1
        monkeypatch.setattr(_threads, "_load", lambda: (cores + 0.1, 1))
        assert get_threads() == 1
        monkeypatch.undo()
        with pytest.raises(InvalidParameterError, match="auto"):
            set_threads("many")
        free, s = scene(12)
        for n in (1, numba.config.NUMBA_NUM_THREADS):
            set_threads(n)
            assert get_threads() == n
            assert solve(free, s, tol=1e-8).converged
    finally:
        set_threads(old)


def test_thread_auto_mode_uses_the_other_processes_recent_cpu_time(monkeypatch):
    """A neighbour that stopped is forgotten in seconds, not after the 1-minute average."""
    import math
    import types

    import numba

    from psf_gym.poisson import _threads, get_threads, set_threads

    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", max(2, numba.config.NUMBA_NUM_THREADS))
    monkeypatch.setattr(_threads.os, "sched_getaffinity", lambda pid: {0, 1})
    clock = {"wall": 500.0, "cpu": 10.0, "busy": 1000.0}
    monkeypatch.setattr(_threads, "time", types.SimpleNamespace(
        monotonic=lambda: clock["wall"], process_time=lambda: clock["cpu"]))
    monkeypatch.setattr(_threads, "_busy", lambda: clock["busy"])
    monkeypatch.setattr(_threads, "_others", {"wall": None, "busy": 0.0, "cpu": 0.0,
                                              "avg": None})
    monkeypatch.setattr(_threads, "RECHECK_S", 0.0)
    # The 1-minute average still shows a neighbour that has just exited.
    monkeypatch.setattr(_threads, "_load", lambda: (1.9, 1))
    monkeypatch.setattr(_threads, "own_load", lambda: 0.0)

    def tick(dt, own, others):  # dt seconds with this process and the others busy
        clock["wall"] += dt
        clock["cpu"] += own * dt
        clock["busy"] += (own + others) * dt

    old = _threads.thread_mode()
    try:
        set_threads("auto")
        assert get_threads() == 1  # no history yet: the 1-minute rule (1.9 > 0.5)
        tick(0.1, 1.0, 0.0)
        assert _threads.others_load() is None  # shorter than OTHERS_WINDOW: still none
        tick(0.2, 1.0, 0.0)
        assert _threads.others_load() == pytest.approx(0.0, abs=1e-9)
        assert get_threads() == 2  # the others were idle: both cores at once
        tick(1.0, 0.5, 2.0)  # a neighbour keeps both cores busy for a second
        expect = 2.0 * (1.0 - math.exp(-1.0 / _threads.OTHERS_TAU))
        assert _threads.others_load() == pytest.approx(expect, rel=1e-9)
        for _ in range(20):
            tick(1.0, 0.5, 2.0)
        assert get_threads() == 1
        for _ in range(30):  # it stops: back to both cores within ~OTHERS_TAU·ln(3) s
            tick(1.0, 1.0, 0.0)
        assert get_threads() == 2
        reads = []
        monkeypatch.setattr(_threads, "_busy", lambda: reads.append(1) or clock["busy"])
        clock["wall"] += 0.5 * _threads.OTHERS_WINDOW
        assert _threads.others_load() is not None and not reads  # within a window: no read
        monkeypatch.setattr(_threads, "_busy", lambda: None)  # unreadable: 1-minute rule
        clock["wall"] += _threads.OTHERS_WINDOW
        assert _threads.others_load() is None and get_threads() == 1
    finally:
        set_threads(old)


def test_thread_auto_mode_rereads_the_load_only_after_recheck_interval(monkeypatch):
    import types

    import numba

    from psf_gym.poisson import _threads, get_threads, set_threads

    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", max(2, numba.config.NUMBA_NUM_THREADS))
    monkeypatch.setattr(_threads.os, "sched_getaffinity", lambda pid: {0, 1})
    clock = {"wall": 1000.0}
    monkeypatch.setattr(_threads, "time", types.SimpleNamespace(
        monotonic=lambda: clock["wall"], process_time=lambda: 0.0))
    monkeypatch.setattr(_threads, "own_load", lambda: 0.0)
    monkeypatch.setattr(_threads, "others_load", lambda: None)
    reads = []

    def load(value):
        def read():
            reads.append(value)
            return value
        return read

    old = _threads.thread_mode()
    try:
        set_threads("auto")
        monkeypatch.setattr(_threads, "_load", load((0.1, 1)))
        assert get_threads() == 2 and len(reads) == 1
        monkeypatch.setattr(_threads, "_load", load((5.0, 9)))  # a busy neighbour starts
        clock["wall"] += 0.5 * _threads.RECHECK_S
        assert get_threads() == 2 and len(reads) == 1  # within the interval: reused
        clock["wall"] += _threads.RECHECK_S
        assert get_threads() == 1 and len(reads) == 2  # after it: read again
        set_threads("auto")  # setting the mode forgets the resolved count
        monkeypatch.setattr(_threads, "_load", load((0.1, 1)))
        assert get_threads() == 2 and len(reads) == 3
    finally:
        set_threads(old)


def test_thread_auto_mode_discounts_this_process_own_load(monkeypatch):
    """A process that keeps the cores busy itself keeps them; a busy neighbour does not."""
    import math
    import types

    import numba

    from psf_gym.poisson import _threads, get_threads, set_threads

    # Two cores whatever this machine has: the rule is about the core count, not the host.
    cores = 2
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", max(cores,
                                                               numba.config.NUMBA_NUM_THREADS))
    monkeypatch.setattr(_threads.os, "sched_getaffinity", lambda pid: {0, 1})
    clock = {"wall": 1000.0, "cpu": 50.0}
    fake = types.SimpleNamespace(monotonic=lambda: clock["wall"],
                                 process_time=lambda: clock["cpu"])
    monkeypatch.setattr(_threads, "time", fake)
    monkeypatch.setattr(_threads, "_own", {"wall": None, "cpu": 0.0, "avg": 0.0})
    monkeypatch.setattr(_threads, "RECHECK_S", 0.0)
    monkeypatch.setattr(_threads, "others_load", lambda: None)  # (no short history)
    old = _threads.thread_mode()
    try:
        set_threads("auto")
        assert _threads.own_load() == 0.0  # first call: nothing known yet
        for _ in range(24):  # two minutes on every core, in 5 s steps
            clock["wall"] += 5.0
            clock["cpu"] += 5.0 * cores
            _threads.own_load()
        expect = cores * (1.0 - math.exp(-120.0 / _threads.LOAD_TAU))
        assert _threads.own_load() == pytest.approx(expect, rel=1e-9)
        # The kernel's average then shows about that much: it is this process, not others.
        monkeypatch.setattr(_threads, "_load", lambda: (expect + 0.2, 1))
        assert get_threads() == cores
        # A neighbour as busy as this process (another xdist worker, one core each): one.
        monkeypatch.setattr(_threads, "_load", lambda: (expect + 1.0, 1))
        assert get_threads() == 1
        monkeypatch.setattr(_threads, "_load", lambda: (expect + 0.2, 1))
        # The same load average with this process idle for two minutes: someone else's.
        for _ in range(24):
            clock["wall"] += 5.0
            _threads.own_load()
        assert _threads.own_load() < 0.3
        assert get_threads() == 1
    finally:
        set_threads(old)


@pytest.mark.parametrize("forcing", ["const", "array"])
def test_split_and_natural_fine_level_solve_alike(monkeypatch, forcing):
    """The split-layout finest level changes the loops, not the iteration (float64 cycles)."""
    from psf_gym.poisson import mixed, multigrid

    monkeypatch.setattr(mixed, "ENABLED", False)  # mixed precision: tests/test_poisson_mixed.py
    free0, s = scene(26)
    free1, _ = scene(26, offset=0.5 / 26)
    f = -1.0 if forcing == "const" else -1.0 - np.random.default_rng(0).random(free0.shape)
    outs = {}
    for split in (True, False):
        monkeypatch.setattr(multigrid, "SPLIT_FINE", split)
        cold = solve(free0, s, forcing=f, tol=1e-9)
        warm = solve(free1, s, forcing=f, tol=1e-6, initial=cold.h)
        outs[split] = (cold, warm)
    for a, b in zip(outs[True], outs[False], strict=True):
        assert a.converged and b.converged and a.iterations == b.iterations
        np.testing.assert_allclose(a.h, b.h, rtol=0, atol=1e-10 * b.h.max())
        assert a.residual == pytest.approx(b.residual, rel=1e-6)
        assert a.residual == pytest.approx(residual_rel(a.h, free0 if a is outs[True][0]
                                                        else free1, s, f), rel=1e-6)
