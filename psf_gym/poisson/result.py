"""Result object returned by every Poisson backend."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class PoissonResult(NamedTuple):
    """Outcome of :func:`psf_gym.poisson.solve`.

    Attributes:
        h: (nx, ny, nz) float64 solution; exactly 0 on every non-free cell.
        residual: Relative residual ``||Δh - f||_2 / ||f||_2`` over the free cells, computed
            for the returned ``h`` (7-point stencil, Dirichlet 0 off the free set).
        iterations: Work units done: multigrid cycles (the full-multigrid start of a cold
            solve counts as one), or red-black SOR sweeps.
        method: Name of the backend that ran (``"multigrid"``, ``"sor"`` or ``"torch"``).
        converged: Whether ``residual <= tol`` was reached within ``max_iter``.
        time: Wall time of the solve [s], validation included.
    """

    h: np.ndarray
    residual: float
    iterations: int
    method: str
    converged: bool
    time: float
