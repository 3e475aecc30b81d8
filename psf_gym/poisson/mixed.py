"""Mixed-precision multigrid: float32 cycles on the finest level, a float64 answer.

The finest level's sweeps, prolongations and restrictions are memory- or SIMD-bound, so
float32 storage and arithmetic there halve their bytes and double their SIMD lanes (the
coarse levels, ~1/7 of a cycle, stay float64). float32 alone cannot hold a 1e-6 solution: its
rounding of h (~6e-8 relative) is amplified by the 1/s^2 of the Laplacian into a residual floor
of ~1e-4 relative on the 100^3 benchmark. Hence iterative refinement (constant forcing):

1. cold start: full multigrid plus cycles on a float32 iterate ``x`` down to an estimated
   :data:`SWITCH_REL` (or a stall of the reduction);
2. the defect ``r = f - A x``, computed in float64 arithmetic from the stored ``x`` (exact: if
   it meets ``tol`` the answer is ``x`` itself), is the right-hand side of a correction solve
   ``A e = r`` by float32 cycles from ``e = 0`` (their estimates of ``||r - A e||`` carry float32
   rounding relative to ``||r||``, i.e. ~1e-3 tol at worst);
3. ``h = x + e`` is formed in float64 straight into the output array, fused with its float64
   residual (the formula of the float64 solver), the stopping test. If it misses ``tol``,
   the sum goes into the float64 finest level and 2-3 repeat on that base: when the
   correction stalls at its own float32 floor (a warm start far from the solution, or ``tol``
   below ~1e-9).

Every residual the solver reports or stops on is therefore the float64 relative residual of
the float64 array it returns. A warm start (:data:`WARM`) skips step 1: its base is the float64
``initial``. A warm start with a loose ``tol`` (>= :data:`SWITCH_REL`, the moving-scene
wrapper's 3e-3; :data:`LOOSE`) needs no refinement at all: :func:`solve_loose` runs step 1 on a
float32 copy of ``initial`` and returns it in float64 after one fused exact test.
"""

from __future__ import annotations

import math

import numpy as np

from psf_gym.errors import SolverError
from psf_gym.poisson import _split_mixed as km
from psf_gym.poisson._fold import fold_level
from psf_gym.poisson._local_restrict import ChangedRestriction
from psf_gym.poisson._problem import Problem, worse_than_none
from psf_gym.poisson._threads import refresh as refresh_threads
from psf_gym.poisson.hierarchy import Hierarchy
from psf_gym.poisson.level import FOLD_WEIGHT

ENABLED = True
"""Use mixed precision for constant forcing (False: float64 cycles throughout, the baseline)."""
WARM = True
"""Also refine warm starts in float32 (base: the float64 ``initial``). With the fused final
pass (:func:`._split_mixed.sum_residual_store`) the defect of the float64 base is the only
extra pass, and 3 float32 cycles save more than it costs: on the 100^3 benchmark, warm to 1e-4
after 1 cm moves, same cycle counts, 0.93x (one obstacle moved) / 0.95x (all) the time of
float64 cycles in the same run (loaded machine, 1 thread). Session 3 measured the unfused
variant 1.05-1.18x slower, hence this switch (False: float64 warm cycles)."""
SWITCH_REL = 1e-3
"""Phase 1 (float32 base iterate, float32 arithmetic) runs until its estimated relative
residual is at most this: ~10x above its floor (~1e-4 on the 100^3 obstacle-free box), so that
its cycles still reduce at the full multigrid rate."""
STALL = 0.5
"""Phase 1 also ends when a cycle reduces its residual by less than this factor."""
LOOSE = True
"""Warm starts with ``tol >= SWITCH_REL`` run :func:`solve_loose` (False: :func:`refine` from
the float64 ``initial``, the baseline)."""
LOOSE_V = True
"""Let :func:`solve_loose` run V-cycles (one level-1 correction, where the other solves run the
W-cycle of :data:`.multigrid.COARSE_GAMMA`) while they have headroom: a loose solve runs a
V-cycle when the previous one of its hierarchy reached ``tol`` in one cycle with a residual of
at most :data:`LOOSE_V_HEADROOM` x ``tol``, with no other solve of it in between, else the
W-cycle (False: always the W-cycle). The
second level-1 correction (a restriction, a prolongation and a visit of the levels below)
buys accuracy beyond a loose tolerance where the change per step is small, and a second
cycle where it is not. 100³ moving scene at the wrapper's 3e-3, in-process rounds
alternating every 12 steps (60 rounds each), 2 threads, session 17: the W-cycle's step
9.35 / 8.85 ms (two runs), with this rule 0.95x / 0.96x of it (the solve 0.41 ms shorter);
the largest residual 2.86e-3 against 1.74e-3 (a second cycle in 0.2% of the steps against
0.3%), the largest error against a tight solve 1.1e-3 against 2.8e-4 of max h. (Headrooms
of 0.8 and 1.0 gained 0.93-0.97x and 0.91-0.96x in other runs.) In the test scene's sphere
moving 0.2-0.3 cells per step through a 40³-72³ box, one W-cycle leaves 1.2e-3 to 2.5e-3
and a V-cycle after 2.0e-3 or more needs a second cycle: with a headroom of 0.8 every other
step at 72³ did, with 0.6 one step in 30 of five such chains. ``benchmarks/bench_wrapper.py``
times the W-cycle (``wcycle16``) in the same run."""
LOOSE_V_HEADROOM = 0.6
"""Largest residual, as a fraction of ``tol``, of a one-cycle loose solve after which the next
one runs a V-cycle."""


CARRY_RESTRICTION = True
"""A loose warm solve that continues from the previous one's iterate also keeps its last
restriction, patched around the changed cells (:mod:`._local_restrict`; False: restrict the
whole start residual, the baseline)."""


def loose_warm(tol: float) -> bool:
    """Whether a warm start to ``tol`` runs :func:`solve_loose`."""
    return LOOSE and tol >= SWITCH_REL


def _diverged(omega: float) -> SolverError:
    return SolverError(f"multigrid diverged (omega={omega}); use omega in (0, 2)")


def restart_cold(prob: Problem, hier: Hierarchy, omega: float, it: int, max_iter: int):
    """Drop a warm start that is worse than none (:func:`._problem.worse_than_none`) and solve
    cold instead.

    Returns:
        (h, relative residual of h, cycles including the ``it`` spent so far, converged);
        with no cycle left, ``h = 0`` and its exact residual 1.
    """
    if it >= max_iter:
        return np.zeros(prob.shape), 1.0, it, prob.tol >= 1.0
    h, rel, n, ok = solve_cold(prob, hier, omega, max_iter - it)
    return h, rel, it + n, ok


def solve_cold(prob: Problem, hier: Hierarchy, omega: float, max_iter: int):
    """Cold solve (``prob.initial`` None, constant forcing, >= 2 levels, ``max_iter`` >= 1).

    Returns:
        (h (nx, ny, nz) float64, relative residual of h, cycles, converged).
    """
    from psf_gym.poisson.multigrid import NU_FINE, _correction_cycle, _full_multigrid

    base = hier.split_twin(0)
    levels = [base, *hier.levels[1:]]
    bc = prob.fconst
    r2 = _full_multigrid(levels, base.dummy, bc, True, omega)
    it, prev = 1, math.inf
    rel = math.sqrt(r2) / prob.fnorm
    while rel > max(prob.tol, SWITCH_REL) and it < max_iter and rel < STALL * prev:
        refresh_threads()
        _correction_cycle(levels, 1, omega)
        r2 = base.correct_smooth_restrict(levels[1], base.dummy, bc, True, omega, NU_FINE)
        prev, rel, it = rel, math.sqrt(r2) / prob.fnorm, it + 1
    if not math.isfinite(rel):
        raise _diverged(omega)
    # ``rel`` is a float32-arithmetic estimate: the exact test is the defect's, in refine.
    return refine(prob, hier, base.x, omega, it, max_iter)


def solve_loose(prob: Problem, hier: Hierarchy, omega: float, it: int, max_iter: int,
                carried: tuple | None = None):
    """Warm solve to a loose ``tol`` (>= :data:`SWITCH_REL`) on a float32 base iterate.

    The caller has loaded ``initial`` into ``hier.split_twin(0)`` (float32) and relaxed it
    around the changed cells. The cycles run on that iterate with the constant right-hand side
    (as in phase 1 of :func:`solve_cold`: no float64 base, no defect pass, no right-hand-side
    stream in the sweeps). Each cycle ends in one pass that stores the answer in float64, takes
    its exact float64 residual (the stopping test) and restricts that residual for a next
    cycle (:func:`._split_mixed.residual_store_restrict`): at the wrapper's 3e-3 one cycle
    suffices, so the restriction that would only estimate the residual is saved. ``tol`` sits
    >= 10x above float32's floor (~1e-4); should the cycles stall above it, :func:`refine`
    goes on from the float32 iterate. The answer is the float32 iterate's exact float64 image,
    which :meth:`~.hierarchy.Hierarchy.keep_iterate` records: the next warm solve from it
    (``initial`` = this solve's :class:`~.result.PoissonResult`) then skips the load, and
    after a cycle, whose last restriction stays in level 1, the first restriction too.

    Args:
        carried: ``(idx, count, radius, residual)`` when the iterate was carried over
            from the previous loose solve together with its restricted residual
            (``hier.take_iterate``): the changed cells (padded natural indices), the
            city-block radius around them where the residual can have changed, and the
            previous answer's relative residual. Level 1 is then patched there
            (:mod:`._local_restrict`) instead of restricting the whole residual, and one
            cycle runs without testing the start (the final pass is the exact test) unless
            no cell changed (the start is then the previous answer, of known residual).

    Returns:
        (h (nx, ny, nz) float64, relative residual of h, cycles, converged).
    """
    from psf_gym.poisson.multigrid import COARSE_GAMMA, NU_FINE, _correction_cycle

    base = hier.split_twin(0)
    coarse = hier.levels[1]
    levels = [base, *hier.levels[1:]]
    bc, inv_s2 = prob.fconst, 1.0 / base.s2
    if carried is None:
        r2 = base.restrict_residual(base.dummy, bc, True, coarse)
        rel = math.sqrt(r2) / prob.fnorm
        if worse_than_none(rel):
            return restart_cold(prob, hier, omega, it, max_iter)
        go = rel > prob.tol
    else:
        if hier.changed_restriction is None:
            hier.changed_restriction = ChangedRestriction(coarse.shape)
        idx, count, radius, kept_rel = carried
        hier.changed_restriction.update(base.x, base.m, bc, inv_s2, idx, count, radius,
                                        coarse.b)
        fold_level(coarse, FOLD_WEIGHT)
        # Nothing changed: the start is the kept answer, whose residual is known exactly.
        rel = kept_rel if count == 0 else math.inf
        go = rel > prob.tol
    prev = math.inf
    h, dst, at = prob.answer()  # (a cropped solve stores straight into the full grid)
    n2 = prob.shape[2]
    stored = False
    gamma = 1 if LOOSE_V and hier.loose_v else COARSE_GAMMA
    it0 = it
    while go and it < max_iter:
        refresh_threads()
        if stored:  # (folded only when a next cycle needs it: usually none does)
            fold_level(coarse, FOLD_WEIGHT)
        _correction_cycle(levels, 1, omega, gamma)
        base.add_prolonged(coarse)
        base.sweep(base.dummy, bc, True, omega, NU_FINE)
        # The answer, its exact test and the next cycle's right-hand side in one pass.
        r2 = km.residual_store_restrict_at(base.x, base.m, bc, inv_s2, dst, at, n2, coarse.b)
        prev, rel, it, stored = rel, math.sqrt(r2) / prob.fnorm, it + 1, True
        go = rel > prob.tol and rel < STALL * prev
    if stored:  # (some cycle ran)
        hier.loose_v = it - it0 == 1 and rel <= LOOSE_V_HEADROOM * prob.tol
    if not stored:  # no cycle ran: ``rel`` is an estimate of the start's (or none)
        rel = math.sqrt(km.residual_store_at(base.x, base.m, bc, inv_s2, dst, at, n2)
                        ) / prob.fnorm
    if not math.isfinite(rel):
        raise _diverged(omega)
    if rel <= prob.tol or it >= max_iter:
        # h is base.x in float64: a next warm solve from this answer (passed as its
        # PoissonResult) may start from base.x itself (multigrid.solve_multigrid), and after
        # a cycle level 1 holds the unfolded restriction of its residual.
        hier.keep_iterate(h, restricted=stored, residual=rel)
        return h, rel, it, rel <= prob.tol
    return refine(prob, hier, base.x, omega, it, max_iter)


def refine(prob: Problem, hier: Hierarchy, x: np.ndarray, omega: float, it: int,
           max_iter: int, warm: bool = False):
    """Iterative refinement from the split base iterate ``x`` (float32 or float64).

    Args:
        prob: Validated problem with constant forcing.
        hier: Built hierarchy (>= 2 levels) of ``prob.free``.
        x: Split base iterate (0 on blocked and ghost entries); left unchanged unless a second
            round is needed (then the float64 level-0 iterate takes over).
        omega: Smoother relaxation factor.
        it: Cycles spent so far.
        max_iter: Cycle cap.
        warm: ``x`` is the caller's warm start: if it is worse than none, :func:`restart_cold`.

    Returns:
        (h (nx, ny, nz) float64, relative residual of h, cycles, converged).
    """
    from psf_gym.poisson.multigrid import NU_FINE, _correction_cycle

    corr = hier.split_twin(1)
    coarse = hier.levels[1]
    levels = [corr, *hier.levels[1:]]
    bc, inv_s2 = prob.fconst, 1.0 / corr.s2
    h = np.empty(prob.shape)
    while True:
        r2 = km.defect_par(x, corr.m, bc, inv_s2, corr.b, coarse.b)
        rel = math.sqrt(r2) / prob.fnorm
        if warm and worse_than_none(rel):
            return restart_cold(prob, hier, omega, it, max_iter)
        warm = False
        if not math.isfinite(rel):
            raise _diverged(omega)
        if rel <= prob.tol or it >= max_iter:
            from psf_gym.poisson import _split_io as sio

            sio.store(h, x)
            return h, rel, it, rel <= prob.tol
        fold_level(coarse, FOLD_WEIGHT)
        est, prev = rel, math.inf
        # A stall means e itself hit the float32 floor (~1e-5 of ||r||, e.g. when the warm
        # start was far off): the next round restarts from the float64 h = x + e. The first
        # cycle (always run: est > tol here) assigns e = P e_c, so e needs no zeroing pass.
        while est > prob.tol and it < max_iter and est < STALL * prev:
            refresh_threads()
            _correction_cycle(levels, 1, omega)
            r2 = corr.correct_smooth_restrict(coarse, corr.b, 0.0, False, omega, NU_FINE,
                                              assign=prev == math.inf)
            prev, est, it = est, math.sqrt(r2) / prob.fnorm, it + 1
            if not math.isfinite(est):
                raise _diverged(omega)
        rel = math.sqrt(km.sum_residual_store(x, corr.x, corr.m, bc, inv_s2, h)) / prob.fnorm
        if rel <= prob.tol or it >= max_iter:
            return h, rel, it, rel <= prob.tol
        fine = hier.split_fine()
        km.add_into(fine.x, x, corr.x)
        x = fine.x  # the next round refines this float64 base
