"""From obstacles to a Poisson Safety Function: occupancy → ε-buffer → Poisson → field.

:class:`PSFPipeline` owns the grid, the buffer radius and the current
:class:`~psf_gym.field.SafetyFunction`, and rebuilds it from analytic shapes (exact
inflation) or from a point cloud (distance-transform buffer). It knows nothing of
simulators, so the same pipeline runs on a real arm fed by a depth camera.

Warm tolerance. The filter's guarantees rest only on the h it is handed, never on how well
h solves the Poisson equation: (i) Theorem 1 needs h <= 0 on every blocked cell, which every
iterate has (the solver holds blocked cells at 0, the interior extension makes them
negative), so h(y) > 0 still puts a free cell within the interpolation footprint of y;
(ii) the sampled-data margin (``filter/margin.py``, checked by ``filter/certify.py``) uses
the value and gradient of this h at the samples and gradient/Hessian bounds computed from
this h's own differences (``field_bounds.py``); (iii) in moving scenes the wrapper sets
``boundary_speed > 0``, so ∂h/∂t enters as ``min(finite difference, -boundary_speed·|∇h|)
<= 0``: solve error in the finite difference can only make a row stricter, while safety
over the hold period comes from the motion allowance in the inflation. A loose
``warm_tol`` therefore changes how good the field is (gradient direction, where the h₀
level lies), not whether a certified step is safe. ``benchmarks/bench_wrapper.py`` reports
the step time and the error against a tight solve per tolerance.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from contextlib import nullcontext
from functools import partial
from typing import NamedTuple

import numpy as np

from psf_gym._mask_diff import masks_equal
from psf_gym.buffer import buffer, discretization_margin
from psf_gym.errors import EmptyFreeSpaceError, InvalidParameterError, UnknownOptionError
from psf_gym.field import SafetyFunction
from psf_gym.grid import VoxelGrid
from psf_gym.interior import extend_interior, extend_interior_in_place
from psf_gym.layer_labels import LayerLabels
from psf_gym.poisson import solve
from psf_gym.poisson._crop import outside_left_unset
from psf_gym.shape_cache import ShapeCache

Border = bool | Sequence[bool]


class BuildTimes(NamedTuple):
    """Wall time of each stage of one PSF build [ms]."""

    occupancy: float
    buffer: float
    poisson: float
    field: float
    iterations: int
    residual: float

    @property
    def total(self) -> float:
        return self.occupancy + self.buffer + self.poisson + self.field


def _border_faces(border: Border) -> tuple[bool, ...]:
    if isinstance(border, bool | np.bool_):
        return (bool(border),) * 6
    faces = tuple(bool(b) for b in border)
    if len(faces) != 6:
        raise InvalidParameterError(
            f"border must be a bool or 6 bools (-x,+x,-y,+y,-z,+z), got {len(faces)} values"
        )
    return faces


def border_free_mask(grid: VoxelGrid, radius: float, border: Border) -> np.ndarray:
    """Cells whose centre is at least ``radius`` [m] from every obstacle face of the grid.

    Args:
        grid: The voxel grid.
        radius: Buffer radius [m].
        border: Which grid faces are obstacles (a bool or 6 bools: -x,+x,-y,+y,-z,+z).

    Returns:
        Boolean array of the grid's shape.
    """
    faces = _border_faces(border)
    masks = []
    for axis in range(3):
        c = grid.lower[axis] + (np.arange(grid.shape[axis]) + 0.5) * grid.spacing
        ok = np.ones(grid.shape[axis], dtype=bool)
        if faces[2 * axis]:
            ok &= c - grid.lower[axis] >= radius
        if faces[2 * axis + 1]:
            ok &= grid.upper[axis] - c >= radius
        masks.append(ok)
    return masks[0][:, None, None] & masks[1][None, :, None] & masks[2][None, None, :]


class PSFPipeline:
    """Builds and warm-updates the PSF of a scene.

    Args:
        grid: Voxel grid of the workspace.
        clearance: Distance [m] that every point with ``h > 0`` must keep from obstacles:
            the samples' certified coverage radius, plus any motion allowance.
        border: Which grid faces are obstacles (see :func:`border_free_mask`).
        method: Poisson method for cold solves (``"multigrid"``, ``"sor"``, ``"torch"``).
        tol: Relative residual of a cold solve, in (0, 1).
        warm_tol: Relative residual of a warm update, in (0, 1). No certificate depends on
            it (see the module docstring); it sets how closely the per-step field tracks the
            exact solve. In the dynamic scene at 100³ the default 1e-4 costs 2 warm cycles
            per step, 3e-3 (the windowed local update's threshold; ``PSFSafetyWrapper``'s
            default) and 1e-2 one (``benchmarks/bench_wrapper.py``).
        forcing: Poisson forcing f < 0.
        interior_layers: Occupied cell layers given negative values (see
            :mod:`psf_gym.interior`) so that ∇h inside the buffer points back to free space;
            0 (default) keeps the solver's zeros. Scenes with moving obstacles need it
            (``PSFSafetyWrapper`` uses :data:`~psf_gym.interior.INTERIOR_LAYERS` there).
        skip_unchanged: When a warm build's free mask equals the previous one and that solve
            converged, reuse its h (∂h/∂t = 0, the field's cached bounds kept): the solve
            would return it unchanged.
    """

    def __init__(
        self,
        grid: VoxelGrid,
        clearance: float,
        *,
        border: Border = True,
        method: str = "multigrid",
        tol: float = 1e-6,
        warm_tol: float = 1e-4,
        forcing: float = -1.0,
        interior_layers: int = 0,
        skip_unchanged: bool = True,
    ) -> None:
        if not np.isfinite(clearance) or clearance < 0:
            raise InvalidParameterError(
                f"clearance must be a finite value >= 0 [m], got {clearance}"
            )
        self.grid = grid
        self.clearance = float(clearance)
        self.margin = discretization_margin(grid.spacing)
        self.border = _border_faces(border)
        for name, value in (("tol", tol), ("warm_tol", warm_tol)):
            if not 0.0 < value < 1.0:
                raise InvalidParameterError(
                    f"{name} must be a relative residual in (0, 1), got {value}")
        self.method, self.tol, self.warm_tol, self.forcing = method, tol, warm_tol, forcing
        if int(interior_layers) != interior_layers or not 0 <= interior_layers <= 100:
            raise InvalidParameterError(
                f"interior_layers must be an integer in [0, 100], got {interior_layers}")
        self.interior_layers = int(interior_layers)
        self.psf: SafetyFunction | None = None
        self.free: np.ndarray | None = None
        self._result = None  # its PoissonResult
        self._met_tol, self._residual = float("inf"), float("nan")
        self.skip_unchanged = bool(skip_unchanged)
        self._border_mask: dict[float, np.ndarray] = {}
        self._shapes = ShapeCache()
        self._labels = LayerLabels()  # the interior's labels, updated where the mask changes

    @property
    def radius(self) -> float:
        """Inflation applied to obstacles [m]: clearance plus the interpolation margin."""
        return self.clearance + self.margin

    def _border(self, radius: float) -> np.ndarray:
        mask = self._border_mask.get(radius)
        if mask is None:
            mask = self._border_mask[radius] = border_free_mask(self.grid, radius, self.border)
        return mask

    def build_from_shapes(self, shapes: Sequence, t: float = 0.0, extra: float = 0.0) -> BuildTimes:
        """Rebuild the PSF from analytic obstacle shapes at time ``t`` [s].

        Each shape is inflated by :attr:`radius` + ``extra`` [m] while it is rasterized, so
        the Pontryagin difference costs nothing beyond the rasterization.
        """
        radius = self.radius + float(extra)
        t0 = time.perf_counter()
        # (The shapes that did not move since the last build reuse their occupancy.)
        occ = self._shapes.rasterize(self.grid, shapes, radius)
        t1 = time.perf_counter()
        free = np.greater(self._border(radius), occ)  # border & ~occ, in one pass
        t2 = time.perf_counter()
        return self._solve(free, t, t0, t1, t2)

    def build_from_points(
        self, points: np.ndarray, t: float = 0.0, extra: float = 0.0
    ) -> BuildTimes:
        """Rebuild the PSF from an obstacle point cloud (N, 3) [m] at time ``t`` [s].

        Occupied cells are treated as solid cubes and buffered with the exact Euclidean
        distance transform.
        """
        radius = self.radius + float(extra)
        t0 = time.perf_counter()
        occ = self.grid.rasterize_points(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        t1 = time.perf_counter()
        free = buffer(occ, self.grid.spacing, radius, border=self.border, occupancy_kind="cells")
        t2 = time.perf_counter()
        return self._solve(free, t, t0, t1, t2)

    def build(self, source: str, data, t: float = 0.0, extra: float = 0.0) -> BuildTimes:
        """Dispatch on ``source``: ``"geometry"`` (shapes) or ``"depth"`` (points)."""
        if source == "geometry":
            return self.build_from_shapes(data, t, extra)
        if source == "depth":
            return self.build_from_points(data, t, extra)
        raise UnknownOptionError("occupancy source", source, ("geometry", "depth"))

    def _solve(self, free: np.ndarray, t: float, t0: float, t1: float, t2: float) -> BuildTimes:
        if not free.any():
            raise EmptyFreeSpaceError(
                f"no free cell is left after inflating obstacles by {self.radius:.3f} m; "
                "use a smaller eps, a finer resolution or fewer obstacles"
            )
        warm = self.psf is not None
        if (warm and self.skip_unchanged and self._met_tol <= self.warm_tol
                and masks_equal(free, self.free)):
            # Same free set and forcing, h already within warm_tol: a solve would return it.
            self.psf.update(self.psf.h, t)
            t3 = time.perf_counter()
            return BuildTimes((t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, 0.0, 0,
                              self._residual)
        # A warm build writes the graded interior over every occupied cell of the answer
        # (below): the cropped solve need not zero the cells outside its box first.
        with outside_left_unset() if warm and self.interior_layers else nullcontext():
            res = solve(
                free,
                self.grid.spacing,
                forcing=self.forcing,
                # (The result, not just its h: the solver may continue from its own iterate.)
                initial=self._result if warm else None,
                tol=self.warm_tol if warm else self.tol,
                method=self.method,
            )
        t3 = time.perf_counter()
        self._result = res
        self._residual = float(res.residual)
        self._met_tol = self.warm_tol if warm else self.tol
        if not res.converged:
            self._met_tol = float("inf")
        if warm and self.interior_layers:
            # The solve's fresh h becomes the field's new samples, the extension written over
            # its occupied cells only (∂h/∂t needs no pass: the field keeps the previous
            # samples). It is still the next warm start: a warm start's occupied cells are
            # ignored, and the solver continues from its own iterate (the free cells' values,
            # unchanged here).
            self.psf.advance(t, partial(extend_interior_in_place, free=free,
                                        layers=self.interior_layers, labels=self._labels),
                             out=res.h)
        elif warm:
            self.psf.update(res.h, t)  # (a copy: res.h is the next warm start)
        else:
            h = (extend_interior(res.h, free, self.interior_layers, labels=self._labels)
                 if self.interior_layers else res.h)
            self.psf = SafetyFunction(self.grid, h, t=t)
        self.free = free
        t4 = time.perf_counter()
        ms = 1e3
        return BuildTimes(
            (t1 - t0) * ms, (t2 - t1) * ms, (t3 - t2) * ms, (t4 - t3) * ms,
            int(res.iterations), float(res.residual),
        )

    @property
    def solution(self) -> np.ndarray | None:
        """The last solve's h (nx, ny, nz): the field's samples on the free cells, 0 on the
        occupied ones (the interior extension undone); None before the first build."""
        if self.psf is None:
            return None
        return np.where(self.free, self.psf.h, 0.0)

    def reset(self) -> None:
        """Forget the current PSF so the next build is a cold solve."""
        self.psf = None
        self.free = None
        self._result = None
        self._shapes.reset()
        self._labels.reset()
        self._met_tol, self._residual = float("inf"), float("nan")
