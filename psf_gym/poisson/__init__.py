"""Poisson solves for Poisson Safety Functions: ``Δh = f`` on a voxel free set, h = 0 off it.

One entry point, :func:`solve`, over three backends: geometric multigrid (numba, the default),
red-black SOR (numba, the paper's method) and a torch backend (CUDA when available). The solver
knows nothing of geometry: it takes a boolean ``free`` mask. The numba kernels run on
:func:`get_threads` threads (default ``"auto"``: every core while the machine is otherwise
idle, one thread when it is oversubscribed; see ``_threads``).
"""

from __future__ import annotations

import time
from functools import partial

import numpy as np

from psf_gym.errors import UnknownOptionError
from psf_gym.poisson._problem import validate
from psf_gym.poisson._threads import get_threads, kernel_threads, set_threads
from psf_gym.poisson.result import PoissonResult

METHODS = ("multigrid", "sor", "torch", "auto")
"""Valid ``method`` names; ``"auto"`` = ``"torch"`` when a ``device`` is given, else multigrid."""

__all__ = ["METHODS", "PoissonResult", "get_threads", "set_threads", "solve"]


def solve(
    free: np.ndarray,
    spacing: float,
    forcing: float | np.ndarray = -1.0,
    initial: np.ndarray | PoissonResult | None = None,
    tol: float = 1e-6,
    method: str = "multigrid",
    max_iter: int | None = None,
    omega: float | None = None,
    device=None,
) -> PoissonResult:
    """Solve the discrete Dirichlet problem ``Δh = f`` on the free cells.

    The 7-point Laplacian with cell size ``spacing`` is applied on the free cells; every
    non-free cell and every (ghost) cell outside the grid holds ``h = 0``. With ``f < 0`` on the
    free set (the PSF case) the solution is > 0 on every free cell (discrete maximum
    principle: every free component borders a Dirichlet cell). Any finite forcing is accepted;
    the solution then has no sign guarantee. Multigrid runs on the bounding box of the free
    cells when that box is at most 85% of the grid (:mod:`psf_gym.poisson._crop`; e.g. a
    workspace whose faces the ε-buffer blocks): every cell outside it is blocked, so it is the
    same discrete problem, and the answer comes back on the whole grid.

    Args:
        free: (nx, ny, nz) bool mask, True = free cell (unknown).
        spacing: Cell size [m] (cubic voxels).
        forcing: Constant or (nx, ny, nz) array ``f`` [unit of h / m^2]; values on non-free cells
            are ignored. Must be finite.
        initial: Optional (nx, ny, nz) warm start (e.g. the previous solve's ``h``); its values
            on non-free cells are ignored. Must be finite. With multigrid and constant forcing
            the solver diffs ``free`` against the mask of its previous solve of this shape (or
            of this box; thread-local state): it patches the multigrid hierarchy around a
            small change and over-relaxes a shell around the changed cells before the global cycles
            (:mod:`psf_gym.poisson._shell`); two opt-in variants work in windows around them
            (:mod:`psf_gym.poisson.local`, :mod:`psf_gym.poisson.composite`, both off by
            default: slower than the global cycles after the shell). The reported residual
            is always recomputed over the whole grid, so any ``initial`` is safe; one worse
            than none (a relative residual above 1, that of ``h = 0``, or overflowing) is
            dropped and the solve starts from 0. A loose ``tol`` (>= 1e-3) runs the cycles
            on a float32 copy of ``initial`` (:func:`psf_gym.poisson.mixed.solve_loose`).
            ``initial`` may also be the :class:`PoissonResult` of an earlier solve (its
            ``h``): after a loose multigrid solve whose float32 iterate is still cached (no
            other multigrid solve of this shape ran on this thread since) the next loose
            warm solve starts from that iterate instead of reading ``h`` back, with the same
            result; so ``result.h`` must not have been written to in between.
        tol: Target relative residual ``||Δh - f||_2 / ||f||_2`` over the free cells.
        method: ``"multigrid"`` (default), ``"sor"``, ``"torch"`` or ``"auto"``.
        max_iter: Cap on multigrid cycles / SOR sweeps (None = backend default). When it is hit
            first the result has ``converged=False``; nothing is raised.
        omega: Relaxation factor in (0, 2): SOR over-relaxation (default: optimal for the
            box) or the multigrid smoother's (default 1.15, red-black SOR smoothing).
        device: torch device for ``method="torch"`` (default: CUDA if available, else CPU).

    Returns:
        PoissonResult(h, residual, iterations, method, converged, time).

    Raises:
        UnknownOptionError: ``method`` is not one of :data:`METHODS`.
        InvalidInputError: Malformed ``free``, ``forcing`` or ``initial`` (shape, dtype, NaN/inf).
        EmptyFreeSpaceError: ``free`` has no True cell.
        InvalidParameterError: ``spacing``, ``tol``, ``max_iter`` or ``omega`` out of range.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise UnknownOptionError("method", method, METHODS)
    if method == "auto":
        method = "torch" if device is not None else "multigrid"
    prob = validate(free, spacing, forcing, initial, tol, max_iter)
    if method == "multigrid":
        from psf_gym.poisson._crop import free_extent, solve_cropped
        from psf_gym.poisson.multigrid import solve_multigrid

        with kernel_threads():
            # (On the free cells' box: see _crop. Validation found a free cell.)
            h, res, it, ok = solve_cropped(prob, free_extent(prob.free),
                                           partial(solve_multigrid, omega=omega))
    elif method != "torch":
        with kernel_threads():
            h, res, it, ok = _solve_numba(prob, method, omega)
    else:
        from psf_gym.poisson.torch_backend import solve_torch

        h, res, it, ok = solve_torch(prob, omega=omega, device=device)
    return PoissonResult(h, float(res), int(it), method, bool(ok), time.perf_counter() - t0)


def _solve_numba(prob, method: str, omega: float | None):
    if method == "multigrid":
        from psf_gym.poisson.multigrid import solve_multigrid

        return solve_multigrid(prob, omega=omega)
    from psf_gym.poisson.sor import solve_sor

    return solve_sor(prob, omega=omega)
