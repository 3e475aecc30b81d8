"""Geometric multigrid for the masked 7-point Poisson problem (numba kernels).

Cell-centred coarsening (``ceil(n / 2)`` per axis), 8-child mean restriction fused with the
residual, trilinear (cell-centred) prolongation, red-black Gauss-Seidel smoothing and a
re-discretized 7-point operator on every level (see :mod:`psf_gym.poisson.hierarchy` for how
obstacles are coarsened). The finest level runs "sawtooth" cycles (no pre-smoothing there,
:data:`NU_FINE` post-sweeps): the residual that the restriction computes anyway is then exactly
the residual of the current iterate, so the stopping test costs no extra pass and the reported
residual is that of the returned ``h``. A cold solve starts with one full-multigrid (FMG) pass,
nested iteration from the coarsest level (relative residual ~0.12 on the benchmark scene,
dominated by cells 1-4 cells from a wall: more coarse cycles inside it do not lower that), for
~1.3 cycles' cost; with a constant forcing its first restriction reads only the mask and its
last prolongation assigns the fine iterate, so the fine ``x`` is never zeroed.
The finest level runs in the red-black split layout (:mod:`.split_level`, contiguous SIMD
loops, ~1.3-1.8x faster per cycle than the natural layout; same iterates up to rounding).
Level 1 runs a W-cycle (:data:`COARSE_GAMMA`; the loose warm update V-cycles while they
have headroom, :data:`.mixed.LOOSE_V`). A solve with constant forcing runs float32
cycles on the finest level (cold: from the FMG start; warm: corrections of the float64
``initial``, or, for a loose ``tol``, the cycles on a float32 copy of it) and assembles the
answer by float64 iterative refinement (:mod:`.mixed`); the reported residual is always the
float64 residual of the returned ``h``.
"""

from __future__ import annotations

import math

import numpy as np

from psf_gym.errors import SolverError
from psf_gym.poisson import mixed
from psf_gym.poisson._problem import Problem, worse_than_none
from psf_gym.poisson._threads import refresh as refresh_threads
from psf_gym.poisson._warm_start import load_warm_start, patch_mask, windowed_or_composite_enabled
from psf_gym.poisson.hierarchy import Hierarchy, Level, get_hierarchy
from psf_gym.poisson.sor import box_optimal_omega, check_omega
from psf_gym.poisson.split_level import SplitFine

DEFAULT_MAX_CYCLES = 60
DEFAULT_OMEGA = 1.15
"""Smoother over-relaxation: red-black SOR with ω ≈ 1.15 smooths the 3-D 7-point stencil
better than plain Gauss-Seidel (on the benchmark scene: 7 instead of 10 cycles to 1e-6)."""
NU_PRE = 1
"""Pre-smoothing sweeps on coarse levels (the finest level has none, see module docstring)."""
NU_POST = 2
"""Post-smoothing sweeps on the coarse levels."""
NU_FINE = 3
"""Post-smoothing sweeps on the finest level (its only sweeps: sawtooth cycles). The residual
left near the walls and obstacles limits the rate: with 3 instead of 2 the reduction per cycle
on the 100^3 benchmark scene goes from ~0.078 to ~0.05 (cold to 1e-6: 5 cycles instead of 6,
FMG included; warm to 1e-4 after all obstacles moved 1 cm: 3 instead of 4, after one moved: 3
either way) for one more fine sweep per cycle (~1/8 of a cycle); 4 sweeps gain no further
cycle, more FMG sweeps or coarse cycles inside the FMG pass neither."""
SPLIT_FINE = True
"""Run the finest level in the red-black split layout (:mod:`._split`); False = the natural
layout of the coarse levels (same iterates up to rounding; kept as the benchmark baseline)."""
COARSE_GAMMA = 2
"""Coarse-grid corrections on level 1 per cycle (1 = V-cycle). The inexact level-1 solve of a
V-cycle limited its rate (more fine sweeps did not help): with 2, residual reduction per cycle
after the FMG pass on the 100^3 benchmark scene 0.08, 0.08, 0.08, 0.07 (V: 0.11, 0.09, 0.15,
0.14), obstacle-free box 0.09, 0.08, 0.05, 0.04 (V: 0.16, 0.13, 0.17, 0.21); W-cycles on deeper
levels too gain nothing more. One cycle fewer to 1e-6 (6 instead of 7) for one more
restriction and prolongation on level 1 and a second visit of levels >= 2 per cycle."""
W_SWEEPS = 1
"""Sweeps after each level-1 correction of the W-cycle: 1 + 2 x 1 sweeps per cycle there, as
many as the V-cycle's 1 + 2 (level 1's natural-layout kernel is ~3x slower per cell than the
finest level's split one). 2 after the last correction: same cycle count, +25% level-1
sweeps."""
PATCH_MAX_CHANGED = 0.002
"""A warm start whose mask differs from the cached one in at most this fraction of the cells
(or :data:`PATCH_MIN_CHANGED` cells) patches the hierarchy around them (:mod:`._patch`)
instead of rebuilding it."""
PATCH_MIN_CHANGED = 256
"""Changed cells that are always patched: a small grid (or a solve cropped to a small box,
:mod:`._crop`) would otherwise rebuild after an obstacle moves a fraction of a cell."""
SHELL = True
"""Warm starts (constant forcing, split finest level) over-relax a shell around the changed
cells before the cycles (:mod:`._shell`) instead of one Gauss-Seidel pass next to them."""
COARSEST_SWEEPS = 24
"""Box-optimal SOR sweeps on a coarsest level of <= 64 cells (error reduction > 1e-6)."""


def _coarsest_solve(lev: Level) -> None:
    # Coarsening can stop early on flat grids (an axis of 2-3 cells); SOR's error decays like
    # (1 - c/n) per sweep there, so the sweep count grows with the longest axis.
    omega = box_optimal_omega(lev.shape)
    lev.x.fill(0.0)
    lev.sweep(lev.b, 0.0, False, omega, max(COARSEST_SWEEPS, 4 * max(lev.shape)))


def _correction_cycle(levels: list[Level], l: int, omega: float,
                      gamma1: int | None = None) -> None:
    """Approximately solve ``A x_l = b_l`` from ``x_l = 0`` with one cycle below level l.

    Level 1 runs ``gamma1`` (default :data:`COARSE_GAMMA`) coarse-grid corrections, each
    followed by :data:`W_SWEEPS` sweeps (one: :data:`NU_POST`); the levels below it run
    V-cycles.
    """
    lev = levels[l]
    if l == len(levels) - 1:
        _coarsest_solve(lev)
        return
    lev.x.fill(0.0)
    lev.sweep(lev.b, 0.0, False, omega, NU_PRE)
    gamma = (COARSE_GAMMA if gamma1 is None else gamma1) if l == 1 else 1
    for _ in range(gamma):
        lev.restrict_residual(lev.b, 0.0, False, levels[l + 1])
        _correction_cycle(levels, l + 1, omega)
        lev.add_prolonged(levels[l + 1])
        lev.sweep(lev.b, 0.0, False, omega, W_SWEEPS if gamma > 1 else NU_POST)


def _full_multigrid(levels: list, b0, bc: float, const: bool, omega: float) -> float | None:
    """Nested iteration: restrict f to every level, solve coarsest, interpolate + cycle up.

    Returns:
        The squared fine residual norm of the result (its restriction is left in
        ``levels[1].b``), or None for a single level (x = 0 then).
    """
    fine = levels[0]
    if len(levels) == 1:
        fine.x.fill(0.0)
        return None
    # f is restricted as the residual of x = 0: from the mask alone for a constant f on the
    # split level (x is then assigned by the last prolongation and never zeroed), else by the
    # fused residual kernel on a zeroed x.
    assign = const and hasattr(fine, "restrict_constant")
    if assign:
        fine.restrict_constant(bc, levels[1])
    else:
        fine.x.fill(0.0)
        fine.restrict_residual(b0, bc, const, levels[1])
    for l in range(1, len(levels) - 1):
        levels[l].x.fill(0.0)
        levels[l].restrict_residual(levels[l].b, 0.0, False, levels[l + 1])
    _coarsest_solve(levels[-1])
    for l in range(len(levels) - 2, 0, -1):
        lev = levels[l]
        # Keep this level's rhs: the cycle below overwrites coarser rhs only.
        lev.x.fill(0.0)
        lev.add_prolonged(levels[l + 1])
        lev.sweep(lev.b, 0.0, False, omega, NU_POST)
        lev.restrict_residual(lev.b, 0.0, False, levels[l + 1])
        _correction_cycle(levels, l + 1, omega)
        lev.add_prolonged(levels[l + 1])
        lev.sweep(lev.b, 0.0, False, omega, NU_POST)
    return fine.correct_smooth_restrict(levels[1], b0, bc, const, omega, NU_FINE, assign=assign)


def solve_multigrid(
    prob: Problem, omega: float | None = None, hier: Hierarchy | None = None,
    local: bool = True,
) -> tuple[np.ndarray, float, int, bool]:
    """Run multigrid on a validated problem.

    A warm start with constant forcing may first try the windowed update of
    :mod:`psf_gym.poisson.local` (``tol >= local.MIN_TOL``) or the composite update of
    :mod:`psf_gym.poisson.composite` (tighter ``tol``), both off by default (``ENABLED``);
    when its exact global residual misses ``tol`` the global cycles continue from its iterate
    (its cycles count in the iterations).

    Args:
        prob: Validated problem.
        omega: Smoother relaxation factor in (0, 2); None = :data:`DEFAULT_OMEGA`.
        hier: Optional hierarchy to reuse (default: the thread-local cached one).
        local: Whether a warm start may use the windowed update.

    Returns:
        (h (nx, ny, nz), relative residual, cycles, converged).
    """
    omega = check_omega(omega, DEFAULT_OMEGA)
    max_iter = DEFAULT_MAX_CYCLES if prob.max_iter is None else prob.max_iter
    if hier is None:
        hier = get_hierarchy(prob.shape)
    loaded, iterations = False, 0
    # Every solve forgets the kept float32 iterate (it may overwrite it); a carried-over one
    # must not have met the windowed or composite attempts, which patch the hierarchy and
    # write level 1 themselves.
    resume, restricted, kept_rel = hier.take_iterate(prob.initial if prob.resume else None)
    if local and prob.initial is not None:
        if windowed_or_composite_enabled():
            resume = False
        from psf_gym.poisson import local as windowed
        from psf_gym.poisson.composite import try_composite

        if prob.tol >= windowed.MIN_TOL:
            out = windowed.try_local(prob, hier, omega)
            if out is not None:
                if out.done:
                    return out.h, out.residual, out.iterations, True
                loaded, iterations = True, min(out.iterations, max_iter)
        else:
            comp = try_composite(prob, hier, omega)
            if comp is not None:
                if comp.done:
                    return comp.h, comp.residual, comp.iterations, True
                # Global cycles continue from the assembled iterate (exact residual above tol).
                prob = prob._replace(initial=comp.h)
                iterations = min(comp.iterations, max_iter)
    changed = patch_mask(prob, hier) if prob.initial is not None else None
    hier.build(prob.free, prob.spacing)
    nat = hier.levels[0]
    fine: SplitFine | Level = hier.split_fine() if SPLIT_FINE else nat
    levels = [fine, *hier.levels[1:]]
    const = prob.forcing is None
    if const:
        b0, bc = fine.dummy, prob.fconst
    else:
        b0, bc = fine.b, 0.0
        fine.load(fine.b, prob.forcing)
    use_mixed = (const and fine is not nat and len(levels) > 1 and max_iter > 0
                 and mixed.ENABLED and prob.fnorm > 0.0)
    # A loose warm tolerance runs on a float32 copy of ``initial`` (see mixed.solve_loose).
    loose = (use_mixed and prob.initial is not None and not loaded
             and mixed.loose_warm(prob.tol))
    if not loose:
        hier.build_lists()  # (only the loose update applies each of them once)
        hier.loose_v = False  # (a chain of loose updates starts over with the W-cycle)
    carried = None
    if prob.initial is not None:
        target = hier.split_twin(0) if loose else fine
        carried = load_warm_start(prob, hier, nat, fine, target, b0, bc, const, loose, loaded,
                                  resume and loose, changed, restricted, kept_rel)
    if prob.fnorm == 0.0:
        # f = 0 on the free set: the unique solution is h = 0.
        return np.zeros(prob.shape), 0.0, 0, True
    if use_mixed:
        if prob.initial is None:
            return mixed.solve_cold(prob, hier, omega, max_iter)
        if loose:
            return mixed.solve_loose(prob, hier, omega, iterations, max_iter, carried)
        if mixed.WARM:
            return mixed.refine(prob, hier, fine.x, omega, iterations, max_iter, warm=True)
    r2 = None
    if prob.initial is None and max_iter > 0:
        r2 = _full_multigrid(levels, b0, bc, const, omega)
        iterations = 1
    elif prob.initial is None:
        fine.x.fill(0.0)
    warm = prob.initial is not None
    while True:
        if r2 is None:
            if len(levels) > 1:
                r2 = fine.restrict_residual(b0, bc, const, levels[1])
            else:
                r2 = fine.residual_norm2(b0, bc, const)
        rel = math.sqrt(r2) / prob.fnorm
        if warm and worse_than_none(rel):
            fine.x.fill(0.0)
            r2, warm = None, False
            continue
        warm = False
        if rel <= prob.tol or iterations >= max_iter or not math.isfinite(rel):
            break
        refresh_threads()
        if len(levels) > 1:
            # The fine share of the cycle (prolongation, post-smoothing and the restriction of
            # the new residual, which is also the next stopping test) is one fused pass.
            _correction_cycle(levels, 1, omega)
            r2 = fine.correct_smooth_restrict(levels[1], b0, bc, const, omega, NU_FINE)
        else:
            fine.sweep(b0, bc, const, omega, NU_FINE)
            r2 = None
        iterations += 1
    if not math.isfinite(rel):
        raise SolverError(f"multigrid diverged (omega={omega}); use omega in (0, 2)")
    h = np.empty(prob.shape)
    fine.store(h)
    return h, rel, iterations, rel <= prob.tol
