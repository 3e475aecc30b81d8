"""Composite warm update: fine smoothing in windows around the change, global coarse cycles.

After obstacles move, the warm start's residual lives next to the changed cells, but the
correction does not: a moved obstacle changes the blocked volume, and the answer changes like a
monopole over the whole grid (benchmark scene at 100^3, one obstacle moved 1 cm: the exact
correction is still 7e-5 of max h 0.079 at 32 cells from the changed cells, and truncating it
there leaves 8e-3 relative residual; at 8 cells, 0.17). A window with a Dirichlet frame
(:mod:`.local`) therefore cannot reach 1e-4, whatever its inner solves. That far field is
smooth, though: in global multigrid cycles from such a start, 100%, 99% and 97% of ``||r||^2``
sat within 8 cells of the changed cells after cycles 1, 2 and 3. So the cycles here are
ordinary multigrid cycles (levels >= 1 run the global :func:`~.multigrid._correction_cycle`)
whose fine-level work is confined to windows:

1. diff the new mask against the cached one; box the changed cells (clusters dilated by
   :data:`MARGIN`, aligned to even cells so that each coarse cell is wholly inside or outside,
   boxes closer than 2 cells merged); load the warm start into the window arrays (box + halo);
2. per cycle: residual of the windows restricted to level 1 (outside the windows it is taken as
   0), one coarse-grid correction, its prolongation into the windows (halo included) and
   :data:`NU_WINDOW` red-black sweeps there; the level-1 corrections are summed into ``E``;
3. :func:`._composite.assemble_residual` forms ``h = h0 + P E`` outside the boxes and the window
   values inside, clamped at 0 for f < 0, fused with the exact float64 residual of that ``h``.

Step 3 is the only full fine-grid pass. Its residual is computed from scratch from the
returned array, so whatever step 2 neglects (a warm start that was not converged, the fine
residual that the unsmoothed ``P E`` leaves outside the windows, next to walls and obstacles)
shows up in it: above ``tol`` the caller continues with global cycles from this ``h``. That
neglected part is this scheme's floor: on a 20^3 grid with 3-cell margins the windows' own
residual fell 0.26 -> 6.5e-3 -> 3.6e-4 -> 2.5e-5 in three cycles while the exact one stayed at
5.0e-3, all of it 5-9 cells from the change. Relaxing only a core of the windows (2 cells)
and using the rest (5 cells) for the residual alone stalled at 2.9e-2: the unrelaxed ring keeps
the rough part of ``P E``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from psf_gym.poisson import _composite as kc
from psf_gym.poisson import _extrap as ex
from psf_gym.poisson import _stencil as st
from psf_gym.poisson import _warm as wk
from psf_gym.poisson._fold import fold_level
from psf_gym.poisson._problem import Problem, bad_initial_error
from psf_gym.poisson.hierarchy import Hierarchy
from psf_gym.poisson.level import FOLD_WEIGHT, PARALLEL_MIN_CELLS

ENABLED = False
"""Whether warm starts with ``tol < local.MIN_TOL`` try the composite update (False: global
cycles). Off by default: it is correct and tested (exact residual of the returned ``h``, any
``initial``), but it was written while the shared machine had to stay quiet, so its speed on
the 100^3 benchmark is unmeasured; on a 20^3 grid (margin 3) its windows converged at ~0.05
per cycle while ``P E`` left ~5e-3 relative residual outside them, which the global cycles
then remove (see the session report). Turn it on after ``benchmarks/bench_poisson.py``
shows a gain."""
MARGIN = 8
"""Dilation of each cluster of changed cells into its window [cells]."""
MAX_WINDOW_FRACTION = 0.5
"""Windows covering more of the grid than this: global cycles instead."""
MAX_CHANGED_FRACTION = 0.05
"""More changed cells than this fraction of the grid: global cycles instead."""
NU_WINDOW = 4
"""Red-black sweeps in the windows after each coarse-grid correction (windows are small, so
sweeps there are cheap next to the global coarse correction)."""
NU_START = 2
"""Sweeps in the windows before the first cycle (the warm start's residual is a sharp layer
on the changed cells, which the coarse grid cannot see)."""
FINAL_SWEEPS = 0
"""Global float64 red-black sweeps of the assembled iterate before its exact test (0: none;
they smooth the residual that ``P E`` leaves next to walls and obstacles far from the
windows, at ~2 fine passes plus one per sweep)."""
MAX_CYCLES = 8
"""Cap on composite cycles before the exact test (then the caller's global cycles take over)."""
WINDOW_SHARE = 0.5
"""The cycles stop once the windows' residual is below this fraction of ``tol · ||f||``."""


class CompositeOutcome(NamedTuple):
    """Result of :func:`try_composite`.

    Attributes:
        done: ``residual <= tol``: ``h`` is the final answer.
        h: (nx, ny, nz) float64 assembled iterate (0 on blocked cells, >= 0 for f < 0).
        residual: Exact global relative residual of ``h``.
        iterations: Composite cycles run.
        windows: Number of window boxes.
    """

    done: bool
    h: np.ndarray
    residual: float
    iterations: int
    windows: int


def aligned_boxes(idx: np.ndarray, shape: tuple[int, int, int], margin: int | None = None):
    """Window boxes around changed cells, aligned to even cells and well separated.

    Args:
        idx: (count, 3) int unpadded indices of the changed cells.
        shape: Grid shape.
        margin: Dilation [cells] (None: :data:`MARGIN`).

    Returns:
        (nb, 6) int64 array ``lo0, lo1, lo2, hi0, hi1, hi2`` of half-open boxes: every changed
        cell with its ``margin`` (clipped to the grid) is inside one; lower corners even;
        upper corners even or the grid size; any two boxes at least 2 cells apart along
        some axis.
    """
    from psf_gym.poisson.local import merge_boxes, window_boxes

    n = np.asarray(shape, dtype=np.int64)
    boxes = [(lo - lo % 2, np.minimum(hi + hi % 2, n))
             for lo, hi in window_boxes(idx, shape, margin=MARGIN if margin is None else margin)]
    boxes = merge_boxes(boxes, gap=2)
    out = np.zeros((len(boxes), 6), dtype=np.int64)
    for r, (lo, hi) in enumerate(boxes):
        out[r, :3], out[r, 3:] = lo, hi
    return out


class _Windows:
    """The window arrays (views of one flat buffer) and their local coarse buffers."""

    def __init__(self, boxes: np.ndarray):
        self.boxes = boxes
        sizes = [tuple(int(v) + 2 for v in b[3:] - b[:3]) for b in boxes]
        counts = [int(np.prod(s)) for s in sizes]
        self.offsets = np.zeros(len(boxes), dtype=np.int64)
        self.offsets[1:] = np.cumsum(counts)[:-1]
        self.buf = np.empty(max(sum(counts), 1))
        self.x = [self.buf[o:o + c].reshape(s)
                  for o, c, s in zip(self.offsets, counts, sizes, strict=True)]
        self.m = [np.empty(s, dtype=np.uint8) for s in sizes]
        self.rc = [np.zeros(tuple((v - 1) // 2 + 2 for v in s)) for s in sizes]

    @property
    def cells(self) -> int:
        return int(sum(np.prod(b[3:] - b[:3]) for b in self.boxes))


def try_composite(prob: Problem, hier: Hierarchy, omega: float) -> CompositeOutcome | None:
    """Composite warm update of ``prob`` (warm start, constant forcing).

    Args:
        prob: Validated problem.
        hier: The fine grid's hierarchy; its cached mask is the "previous" free set. On return
            (not None) it is built for ``prob.free``.
        omega: Smoother relaxation factor.

    Returns:
        None when the update does not apply (nothing was modified), else a CompositeOutcome.
    """
    from psf_gym.poisson.multigrid import _correction_cycle

    prev = hier.last_free
    fine = hier.levels[0] if hier.levels else None
    if (not ENABLED or prob.initial is None or prob.forcing is not None or prob.fnorm == 0.0
            or prev is None or fine is None or fine.spacing != prob.spacing
            or prob.max_iter == 0 or len(hier._all) < 2):
        return None
    size = int(np.prod(prob.shape))
    idx = np.empty((int(MAX_CHANGED_FRACTION * size) + 16, 3), dtype=np.int64)
    count = int(kc.diff_mask_par(prob.free, prev, idx))
    if count > len(idx):
        return None
    boxes = aligned_boxes(idx[:count], prob.shape)
    win = _Windows(boxes)
    if win.cells > MAX_WINDOW_FRACTION * size:
        return None
    if count:
        hier.patch(prob.free, idx, count)
    hier.build(prob.free, prob.spacing)
    levels = hier.levels
    if len(levels) < 2:
        return None  # (mask left patched and built: the caller's global path is consistent)
    fine, coarse = levels[0], levels[1]
    lo_clamp = 0.0 if prob.fconst < 0.0 else -math.inf
    bc, s2 = prob.fconst, fine.s2
    inv_s2 = 1.0 / s2
    dummy = st.dummy_rhs()
    bad = 0
    for r, b in enumerate(boxes):
        bad += kc.load_window(win.x[r], win.m[r], prob.initial, fine.m, *b[:3], lo_clamp)
    for r in range(len(boxes)):
        _sweep(win.x[r], win.m[r], bc, s2, omega, NU_START)
    acc = np.zeros(coarse.x.shape)
    target = WINDOW_SHARE * prob.tol * prob.fnorm
    cycles = 0
    # (non-finite entries: no cycles; the assembly counts them over the whole grid and raises)
    while len(boxes) and not bad:
        r2 = _restrict_windows(win, coarse, bc, inv_s2, dummy)
        if math.sqrt(r2) <= target or cycles >= min(MAX_CYCLES, prob.max_iter or MAX_CYCLES):
            break
        fold_level(coarse, FOLD_WEIGHT)
        _correction_cycle(levels, 1, omega)
        ex.apply_level(coarse)
        kc.accumulate(acc, coarse.x)
        for r, b in enumerate(boxes):
            kc.prolong_window(win.x[r], fine.m, coarse.x, *b[:3])
            _sweep(win.x[r], win.m[r], bc, s2, omega, NU_WINDOW)
        cycles += 1
    h = np.empty(prob.shape)
    chunks = max(1, 2 * numba.get_num_threads())
    r2, bad = kc.assemble_residual(prob.initial, fine.m, acc, win.buf, boxes, win.offsets, bc,
                                   inv_s2, lo_clamp, h, chunks)
    if bad:
        raise bad_initial_error(int(bad))
    rel = math.sqrt(r2) / prob.fnorm
    if FINAL_SWEEPS and rel > prob.tol and cycles:
        wk.load_clamped(fine.x, h, fine.m, lo_clamp)
        fine.sweep(dummy, bc, True, omega, FINAL_SWEEPS)
        clamped = np.zeros(1, dtype=np.int64)
        r2 = wk.residual_store(fine.x, fine.m, bc, inv_s2, h, lo_clamp, clamped)
        if clamped[0]:
            wk.load_clamped(fine.x, h, fine.m, lo_clamp)
            r2 = wk.residual_store(fine.x, fine.m, bc, inv_s2, h, lo_clamp, clamped)
        rel = math.sqrt(r2) / prob.fnorm
    return CompositeOutcome(rel <= prob.tol, h, rel, cycles, len(boxes))


def _parallel(a: np.ndarray) -> bool:
    # (rc: a coarse window, 1/8 of its fine cells)
    return a.size >= PARALLEL_MIN_CELLS // 8 and numba.get_num_threads() > 1


def _sweep(x: np.ndarray, m: np.ndarray, bc: float, s2: float, omega: float,
           sweeps: int) -> None:
    """Red-black sweeps of one window array (its halo is Dirichlet data)."""
    dummy = st.dummy_rhs()
    if x.size >= PARALLEL_MIN_CELLS and numba.get_num_threads() > 1:
        for _ in range(sweeps):
            st.rb_sweep_par(x, m, dummy, bc, True, dummy, True, s2, omega)
    else:
        st.rb_sweeps_ser(x, m, dummy, bc, True, dummy, True, s2, omega, sweeps)


def _restrict_windows(win: _Windows, coarse, bc: float, inv_s2: float, dummy) -> float:
    """Level-1 right-hand side: the windows' restricted residual (0 elsewhere); returns its
    squared fine norm over the windows."""
    coarse.b.fill(0.0)
    total = 0.0
    for r, b in enumerate(win.boxes):
        rc = win.rc[r]
        fn = st.residual_restrict_par if _parallel(rc) else st.residual_restrict_ser
        total += fn(win.x[r], win.m[r], dummy, bc, True, dummy, True, inv_s2, rc, dummy)
        c0 = b[:3] // 2 + 1
        w = np.asarray(rc.shape) - 2
        coarse.b[c0[0]:c0[0] + w[0], c0[1]:c0[1] + w[1], c0[2]:c0[2] + w[2]] = rc[1:-1, 1:-1,
                                                                                   1:-1]
    return total
