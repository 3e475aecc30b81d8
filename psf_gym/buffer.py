"""Exact ε-buffering on voxels: the Pontryagin difference ``C ⊖ B_r`` of the free space.

The obstacle distance of every cell centre comes from an exact separable Euclidean
distance transform (Felzenszwalb & Huttenlocher, "Distance Transforms of Sampled
Functions", 2012): one lower envelope of parabolas per grid line and axis, compiled with
numba and parallel over lines (the kernels: :mod:`psf_gym._edt`). Two obstacle models:

* ``occupancy_kind="cells"``: each occupied cell is a solid cube. The distance is the exact
  Euclidean distance from the free centre to the union of cubes, at the cost of the point
  transform: per axis the cube gap is ``max(|Δ| - 1/2, 0)`` cells, and on integer ``Δ`` that
  equals ``min(δ0(Δ), (Δ - 1/2)², (Δ + 1/2)²)``, so each 1D pass takes the minimum of the
  input and the envelope queried half a cell to either side.
* ``occupancy_kind="points"``: the obstacles are the occupied cells' centres (this is
  :func:`scipy.ndimage.distance_transform_edt` of the complement).

A border face counts as an obstacle plane lying on that face of the grid box.

:func:`buffer` only needs "clearance >= r", so for radii up to :data:`WINDOW_MAX_TAPS` cells it
replaces the y/z envelopes by a min-plus convolution over the taps ``|Δ| <= ceil(r/s) + 1``
(contiguous float32 SIMD loops, exact below that window, see :func:`_edt_window`): same result
as thresholding the exact transform, ~3x faster at 100^3 and r = 7.5 cells.

Guarantee (tested in ``tests/test_buffer.py``): :class:`psf_gym.field.SafetyFunction`
interpolates with a quadratic B-spline whose weights are nonnegative and vanish outside the
cells with centres within 1.5 cells per axis, so a positive value at ``y`` requires a free
cell centre ``c`` with ``|y - c| < discretization_margin(spacing) = 1.5·√3·spacing``. If every
free centre is ``>= r + margin`` from every obstacle, then ``dist(y, obstacle) >= r``
(triangle inequality). Hence buffer with ``safety_radius(r, spacing)``:
``buffer(occ, s, safety_radius(r, s))`` for voxel data (``"cells"`` covers any obstacle
inside an occupied cell, e.g. ``grid.rasterize_points(cloud)``), or for shapes
:func:`buffer_shapes` which rasterizes with ``inflate = safety_radius(r, s)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba as nb
import numpy as np

from psf_gym._edt import _edt, _edt_window
from psf_gym.errors import (
    EmptyFreeSpaceError,
    InvalidInputError,
    InvalidParameterError,
    UnknownOptionError,
    check_finite,
)
from psf_gym.field import FOOTPRINT_CELLS
from psf_gym.geometry import Shape
from psf_gym.poisson._threads import kernel_threads

__all__ = [
    "buffer",
    "buffer_shapes",
    "discretization_margin",
    "distance_transform",
    "safety_radius",
    "squared_edt",
]

_KINDS = ("cells", "points")
EXACT_TRY_TAPS = 16
"""Half-width [cells] of the windowed transform that exact queries try first: if its largest
value is below ``(w + 1/2)^2`` it is exact everywhere (else the envelope transform runs)."""
WINDOW_MAX_TAPS = 24
"""Largest half-width [cells] of the windowed transform used by :func:`buffer`; beyond it the
exact envelope transform is cheaper (the windowed passes cost ~2 x half-width per cell)."""


def discretization_margin(spacing: float) -> float:
    """Radius [m] of the SafetyFunction interpolation footprint: ``1.5·√3·spacing``."""
    s = _spacing(spacing)
    return FOOTPRINT_CELLS * s


def safety_radius(coverage_radius: float, spacing: float) -> float:
    """Buffer radius [m] that certifies clearance ``coverage_radius`` [m] >= 0 off the grid."""
    r = float(check_finite("coverage_radius", coverage_radius, shape=()))
    if r < 0.0:
        raise InvalidParameterError(f"coverage_radius must be >= 0 [m], got {r}")
    return r + discretization_margin(spacing)


def _spacing(spacing) -> float:
    s = float(check_finite("spacing", spacing, shape=()))
    if s <= 0.0:
        raise InvalidParameterError(f"spacing must be > 0 [m], got {s}")
    return s


def _exact_sq(occ: np.ndarray, cells: bool) -> np.ndarray:
    """Exact squared distance [cells^2] (float64), through the windowed transform if it can.

    :func:`_edt_window` is >= the exact value everywhere and equal to it wherever that is below
    ``(w + 1/2)^2``; so when all of its values are below that bound, it *is* the exact
    transform. Cluttered scenes pass (~4x faster than the envelopes); sparse ones pay the try.
    """
    w = EXACT_TRY_TAPS
    d = _edt_window(occ, cells, w)
    if float(d.max()) < (w + 0.5) ** 2:
        return d.astype(np.float64)
    return _edt(occ, cells)


@nb.njit(cache=True, inline="always")
def _face_sq(best, i, n, lo, hi):
    if lo:
        best = min(best, (i + 0.5) * (i + 0.5))
    if hi:
        g = n - 0.5 - i
        best = min(best, g * g)
    return best


@nb.njit(cache=True, parallel=True)
def _clearance_sq(d, faces):
    """Min of ``d`` and the squared border distances (cells^2) of the faces enabled in ``faces``."""
    nx, ny, nz = d.shape
    for i in nb.prange(nx):
        bi = _face_sq(np.inf, i, nx, faces[0], faces[1])
        for j in range(ny):
            bj = _face_sq(bi, j, ny, faces[2], faces[3])
            for k in range(nz):
                d[i, j, k] = min(d[i, j, k], _face_sq(bj, k, nz, faces[4], faces[5]))
    return d


@nb.njit(cache=True)
def _invert_within_border(occ, lo, hi):
    """``occ`` (a bool mask's uint8 view) becomes the free mask in place: ``not occ``, and 0
    on the first ``lo[a]`` and last ``hi[a]`` layers along each axis, in one pass (numpy's
    strided slice assignment of the k layers alone took 0.25 ms at 100^3, and a bool ``not``
    does not vectorize)."""
    nx, ny, nz = occ.shape
    keep = np.ones(nz, np.uint8)
    keep[:min(lo[2], nz)] = 0
    keep[max(nz - hi[2], 0):] = 0
    for i in range(nx):
        edge_i = i < lo[0] or i >= nx - hi[0]
        for j in range(ny):
            if edge_i or j < lo[1] or j >= ny - hi[1]:
                for k in range(nz):
                    occ[i, j, k] = 0
            else:
                for k in range(nz):
                    occ[i, j, k] = (occ[i, j, k] ^ 1) & keep[k]


@nb.njit(cache=True)
def _threshold(d, faces, spacing, radius, free):
    """free = clearance >= radius [m] (border planes included); returns max clearance^2.

    The clearance is formed as ``sqrt(c) * spacing`` exactly as in :func:`distance_transform`
    so both agree bit for bit.
    """
    nx, ny, nz = d.shape
    best = 0.0
    for i in range(nx):
        bi = _face_sq(np.inf, i, nx, faces[0], faces[1])
        for j in range(ny):
            bj = _face_sq(bi, j, ny, faces[2], faces[3])
            for k in range(nz):
                c = min(d[i, j, k], _face_sq(bj, k, nz, faces[4], faces[5]))
                free[i, j, k] = math.sqrt(c) * spacing >= radius
                best = max(best, c)
    return best


def _occupancy(occupancy) -> np.ndarray:
    occ = np.asarray(occupancy)
    if occ.dtype != np.bool_:
        raise InvalidInputError(f"occupancy must be a bool array, got dtype {occ.dtype}")
    if occ.ndim != 3 or 0 in occ.shape:
        raise InvalidInputError(f"occupancy must be a non-empty 3-D grid, got shape {occ.shape}")
    return np.ascontiguousarray(occ)


def _faces(border) -> np.ndarray:
    if isinstance(border, bool | np.bool_):
        return np.full(6, bool(border))
    faces = tuple(border) if isinstance(border, Sequence | np.ndarray) else ()
    if len(faces) != 6 or not all(isinstance(b, bool | np.bool_) for b in faces):
        raise InvalidParameterError(
            f"border must be a bool or 6 bools (-x, +x, -y, +y, -z, +z), got {border!r}"
        )
    return np.array(faces, dtype=np.bool_)


def squared_edt(occupancy) -> np.ndarray:
    """Exact squared distance [cells^2] from each cell centre to the nearest occupied centre.

    Equals ``scipy.ndimage.distance_transform_edt(~occupancy) ** 2`` exactly (inf if nothing
    is occupied).

    Args:
        occupancy: (nx, ny, nz) bool.
    """
    occ = _occupancy(occupancy)
    with kernel_threads():
        return _exact_sq(occ, False)


def distance_transform(occupancy, spacing: float, *, occupancy_kind: str = "cells",
                       border=False) -> np.ndarray:
    """Euclidean distance [m] from each cell centre to the nearest obstacle.

    Args:
        occupancy: (nx, ny, nz) bool, True = occupied.
        spacing: Cell size [m].
        occupancy_kind: ``"cells"`` (occupied cells are solid cubes) or ``"points"``
            (obstacles are the occupied centres).
        border: True/False or 6 bools (-x, +x, -y, +y, -z, +z): grid faces that are obstacles.

    Returns:
        (nx, ny, nz) float64 distances [m]; ``inf`` where no obstacle exists.
    """
    occ = _occupancy(occupancy)
    s = _spacing(spacing)
    if occupancy_kind not in _KINDS:
        raise UnknownOptionError("occupancy_kind", occupancy_kind, _KINDS)
    faces = _faces(border)
    with kernel_threads():
        sq = _clearance_sq(_exact_sq(occ, occupancy_kind == "cells"), faces)
    return np.sqrt(sq) * s


def _radius(radius) -> float:
    r = float(check_finite("radius", radius, shape=()))
    if r <= 0.0:
        raise InvalidParameterError(f"radius must be > 0 [m], got {r}")
    return r


def buffer(occupancy, spacing: float, radius: float, *, border=True,
           occupancy_kind: str = "cells") -> np.ndarray:
    """Free cells of ``C ⊖ B_radius``: centres at distance >= ``radius`` from every obstacle.

    Args:
        occupancy: (nx, ny, nz) bool, True = occupied.
        spacing: Cell size [m].
        radius: Buffer radius [m] > 0, e.g. ``safety_radius(r, spacing)``.
        border: True (default: every grid face is an obstacle), False, or 6 bools
            (-x, +x, -y, +y, -z, +z).
        occupancy_kind: ``"cells"`` (cubes, default) or ``"points"`` (centres).

    Returns:
        (nx, ny, nz) bool free mask.

    Raises:
        EmptyFreeSpaceError: If no cell stays free; the message gives the largest radius
            that would leave one.
    """
    r = _radius(radius)
    occ = _occupancy(occupancy)
    sp = _spacing(spacing)
    if occupancy_kind not in _KINDS:
        raise UnknownOptionError("occupancy_kind", occupancy_kind, _KINDS)
    free = np.empty(occ.shape, dtype=np.bool_)
    cells = occupancy_kind == "cells"
    faces = _faces(border)
    taps = math.ceil(r / sp) + 1
    # Only "clearance >= r" is asked: the windowed transform is exact below (taps + 1/2)
    # cells > r / spacing + 1, so the threshold equals that of the exact distances.
    windowed = taps <= WINDOW_MAX_TAPS
    with kernel_threads():  # all cores unless the machine is oversubscribed
        d2 = _edt_window(occ, cells, taps) if windowed else _exact_sq(occ, cells)
        # One fused pass: border planes, threshold and the largest clearance.
        best = _threshold(d2, faces, sp, r, free)
        if not free.any() and windowed:
            best = _threshold(_exact_sq(occ, cells), faces, sp, r, free)  # exact, for the message
    if not free.any():
        raise EmptyFreeSpaceError(
            f"buffer radius {r:.6g} m leaves no free cell; the largest radius that "
            f"leaves one free is {np.sqrt(best) * sp:.6g} m"
        )
    return free


def buffer_shapes(grid, shapes, radius: float, *, border=True) -> np.ndarray:
    """Analytic buffer of primitive shapes: free iff every shape is > ``radius`` [m] away.

    Rasterizes with ``inflate=radius`` (exact signed distances, no transform) and applies
    the border planes.

    Args:
        grid: The :class:`~psf_gym.grid.VoxelGrid`.
        shapes: Shapes (see :meth:`~psf_gym.grid.VoxelGrid.rasterize`).
        radius: Buffer radius [m] > 0, e.g. ``safety_radius(r, grid.spacing)``.
        border: As in :func:`buffer`.

    Returns:
        (nx, ny, nz) bool free mask.
    """
    r = _radius(radius)
    free = grid.rasterize(shapes, inflate=r)
    faces = _faces(border)
    # Centre i lies (i + 0.5) * spacing from the low face, as in distance_transform (the same
    # float expression, so the same layers at a tie).
    near = 0
    while near < max(grid.shape) and (near + 0.5) * grid.spacing < r:
        near += 1
    _invert_within_border(free.view(np.uint8), np.where(faces[0::2], near, 0),
                          np.where(faces[1::2], near, 0))
    if not free.any():
        # Error path only: the exact clearance of every centre names the largest radius.
        centres = grid.points().reshape(-1, 3)
        clear = np.full(len(centres), np.inf)
        for shape in [shapes] if isinstance(shapes, Shape) else shapes:
            clear = np.minimum(clear, shape.signed_distance(centres))
        walls = np.stack([centres - grid.lower, grid.upper - centres], axis=2)
        clear = np.minimum(clear, np.where(faces.reshape(3, 2), walls, np.inf).min(axis=(1, 2)))
        raise EmptyFreeSpaceError(
            f"buffer radius {r:.6g} m leaves no free cell; every cell centre is within "
            f"{float(clear.max()):.6g} m of an obstacle or enabled border, so use a smaller radius"
        )
    return free
