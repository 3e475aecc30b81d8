"""Windowed warm update: re-solve only around the cells whose free/blocked state changed.

When obstacles move by a cell or so, the previous solution ``initial`` is still accurate except
near the changed cells. The update

1. diffs the new free mask against the previous one of the cached hierarchy (O(grid), bytes);
2. boxes the changed cells: 26-connected clusters on an 8-cell block grid, each cluster's
   bounding box dilated by :data:`MARGIN` cells, overlapping boxes merged, sizes rounded up to a
   multiple of 8 (so window hierarchies are reused between steps);
3. loads ``initial`` (h = 0 on blocked cells and, for f < 0, negative values clamped to 0) and,
   per window, solves the correction ``A_W δ = r_W`` by multigrid with δ = 0 on the window's
   frame (the current h outside the window is Dirichlet data), to
   ``||r_W|| <= WINDOW_SHARE · tol · ||f|| / sqrt(#windows)`` or :data:`WINDOW_MAX_CYCLES`;
   ``h += δ``, clamped at 0 for f < 0;
4. applies one global coarse-grid correction for the far field (:data:`FAR_FIELD`);
5. computes the *global* relative residual ``||f - A h||_2 / ||f||_2`` over all free cells of the
   returned h from scratch, fused with the copy into the output array. It is exact (no stored
   residual field, no bound), so a stale or unrelated ``initial`` can never be reported as
   converged: it just fails the test and the caller continues with global V-cycles.

The clamp keeps the safety-relevant invariant: h == 0 on blocked cells and h >= 0 everywhere
(for f < 0 the exact solution is > 0 on free cells, so clamping only moves h towards it).
The update is skipped (the caller runs the global multigrid) for non-constant forcing, for
``tol`` below :data:`MIN_TOL`, when no previous mask is cached, when more than
:data:`MAX_CHANGED_FRACTION` of the cells changed or when the windows would cover more than
:data:`MAX_WINDOW_FRACTION` of the grid.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from psf_gym.poisson import _warm as wk
from psf_gym.poisson._problem import Problem, bad_initial_error
from psf_gym.poisson.hierarchy import Hierarchy

ENABLED = False
"""Whether warm starts with ``tol >= MIN_TOL`` try the windowed update. Off by default since
session 7: after the shell relaxation of :mod:`._shell` one global cycle meets the wrapper's
3e-3 on every step of the moving scene, and the windows only add work (their mask diff and
boxing before they decline, or two window cycles before the global one when their result
misses ``tol``). ``benchmarks/bench_wrapper.py`` times the step with them on (its
``session6`` row) against the default in the same run."""
MARGIN = 8
"""Dilation of each cluster's bounding box [cells]: the correction decays over a few cells."""
BLOCK = 8
"""Cluster block size and window size granularity [cells]."""
MAX_CHANGED_FRACTION = 0.02
"""Above this fraction of changed cells the update is not local: global multigrid instead."""
MAX_WINDOW_FRACTION = 0.2
"""Windows covering more than this fraction of the grid: global multigrid instead (measured: at
~25% the window work costs about the global V-cycle it saves)."""
WINDOW_SHARE = 0.5
"""Fraction of the global residual budget ``tol · ||f||`` given to the windows together."""
WINDOW_MAX_CYCLES = 2
"""Cycle cap of one window solve (an unconverged window just leaves more to the fallback)."""
FAR_FIELD = True
"""Follow the window solves by one coarse-grid correction of the whole grid (see
:func:`_far_field`): a moved obstacle's correction decays only like a dipole (~1/r^2), so a
window with a Dirichlet frame leaves a boundary-layer residual of ~1e-3 relative at 8-16 cells
of margin; the coarse levels (1/8 of the fine cost and less) carry that far field."""
MIN_TOL = 3e-3
"""Smallest ``tol`` for which the update is tried. Its windows plus one far-field correction
leave ~2e-3..4e-3 relative on the benchmark (1 cm moves at 2 cm cells), so below that the
global cycles run anyway and the windows only add to them (measured at tol 1e-4, one obstacle
moved: 5 cycles / 66 ms with the windows against 3 / 53 ms without; all obstacles moved: the
windows exceed :data:`MAX_WINDOW_FRACTION` and the diff costs ~2 ms for nothing)."""
WINDOW_CACHE = 16
"""Window hierarchies kept (per thread), keyed on the window shape."""

_CACHE = threading.local()


class LocalOutcome(NamedTuple):
    """Result of :func:`try_local`.

    Attributes:
        done: True when ``residual <= tol``: ``h`` is the final answer.
        h: (nx, ny, nz) copy of the iterate (also left padded in the hierarchy's level 0).
        residual: Global relative residual of ``h`` (exact, see module docstring).
        iterations: Largest cycle count over the windows, +1 for the far-field correction
            (0 without windows).
        windows: Number of windows solved.
    """

    done: bool
    h: np.ndarray
    residual: float
    iterations: int
    windows: int


def merge_boxes(boxes: list, gap: int = 0) -> list:
    """Merge half-open boxes ``(lo (3,), hi (3,))`` until no two are closer than ``gap``
    cells along every axis (``gap=0``: until none overlap); merged boxes are the bounding
    boxes of their parts."""
    boxes = list(boxes)
    merged = True
    while merged:
        merged = False
        for a in range(len(boxes)):
            for b in range(a + 1, len(boxes)):
                (lo1, hi1), (lo2, hi2) = boxes[a], boxes[b]
                if np.all(lo1 < hi2 + gap) and np.all(lo2 < hi1 + gap):
                    boxes[a] = [np.minimum(lo1, lo2), np.maximum(hi1, hi2)]
                    del boxes[b]
                    merged = True
                    break
            if merged:
                break
    return boxes


def window_boxes(idx: np.ndarray, shape: tuple[int, int, int], margin: int | None = None):
    """Windows around changed cells.

    Args:
        idx: (count, 3) int unpadded indices of the changed cells.
        shape: Grid shape.
        margin: Dilation [cells] (None: :data:`MARGIN`).

    Returns:
        List of (lo (3,), hi (3,)) int arrays, half-open cell ranges, no two overlapping before
        the rounding of their sizes to multiples of :data:`BLOCK`.
    """
    if len(idx) == 0:
        return []
    margin = MARGIN if margin is None else int(margin)
    n = np.asarray(shape)
    blk = idx // BLOCK
    mark = np.zeros(tuple(-(-n // BLOCK)), dtype=bool)
    mark[tuple(blk.T)] = True
    lab, ncomp = ndimage.label(mark, structure=np.ones((3, 3, 3), dtype=bool))
    comp = lab[tuple(blk.T)] - 1
    lo = np.full((ncomp, 3), np.iinfo(np.int64).max)
    hi = np.full((ncomp, 3), -1)
    np.minimum.at(lo, comp, idx)
    np.maximum.at(hi, comp, idx)
    lo = np.maximum(lo - margin, 0)
    hi = np.minimum(hi + margin + 1, n)
    boxes = merge_boxes([[lo[c], hi[c]] for c in range(ncomp)])
    out = []
    for blo, bhi in boxes:
        size = np.minimum(-(-(bhi - blo) // BLOCK) * BLOCK, n)
        start = np.minimum(blo, n - size)
        out.append((start, start + size))
    return out


def _window_hierarchy(shape: tuple[int, int, int]) -> Hierarchy:
    store = getattr(_CACHE, "store", None)
    if store is None:
        store = _CACHE.store = OrderedDict()
    hier = store.pop(shape, None)
    if hier is None:
        hier = Hierarchy(shape)
        for lev in hier._all:
            lev.parallel = False  # small solves: thread start-up costs more than it saves
    store[shape] = hier
    while len(store) > WINDOW_CACHE:
        store.popitem(last=False)
    return hier


def try_local(prob: Problem, hier: Hierarchy, omega: float) -> LocalOutcome | None:
    """Windowed warm update of ``prob`` (needs ``prob.initial`` and constant forcing).

    Args:
        prob: Validated problem.
        hier: The fine grid's hierarchy; its cached mask is the "previous" free set. On return
            (not None) its level-0 mask is ``prob.free`` and level-0 ``x`` holds the iterate;
            the coarse levels are stale until the next ``hier.build``.
        omega: Multigrid smoother factor for the window solves.

    Returns:
        None when the update does not apply (nothing was modified), else a LocalOutcome.
    """
    from psf_gym.poisson.multigrid import solve_multigrid

    prev = hier.last_free
    fine = hier.levels[0] if hier.levels else None
    if (not ENABLED or prob.initial is None or prob.forcing is not None or prob.fnorm == 0.0
            or prev is None or fine is None or fine.spacing != prob.spacing
            or prob.max_iter == 0 or prob.tol < MIN_TOL):
        return None
    size = int(np.prod(prob.shape))
    idx = np.empty((int(MAX_CHANGED_FRACTION * size) + 16, 3), dtype=np.int64)
    count = int(wk.diff_mask(prob.free, prev, idx))
    if count > len(idx):
        return None
    boxes = window_boxes(idx[:count], prob.shape)
    if sum(int(np.prod(hi - lo)) for lo, hi in boxes) > MAX_WINDOW_FRACTION * size:
        return None
    if count:
        hier.patch(prob.free, idx, count)
    lo_clamp = 0.0 if prob.fconst < 0.0 else -math.inf
    bad = int(wk.load_clamped(fine.x, prob.initial, fine.m, lo_clamp))
    if bad:
        raise bad_initial_error(bad)
    inv_s2 = 1.0 / fine.s2
    target = WINDOW_SHARE * prob.tol * prob.fnorm / math.sqrt(max(len(boxes), 1))
    cycles = 0
    for lo, hi in boxes:
        shape = tuple(int(v) for v in hi - lo)
        r = np.empty(shape)
        rnorm = math.sqrt(wk.window_residual(fine.x, fine.m, prob.fconst, inv_s2, *lo, r))
        if rnorm <= target:
            continue
        sub_free = np.ascontiguousarray(prob.free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
        sub = Problem(sub_free, prob.spacing, r, 0.0, None, int(np.count_nonzero(sub_free)),
                      rnorm, target / rnorm, WINDOW_MAX_CYCLES)
        delta, _, it, _ = solve_multigrid(sub, omega=omega, hier=_window_hierarchy(shape),
                                          local=False)
        wk.add_window(fine.x, delta, *lo, lo_clamp)
        cycles = max(cycles, it)
    if boxes and FAR_FIELD:
        hier.build(prob.free, prob.spacing)  # fine mask already patched: rebuilds coarse only
        if len(hier.levels) > 1:
            _far_field(prob, hier, boxes, omega)
            cycles += 1
    h, rel = _finish(prob, fine, lo_clamp)
    return LocalOutcome(rel <= prob.tol, h, rel, cycles, len(boxes))


def _far_field(prob: Problem, hier: Hierarchy, boxes, omega: float) -> None:
    # One global coarse-grid correction whose right-hand side is the residual restricted from
    # the windows and a 2-cell layer around them only: elsewhere the residual is that of the
    # previous solution (negligible against tol), so the full fine restriction pass is skipped.
    from psf_gym.poisson import _stencil as st
    from psf_gym.poisson._fold import fold_level
    from psf_gym.poisson.level import FOLD_WEIGHT
    from psf_gym.poisson.multigrid import NU_FINE, _correction_cycle

    fine, coarse = hier.levels[0], hier.levels[1]
    nc = np.asarray(coarse.shape)
    coarse.b.fill(0.0)
    for lo, hi in boxes:
        c0 = np.maximum((lo - 2) // 2, 0) + 1
        c1 = np.minimum((hi + 1) // 2 + 1, nc) + 1
        wk.restrict_box(fine.x, fine.m, prob.fconst, 1.0 / fine.s2, coarse.b, c0, c1)
    fold_level(coarse, FOLD_WEIGHT)
    _correction_cycle(hier.levels, 1, omega)
    fine.add_prolonged(coarse)
    dummy = st.dummy_rhs()
    fine.sweep(dummy, prob.fconst, True, omega, NU_FINE)


def _finish(prob: Problem, fine, lo_clamp: float) -> tuple[np.ndarray, float]:
    """Copy the iterate out (clamped at ``lo_clamp``) with its exact global relative residual."""
    h = np.empty(prob.shape)
    clamped = np.zeros(1, dtype=np.int64)
    inv_s2 = 1.0 / fine.s2
    r2 = wk.residual_store(fine.x, fine.m, prob.fconst, inv_s2, h, lo_clamp, clamped)
    if clamped[0]:
        # Rare (over-relaxation can undershoot 0 next to walls): reload the clamped h so that
        # the residual is that of the returned array.
        wk.load_clamped(fine.x, h, fine.m, lo_clamp)
        r2 = wk.residual_store(fine.x, fine.m, prob.fconst, inv_s2, h, lo_clamp, clamped)
    return h, math.sqrt(r2) / prob.fnorm
