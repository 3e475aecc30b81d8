"""Validation of the arguments shared by every Poisson backend."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from psf_gym.errors import (
    EmptyFreeSpaceError,
    InvalidInputError,
    InvalidParameterError,
    check_finite,
)
from psf_gym.poisson.result import PoissonResult


class Problem(NamedTuple):
    """A validated Dirichlet problem ``Δh = f`` on the free cells, h = 0 elsewhere.

    Attributes:
        free: (nx, ny, nz) C-contiguous bool mask.
        spacing: Cell size [m].
        forcing: (nx, ny, nz) float64 array, or None when the forcing is the constant ``fconst``.
        fconst: Constant forcing [1/m^2·unit of h] (0.0 when ``forcing`` is an array).
        initial: (nx, ny, nz) array (finiteness checked by the backend while loading) or None.
        nfree: Number of free cells.
        fnorm: ``||f||_2`` over the free cells (the residual's normalizer).
        tol: Relative residual target.
        max_iter: Iteration cap, or None for the backend default.
        resume: ``initial`` came as a :class:`~psf_gym.poisson.result.PoissonResult` (its
            ``h``): the multigrid backend may continue from its own iterate of that solve.
        out: Where a backend may store its answer (:meth:`answer`): ``(full, at, view)``,
            ``view`` = the (nx, ny, nz) box of the C-contiguous float64 array ``full`` at
            offset ``at`` (3,) int64 (a cropped solve, :mod:`._crop`), or None.
    """

    free: np.ndarray
    spacing: float
    forcing: np.ndarray | None
    fconst: float
    initial: np.ndarray | None
    nfree: int
    fnorm: float
    tol: float
    max_iter: int | None
    resume: bool = False
    out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.free.shape

    def answer(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, dst, at)``: the (nx, ny, nz) answer array ``h`` and where a kernel that
        stores at an offset writes it (``h`` is the box of ``dst`` at ``at``): :attr:`out`,
        else a fresh C-contiguous array with ``dst = h`` and a zero offset."""
        if self.out is not None:
            full, at, view = self.out
            return view, full, at
        h = np.empty(self.shape)
        return h, h, np.zeros(3, dtype=np.int64)


def validate(free, spacing, forcing, initial, tol, max_iter) -> Problem:
    """Check and normalize the arguments of :func:`psf_gym.poisson.solve`.

    Raises:
        InvalidInputError: ``free`` is not a 3-D bool array with at least one cell, or
            ``forcing``/``initial`` have the wrong shape or hold NaN/inf.
        EmptyFreeSpaceError: ``free`` has no True cell.
        InvalidParameterError: ``spacing`` or ``tol`` is not a finite positive number, or
            ``max_iter`` is not a positive integer.
    """
    if not isinstance(free, np.ndarray) or free.dtype != np.bool_:
        got = free.dtype if isinstance(free, np.ndarray) else type(free).__name__
        raise InvalidInputError(f"free must be a numpy bool array (True = free cell), got {got}")
    if free.ndim != 3 or min(free.shape) < 1:
        raise InvalidInputError(
            f"free must be a non-empty 3-D array (nx, ny, nz), got shape {free.shape}"
        )
    free = np.ascontiguousarray(free)
    nfree = int(np.count_nonzero(free))
    if nfree == 0:
        raise EmptyFreeSpaceError(
            "free has no free cell: the Poisson problem needs at least one True cell "
            "(is the buffer radius too large for the workspace?)"
        )
    spacing = _positive("spacing", spacing, "cell size [m]")
    tol = _positive("tol", tol, "relative residual")
    if max_iter is not None:
        is_int = isinstance(max_iter, (int, np.integer)) and not isinstance(max_iter, bool)
        if not is_int or max_iter < 0:
            raise InvalidParameterError(
                f"max_iter must be a non-negative int or None, got {max_iter!r}"
            )
        max_iter = int(max_iter)
    if np.ndim(forcing) == 0:
        fconst = float(check_finite("forcing", forcing))
        farr = None
        fnorm = abs(fconst) * math.sqrt(nfree)
    else:
        farr = np.ascontiguousarray(check_finite("forcing", forcing, shape=free.shape))
        fconst = 0.0
        fnorm = math.sqrt(float(np.sum(np.square(farr, where=free, out=np.zeros_like(farr)))))
    resume = isinstance(initial, PoissonResult)
    if resume:
        initial = initial.h
    if initial is not None:
        if not hasattr(initial, "shape") or tuple(initial.shape) != free.shape:
            got = getattr(initial, "shape", type(initial).__name__)
            raise InvalidInputError(f"initial must have the grid's shape {free.shape}, got {got}")
        initial = np.ascontiguousarray(initial, dtype=np.float64)
    return Problem(free, spacing, farr, fconst, initial, nfree, fnorm, tol, max_iter,
                   resume)


def _positive(name: str, value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(
            f"{name} must be a positive number ({what}), got {value!r}"
        ) from exc
    if not math.isfinite(v) or v <= 0.0:
        raise InvalidParameterError(f"{name} must be a finite number > 0 ({what}), got {value!r}")
    return v


def worse_than_none(rel: float) -> bool:
    """Whether a warm start with relative residual ``rel`` is worse than none.

    Worse than ``h = 0``, whose relative residual is exactly 1, or not even finite: a finite
    ``initial`` beyond ~1e34 overflows a float32 Laplacian, beyond ~1e154 a float64 squared
    norm. Every backend drops such a start (it would only cost cycles, or stop the solve as
    diverged) and starts from 0.
    """
    return not rel <= 1.0


def bad_initial_error(count: int) -> InvalidInputError:
    """The error raised when a backend finds non-finite warm-start values."""
    return InvalidInputError(f"initial contains {count} non-finite value(s) (NaN or inf)")
