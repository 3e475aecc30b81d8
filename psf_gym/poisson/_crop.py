"""Multigrid on the bounding box of the free cells: the blocked cells around it hold 0 anyway.

Every cell outside the box that bounds the free cells is blocked, so ``h = 0`` there and the
discrete problem inside the box, with its faces as Dirichlet ghosts, is exactly the full
grid's: same unknowns, same stencil, same residual. In the moving-obstacle scene the
workspace faces are inflated by the buffer radius (8 cells at 100³ with ε = 0.1), so the free
cells fill an 84³ box, 59% of the grid, and every pass of a cycle shrinks with it (the warm
update in the wrapper: 1.25x faster in the same process, scratch A/B in session 15).

:func:`solve_cropped` runs the backend on the box and writes its answer straight into the
box of a full-size output whose other cells it zeros. The box is the free cells' bounding box
with its faces moved out to multiples of :data:`ALIGN` (even offsets keep each cell's
red-black colour); a box that still contains the free cells and is at most :data:`SLACK`
times the fresh one's volume is kept from the previous solve of that grid shape on this
thread, so the cached hierarchy (keyed by the cropped shape) and the solver's carried-over
iterate survive a free cell coming or going at the box's edge. A box above
:data:`MAX_FRACTION` of the grid is not worth the crop's copies: the solve then runs on the
whole grid, as before.
"""

from __future__ import annotations

import threading
import weakref
from contextlib import contextmanager

import numpy as np
from numba import njit, prange

from psf_gym.poisson._problem import Problem, bad_initial_error

ENABLED = True
"""Crop multigrid solves to the free cells' box (False: the whole grid, the baseline)."""
ALIGN = 4
"""Box faces lie on multiples of this many cells (even: red-black colours are kept)."""
SLACK = 1.25
"""The previous box is kept while it holds the free cells and is at most this times the
volume of the fresh box."""
MAX_FRACTION = 0.85
"""Boxes above this fraction of the grid's cells run the solve on the whole grid."""


@njit(parallel=True, cache=True, boundscheck=False)
def _plane_extents(free, words, ext):
    """``ext[i]`` = (j0, j1, k0, k1), inclusive, of the free cells of plane i of the uint8
    mask ``free`` (j1 = -1: none); ``words``: the planes as (nx, ny * nz / 8) uint64 words.

    The first and last free cell of a plane come from a word scan from either end, which
    gives the j extent and a first k bound; each row in between is then read only up to the
    current k bounds from both ends (a few bytes a row, not the row)."""
    nx, ny, nz = free.shape
    n, nw = ny * nz, words.shape[1]
    for i in prange(nx):
        w = words[i]
        fw = 0
        while fw < nw and w[fw] == 0:
            fw += 1
        if fw == nw:
            ext[i, 0], ext[i, 1], ext[i, 2], ext[i, 3] = ny, -1, nz, -1
            continue
        lw = nw - 1
        while w[lw] == 0:
            lw -= 1
        flat = free[i].ravel()
        first = fw * 8
        while not flat[first]:
            first += 1
        last = min(lw * 8 + 7, n - 1)  # (the last word may hold padding)
        while not flat[last]:
            last -= 1
        j0, j1 = first // nz, last // nz
        k0, k1 = first - j0 * nz, last - j1 * nz
        for j in range(j0, j1 + 1):
            row = free[i, j]
            a = 0
            while a < k0 and not row[a]:
                a += 1
            k0 = a
            b = nz - 1
            while b > k1 and not row[b]:
                b -= 1
            k1 = b
        ext[i, 0], ext[i, 1], ext[i, 2], ext[i, 3] = j0, j1, k0, k1


def free_extent(free: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Half-open bounding box ``(lo (3,), hi (3,))`` of the True cells of the C-contiguous
    bool ``free`` (nx, ny, nz), or None when there is none."""
    nx, ny, nz = free.shape
    u8 = free.view(np.uint8)
    pad = (-(ny * nz)) % 8
    flat = u8.reshape(nx, ny * nz)
    if pad:  # (planes whose size is no multiple of 8: a padded copy for the word scan)
        flat = np.concatenate([flat, np.zeros((nx, pad), dtype=np.uint8)], axis=1)
    ext = np.empty((nx, 4), dtype=np.int64)
    _plane_extents(u8, flat.view(np.uint64), ext)
    planes = np.flatnonzero(ext[:, 1] >= 0)
    if planes.size == 0:
        return None
    e = ext[planes]
    lo = np.array([planes[0], e[:, 0].min(), e[:, 2].min()], dtype=np.int64)
    hi = np.array([planes[-1] + 1, e[:, 1].max() + 1, e[:, 3].max() + 1], dtype=np.int64)
    return lo, hi


@njit(parallel=True, cache=True, boundscheck=False)
def zero_outside(out, lo, hi):
    """Set ``out`` (nx, ny, nz) to 0 outside the half-open box [lo, hi)."""
    nx, ny = out.shape[0], out.shape[1]
    for i in prange(nx):
        plane = out[i]
        if i < lo[0] or i >= hi[0]:
            plane[:, :] = 0.0
            continue
        for j in range(ny):
            row = plane[j]
            if j < lo[1] or j >= hi[1]:
                row[:] = 0.0
                continue
            row[:lo[2]] = 0.0
            row[hi[2]:] = 0.0


@njit(inline="always")
def _nonfinite(row, a, b):
    c = 0
    for k in range(a, b):
        v = row[k]
        c += (v - v) != 0.0  # NaN and +-inf
    return c


@njit(parallel=True, cache=True, boundscheck=False)
def nonfinite_outside(a, lo, hi):
    """Number of non-finite entries of ``a`` (nx, ny, nz) outside the box [lo, hi)."""
    nx, ny, nz = a.shape
    bad = np.zeros(nx, dtype=np.int64)
    for i in prange(nx):
        c = 0
        inside_i = lo[0] <= i < hi[0]
        for j in range(ny):
            row = a[i, j]
            if inside_i and lo[1] <= j < hi[1]:
                c += _nonfinite(row, 0, lo[2]) + _nonfinite(row, hi[2], nz)
            else:
                c += _nonfinite(row, 0, nz)
        bad[i] = c
    return bad.sum()


class _State(threading.local):
    def __init__(self) -> None:
        self.boxes: dict[tuple, tuple[tuple, tuple]] = {}  # full shape -> (lo, hi)
        # full shape -> (weakref to the last full output, the box view handed to the solver)
        self.outputs: dict[tuple, tuple[weakref.ref, np.ndarray]] = {}
        self.leave_outside = False  # see outside_left_unset


_STATE = _State()


@contextmanager
def outside_left_unset():
    """Within it, a cropped solve on this thread leaves its output's cells outside the box
    unset instead of zeroing them: for a caller that writes every blocked cell of the answer
    before anything reads it (the pipeline's graded interior,
    :func:`psf_gym.interior.extend_interior_in_place`; every cell outside the box is
    blocked). The answer breaks the ``h = 0`` on blocked cells of :func:`.solve` until then.
    (The moving scene at 100³: 3.3 MB of zeros a step that the interior overwrote.)"""
    prev, _STATE.leave_outside = _STATE.leave_outside, True
    try:
        yield
    finally:
        _STATE.leave_outside = prev


def choose_box(shape: tuple[int, int, int], lo: np.ndarray, hi: np.ndarray
               ) -> tuple[tuple, tuple] | None:
    """The box ``(lo, hi)`` (tuples, half-open) to solve on for free cells bounded by
    [lo, hi), or None for the whole grid."""
    lo, hi = lo.tolist(), hi.tolist()  # (Python ints: a handful of numpy calls cost more)
    alo = tuple(a // ALIGN * ALIGN for a in lo)
    ahi = tuple(min(-(-b // ALIGN) * ALIGN, n) for b, n in zip(hi, shape, strict=True))
    box = (alo, ahi)
    prev = _STATE.boxes.get(shape)
    if prev is not None and prev != box:
        holds = all(p <= a for p, a in zip(prev[0], lo, strict=True)) and all(
            p >= b for p, b in zip(prev[1], hi, strict=True))
        if holds and _volume(*prev) <= SLACK * _volume(alo, ahi):
            box = prev
    if _volume(*box) > MAX_FRACTION * _volume((0, 0, 0), shape):
        _STATE.boxes.pop(shape, None)
        return None
    _STATE.boxes[shape] = box
    return box


def _volume(lo, hi) -> int:
    return (hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2])


def solve_cropped(prob: Problem, extent: tuple[np.ndarray, np.ndarray], inner):
    """Run ``inner`` (a backend: ``Problem -> (h, residual, iterations, converged)``) on the
    box of the free cells and return its answer embedded in the full grid.

    Args:
        prob: Validated problem.
        extent: (lo (3,), hi (3,)) bounding box of ``prob.free``'s True cells.
        inner: The backend. It may store its answer straight into the full output (see
            ``Problem.answer``) and return the box view; any other array it returns is
            copied into the box.

    Returns:
        (h (nx, ny, nz) float64, residual, iterations, converged), as ``inner`` on ``prob``.

    Raises:
        InvalidInputError: ``prob.initial`` has a non-finite value outside the box (inside
            it, the backend's load finds them).
    """
    shape = prob.shape
    box = choose_box(shape, *extent) if ENABLED else None
    if box is None:
        return inner(prob)
    lo, hi = np.array(box[0], dtype=np.int64), np.array(box[1], dtype=np.int64)
    sl = tuple(slice(a, b) for a, b in zip(box[0], box[1], strict=True))
    initial, resume = prob.initial, False
    if initial is not None:
        rec = _STATE.outputs.get(shape)
        if prob.resume and rec is not None and rec[0]() is initial and rec[1].shape == tuple(
                hi - lo) and _same_box(rec[1], initial, lo):
            initial, resume = rec[1], True  # the solver's own answer: it may carry its iterate
        else:
            bad = int(nonfinite_outside(initial, lo, hi))
            if bad:
                raise bad_initial_error(bad)
            initial = np.ascontiguousarray(initial[sl])
    forcing = None if prob.forcing is None else np.ascontiguousarray(prob.forcing[sl])
    h = np.empty(shape)
    if not _STATE.leave_outside:
        zero_outside(h, lo, hi)
    view = h[sl]
    sub = prob._replace(free=np.ascontiguousarray(prob.free[sl]), forcing=forcing,
                        initial=initial, resume=resume, out=(h, lo, view))
    hc, res, it, ok = inner(sub)
    if hc is not view:
        view[...] = hc
    # The view stays referenced here: the solver recorded its iterate under its identity.
    _STATE.outputs[shape] = (weakref.ref(h), view)
    return h, res, it, ok


def _same_box(view: np.ndarray, full: np.ndarray, lo: np.ndarray) -> bool:
    # Whether ``view`` is the box of ``full`` starting at ``lo`` (same memory, same offset).
    if view.base is not full:
        return False
    offset = int(np.dot(lo, full.strides))
    return (view.__array_interface__["data"][0] - full.__array_interface__["data"][0]
            == offset)
