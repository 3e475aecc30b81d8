"""Local gradient and Hessian bounds of a spline PSF around each sample, for the margin.

The sampled-data margin needs M_h (a Lipschitz constant of ∇h) and L_h (a bound on |∇h|)
only on the points a sample can reach in one hold period, i.e. the box of half-width ρ_i
around it; the global bounds are dominated by the steepest cells of the whole grid. The
bounds themselves come from :mod:`psf_gym.field_bounds` (block cache of difference maxima,
owned by the field so that it lives exactly as long as one solve).
"""

from __future__ import annotations

import math

import numpy as np

from psf_gym.errors import FilterError
from psf_gym.field_bounds import BlockBounds


def supports_local_bounds(psf) -> bool:
    """Whether ``psf`` has ``local_bounds`` or exposes its spline coefficients and grid."""
    if callable(getattr(psf, "local_bounds", None)):
        return True
    grid = getattr(psf, "grid", None)
    h = getattr(psf, "h", None)
    return (isinstance(h, np.ndarray) and h.ndim == 3 and hasattr(grid, "lower")
            and hasattr(grid, "spacing"))


def local_field_bounds(psf, points: np.ndarray, radius: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on |∇h| and on the Hessian's spectral norm over boxes around points.

    Args:
        psf: :class:`~psf_gym.field.SafetyFunction` (or a field exposing ``h`` and ``grid``).
        points: (N, 3) box centres [m].
        radius: (N,) box half-widths ρ (per axis, so also Euclidean balls of radius ρ) [m].

    Returns:
        (gradient_bound (N,) [h/m], hessian_bound (N,) [h/m²]); each is at most the field's
        global bound and valid for every point within ρ_i of points[i] on every axis.
    """
    fn = getattr(psf, "local_bounds", None)
    if callable(fn):
        return fn(points, radius)
    grid = psf.grid
    grad, hess, wide = BlockBounds(psf.h, grid.lower, grid.spacing).box_bounds(points, radius)
    if wide.any():
        grad[wide], hess[wide] = psf.gradient_bound(), psf.hessian_bound()
    return grad, hess


def uses_local_bounds(params, psf) -> bool:
    """Whether a filter with ``params`` (FilterParams) takes per-sample local bounds of
    ``psf``: with dt, without M_h/L_h overrides, for a field that supports them."""
    return (params.dt is not None and params.hessian_bound is None
            and params.gradient_bound is None and supports_local_bounds(psf))


def global_bounds(params, psf) -> tuple[float, float, float]:
    """Scalar (M_h [h/m²], L_h [h/m], L_t [h/(m s)]): the overrides in ``params``, else the
    field's global bounds (L_h = inf and L_t = 0 when the field has none).

    Raises:
        FilterError: With dt set, no M_h override and a field without ``hessian_bound()``.
    """
    hess = params.hessian_bound
    if hess is None and params.dt is not None:
        fn = getattr(psf, "hessian_bound", None)
        if fn is None:
            raise FilterError("dt is set but the field has no hessian_bound(); pass "
                              "hessian_bound=... to SafetyFilter")
        hess = float(fn())
    grad = params.gradient_bound
    if grad is None:
        fn = getattr(psf, "gradient_bound", None)
        grad = float(fn()) if fn is not None else math.inf
    return float(hess or 0.0), grad, dhdt_lipschitz(params, psf)


def dhdt_lipschitz(params, psf) -> float:
    """L_t [h/(m s)]: the override, else ``psf.dhdt_gradient_bound()`` (0 if absent or when
    the rows ignore ∂h/∂t)."""
    lip = params.dhdt_lipschitz
    if lip is None:
        fn = getattr(psf, "dhdt_gradient_bound", None)
        lip = float(fn()) if (fn is not None and params.time_derivative != "ignore") else 0.0
    return lip
