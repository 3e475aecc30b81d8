"""The Poisson Safety Function as a C¹ field: value, gradient and ∂h/∂t at arbitrary points.

Interpolation is the tensor-product quadratic B-spline quasi-interpolant with the cell
samples as coefficients: ``h(y) = Σ_c h_c Π_a B2(u_a - c_a)`` with ``u`` the continuous index
of ``y`` (cell centre ``c`` <-> ``u = c``) and cells outside the grid counted as 0. Why this
kernel: its weights are nonnegative and sum to one (values stay inside the sample range, so
``h >= 0`` samples never give a negative value, and a positive value needs a positive
sample), the field is C¹ everywhere with an exact analytic gradient, and only the 27 cells
whose centres are within 1.5 cells per axis contribute — the smallest support of any C¹
tensor spline, which keeps the buffering margin (:func:`psf_gym.buffer.discretization_margin`)
at ``1.5·√3`` cells. It reproduces affine functions exactly and shifts a quadratic
``Σ_a k_a x_a²`` by the constant ``Σ_a k_a s²/4``.

Outside the grid box the value and gradient are exactly 0 whenever the boundary layer of
cells is 0 (always the case with ``buffer(..., border=True)``); otherwise the spline decays
C¹ to 0 within one cell beyond the face.

The compiled kernels live in :mod:`psf_gym._field_kernels`: ``evaluate``/``query`` run its
fast path ``_fast_range`` (which :mod:`psf_gym.filter.fused` inlines too), bit for bit equal
to the reference kernel ``_eval_range``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

# _eval_range is the reference kernel (tests, benchmarks); re-exported from here.
from psf_gym._field_kernels import (
    _copy_checked,
    _difference,
    _difference_bounds,
    _eval_range,  # noqa: F401
    _fast_parallel,
    _fast_serial,
    _nonfinite_count,
)
from psf_gym.errors import GridError, InvalidInputError, InvalidParameterError, check_finite
from psf_gym.field_bounds import BlockBounds
from psf_gym.grid import VoxelGrid
from psf_gym.poisson._threads import kernel_threads

__all__ = ["FOOTPRINT_CELLS", "FieldQuery", "SafetyFunction"]

#: Footprint radius of the interpolant in cells: a value at ``y`` only depends on cells whose
#: centre is within 1.5 cells of ``y`` on every axis.
FOOTPRINT_CELLS = 1.5 * math.sqrt(3.0)


class FieldQuery(NamedTuple):
    """Field at N points: ``value`` (N,), ``gradient`` (N, 3) [1/m · h], ``dhdt`` (N,) [1/s · h]."""

    value: np.ndarray
    gradient: np.ndarray
    dhdt: np.ndarray


_NO_RATE = np.empty(0)  # evaluate() asks for no rate: the fast kernel then writes none


def _max_abs(a: np.ndarray) -> float:
    return float(np.max(np.abs(a))) if a.size else 0.0


class SafetyFunction:
    """C¹ safety function ``h`` on a voxel grid, with ∂h/∂t from successive solves.

    Args:
        grid: The voxel grid ``h`` lives on.
        h: Cell samples (nx, ny, nz), e.g. :func:`psf_gym.poisson.solve` output.
        t: Time stamp of ``h`` [s].

    Attributes:
        parallel_min_points: Batches at least this large run on all numba threads. The
            default keeps robot-sized batches (~1000 points) on one thread: on 2 idle cores
            threads halve the median time, but on a contended machine (parallel training
            envs) a parallel launch can wait milliseconds for a preempted thread.

    Raises:
        GridError: If ``h`` does not have the grid's shape.
        InvalidInputError: If ``h`` or ``t`` is not finite.
    """

    parallel_min_points: int = 4096

    def __init__(self, grid: VoxelGrid, h, t: float = 0.0) -> None:
        if not isinstance(grid, VoxelGrid):
            raise GridError(f"grid must be a psf_gym.VoxelGrid, got {type(grid).__name__}")
        self._grid = grid
        self._inv = 1.0 / grid.spacing
        self.reset(h, t)

    def _coefficients(self, name: str, h) -> np.ndarray:
        arr = self._grid.check_array(name, h)
        out = np.array(check_finite(name, arr), dtype=np.float64, order="C", copy=True)
        out.setflags(write=False)
        return out

    def reset(self, h, t: float = 0.0) -> None:
        """Replace ``h`` without differencing (∂h/∂t becomes 0), e.g. at an episode start."""
        self._h = self._coefficients("h", h)
        self._t = float(check_finite("t", t, shape=()))
        self._zeros: np.ndarray | None = None
        self._hold(self._h, 0.0)
        self._bounds: dict[str, float | BlockBounds] = {}

    def _hold(self, prev: np.ndarray, dt_inv: float) -> None:
        # ∂h/∂t samples are (h - prev) * dt_inv, formed where a kernel reads them (see
        # psf_gym._field_kernels): prev = h with dt_inv = 0 is the zero rate.
        self._prev, self._dt_inv = prev, float(dt_inv)
        self._rate: np.ndarray | None = None  # dhdt_field, made on request

    def update(self, h_new, t: float, *, copy: bool = True) -> None:
        """Advance to a new solve ``h_new`` at time ``t`` [s] > the current ``t``.

        ∂h/∂t becomes ``(h_new - h) / (t - t_prev)``, interpolated with the same spline.
        Passing the current samples themselves (``h_new is psf.h``: the free set did not
        change, so neither did the solve) sets ∂h/∂t to 0 and keeps the cached bounds.

        Args:
            h_new: (nx, ny, nz) new samples.
            t: Time stamp [s].
            copy: False hands ``h_new`` over without a copy: it must then be a C-contiguous,
                writeable float64 array owning its memory, which the field marks read-only
                and keeps (the caller must not write to it afterwards).

        Raises:
            InvalidParameterError: If ``t`` does not increase, or ``copy=False`` with an
                array that cannot be handed over.
            InvalidInputError: If ``h_new`` has a non-finite value.
        """
        tn = self._next_time(t)
        if h_new is self._h:
            self._hold(self._h, 0.0)
            self._t = tn
            self._bounds["rate"] = 0.0
            return
        if copy:
            src = np.ascontiguousarray(self._grid.check_array("h_new", h_new, dtype=np.float64))
            h = np.empty_like(self._h)
            with kernel_threads():  # (all cores only while the machine is otherwise idle)
                bad = _copy_checked(src, h)
        else:
            h = self._grid.check_array("h_new", h_new)
            if not (h.dtype == np.float64 and h.flags.c_contiguous and h.flags.writeable
                    and h.flags.owndata):
                raise InvalidParameterError(
                    "update(copy=False) needs a C-contiguous, writeable float64 array that "
                    f"owns its memory; got dtype {h.dtype}, flags {h.flags}; use copy=True")
            with kernel_threads():
                bad = _nonfinite_count(h)
        if bad:
            raise InvalidInputError(f"h_new contains {bad} non-finite value(s) (NaN or inf)")
        self._replace(h, tn)

    def advance(self, t: float, produce, out: np.ndarray | None = None) -> None:
        """:meth:`update` with samples that ``produce`` writes straight into the field.

        Args:
            t: Time stamp [s], > the current one.
            produce: ``produce(h) -> int`` fills the (nx, ny, nz) float64 array ``h`` with
                the new samples and returns the number of non-finite values among them, e.g.
                ``partial(psf_gym.interior.extend_interior_into, h_solve, free, layers)``
                (one pass where :meth:`update` would take the extension's output and copy
                it).
            out: The array ``produce`` writes (default: a fresh one), e.g. a fresh solve
                that ``produce`` completes in place
                (:func:`psf_gym.interior.extend_interior_in_place`): a C-contiguous,
                writeable float64 array of the grid's shape that owns its memory, which the
                field marks read-only and keeps (the caller must not write to it
                afterwards). ``produce``'s count then stands for the whole array: it must
                know every value it did not write to be finite.

        Raises:
            InvalidParameterError: If ``t`` does not increase or ``out`` cannot be handed
                over.
            InvalidInputError: If ``produce`` reports non-finite samples.
        """
        tn = self._next_time(t)
        if out is None:
            h = np.empty_like(self._h)
        else:
            h = self._grid.check_array("out", out)
            if not (h.dtype == np.float64 and h.flags.c_contiguous and h.flags.writeable
                    and h.flags.owndata):
                raise InvalidParameterError(
                    "advance(out=...) needs a C-contiguous, writeable float64 array that "
                    f"owns its memory; got dtype {h.dtype}, flags {h.flags}")
        bad = int(produce(h))
        if bad:
            raise InvalidInputError(f"the new samples contain {bad} non-finite value(s)")
        self._replace(h, tn)

    def _replace(self, h: np.ndarray, t: float) -> None:
        h.setflags(write=False)
        self._hold(self._h, 1.0 / (t - self._t))
        self._h, self._t, self._bounds = h, t, {}

    def _next_time(self, t) -> float:
        tn = float(check_finite("t", t, shape=()))
        if not tn > self._t:
            raise InvalidParameterError(
                f"update time must increase: got t={tn} s, current t={self._t} s"
            )
        return tn

    @property
    def grid(self) -> VoxelGrid:
        """The voxel grid."""
        return self._grid

    @property
    def h(self) -> np.ndarray:
        """Current samples (nx, ny, nz), read-only."""
        return self._h

    @property
    def dhdt_field(self) -> np.ndarray:
        """Current ∂h/∂t samples (nx, ny, nz) [1/s], read-only: ``(h - h_prev) / (t -
        t_prev)`` (made on first access; the queries form the samples they need)."""
        if self._rate is None:
            if self._dt_inv == 0.0:
                if self._zeros is None:
                    self._zeros = np.zeros_like(self._h)
                    self._zeros.setflags(write=False)
                rate = self._zeros
            else:
                rate = np.empty_like(self._h)
                with kernel_threads():
                    _difference(self._h, self._prev, self._dt_inv, rate)
                rate.setflags(write=False)
            self._rate = rate
        return self._rate

    @property
    def t(self) -> float:
        """Time stamp of the current ``h`` [s]."""
        return self._t

    @property
    def footprint_radius(self) -> float:
        """Radius [m] around ``y`` that holds every cell centre the value at ``y`` uses."""
        return FOOTPRINT_CELLS * self._grid.spacing

    def _run(self, points, with_rate: bool):
        pts = points
        if not (isinstance(pts, np.ndarray) and pts.dtype == np.float64 and pts.ndim == 2
                and pts.shape[1] == 3 and pts.flags.c_contiguous):
            pts = np.ascontiguousarray(check_finite("points", points, shape=(-1, 3)))
        n = pts.shape[0]
        val, grad = np.empty(n), np.empty((n, 3))
        rate = np.empty(n) if with_rate else _NO_RATE
        kernel = _fast_parallel if n >= self.parallel_min_points else _fast_serial
        # The kernel checks finiteness itself, saving a pass over the points in the hot path.
        bad = kernel(self._h, self._prev, self._dt_inv, with_rate, self._grid.lower, self._inv,
                     pts, val, grad, rate)
        if bad:
            raise InvalidInputError(
                f"points contains non-finite values (NaN or inf) in {bad} row(s); every "
                "coordinate must be finite [m]"
            )
        return val, grad, rate

    def evaluate(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Value (N,) and gradient (N, 3) [per m] at world points (N, 3) [m]."""
        val, grad, _ = self._run(points, False)
        return val, grad

    #: Bound [m/s] on the normal speed of the zero level set (moving obstacles). When > 0,
    #: :meth:`query` reports ``min(∂h/∂t, -boundary_speed·|∇h|)``: a boundary closing in at
    #: speed c lowers h near it at the rate ``c·|∇h|``, whatever the finite-difference
    #: estimate of ∂h/∂t (one solve behind) says. It is the worst case a CBF must expect.
    boundary_speed: float = 0.0

    def query(self, points) -> FieldQuery:
        """Value, gradient and ∂h/∂t at world points (N, 3) [m] in one pass."""
        val, grad, rate = self._run(points, True)
        if self.boundary_speed > 0.0:
            worst = -self.boundary_speed * np.sqrt(np.einsum("ij,ij->i", grad, grad))
            np.minimum(rate, worst, out=rate)
        return FieldQuery(val, grad, rate)

    def gradient_bound(self) -> float:
        """Upper bound on ``|∇h|`` [per m] over all space, from the coefficients.

        Each partial derivative of the spline is a convex combination of first differences
        of the (zero-padded) coefficients along that axis, so ``|∂_a h| <= max|Δ_a h| / s``.
        """
        if "grad" not in self._bounds:
            self._difference_bounds()
        return self._bounds["grad"]

    def hessian_bound(self) -> float:
        """Upper bound [per m²] on the spectral norm of the Hessian, i.e. a Lipschitz
        constant of ``∇h`` over all space.

        ``∂_aa h`` is a convex combination of second differences along ``a`` and ``∂_ab h``
        of mixed differences, so the Frobenius norm of the bounds bounds the Hessian norm.
        """
        if "hess" not in self._bounds:
            self._difference_bounds()
        return self._bounds["hess"]

    def _difference_bounds(self) -> None:
        # One compiled pass gives both bounds: the filter asks for them after every update.
        d = _difference_bounds(np.pad(self._h, 2))
        self._bounds["grad"] = math.sqrt(float(d[:3] @ d[:3])) * self._inv
        self._bounds["hess"] = math.sqrt(float(d[3:6] @ d[3:6]) + 2.0 * float(d[6:] @ d[6:]))
        self._bounds["hess"] *= self._inv**2

    def local_bounds(self, points, radius) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on |∇h| [per m] and the Hessian norm [per m²] over boxes (N,) around points.

        Args:
            points: (N, 3) box centres [m].
            radius: (N,) box half-widths [m] (per axis, so they also bound Euclidean balls).

        Returns:
            (gradient_bound (N,), hessian_bound (N,)), each valid on its whole box and never
            above :meth:`gradient_bound` / :meth:`hessian_bound` (see :mod:`psf_gym.field_bounds`;
            the block cache lives until the next :meth:`update` or :meth:`reset`).
        """
        grad, hess, wide = self.block_bounds().box_bounds(points, radius)
        if wide.any():
            grad[wide], hess[wide] = self.gradient_bound(), self.hessian_bound()
        return grad, hess

    def block_bounds(self) -> BlockBounds:
        """The block cache behind :meth:`local_bounds` (created on first use, dropped by
        :meth:`update`/:meth:`reset`); compiled callers read it via ``kernel_arrays``."""
        cache = self._bounds.get("blocks")
        if cache is None:
            cache = self._bounds["blocks"] = BlockBounds(self._h, self._grid.lower,
                                                         self._grid.spacing)
        return cache

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, float]:
        """(h, previous samples, 1 / (t - t_prev) [1/s] (0: zero rate), grid lower corner
        (3,) [m], 1/spacing [1/m]): what the compiled evaluations ``_eval_range`` and
        ``_fast_range`` (same arguments, same results; see :mod:`psf_gym._field_kernels`)
        read, for kernels that fuse the query. Both arrays are read-only and replaced, never
        written, by :meth:`update`, :meth:`advance` and :meth:`reset`."""
        return self._h, self._prev, self._dt_inv, self._grid.lower, self._inv

    def dhdt_bound(self) -> float:
        """Upper bound on ``|∂h/∂t|`` [per s] over all space: the largest rate sample."""
        if "rate" not in self._bounds:
            self._bounds["rate"] = _max_abs(self.dhdt_field)
        return self._bounds["rate"]
