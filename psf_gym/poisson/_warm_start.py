"""Preparing a multigrid warm start on the finest level (:func:`.multigrid.solve_multigrid`).

Three steps before the cycles: :func:`patch_mask` diffs the new free set against the cached
hierarchy's and patches it; :func:`load_warm_start` loads ``initial`` into the finest level
(or, when it is the previous loose solve's own answer, carries that solve's float32 iterate
over to the new mask: :meth:`.hierarchy.Hierarchy.take_iterate`) and relaxes the warm start
around the changed cells (:func:`relax_changed`: the shell of :mod:`._shell`, else the 3x3x3
Gauss-Seidel blocks of ``relax_around``).
"""

from __future__ import annotations

import numpy as np

from psf_gym.poisson._composite import diff_mask_par
from psf_gym.poisson._problem import Problem, bad_initial_error
from psf_gym.poisson._shell import Shell
from psf_gym.poisson._split_io import gather_changed, load_counting, resume_changed
from psf_gym.poisson._warm import find_changed
from psf_gym.poisson.hierarchy import Hierarchy, Level
from psf_gym.poisson.split_level import SplitFine


def windowed_or_composite_enabled() -> bool:
    """Whether a warm start may try the windowed or composite update first."""
    from psf_gym.poisson import composite
    from psf_gym.poisson import local as windowed

    return windowed.ENABLED or composite.ENABLED


def relax_changed(prob: Problem, nat: Level, fine, b0, bc: float, const: bool,
                  counts: np.ndarray | None = None, hier: Hierarchy | None = None,
                  loose: bool = False, listed: tuple | None = None) -> int:
    """Relax the warm start in ``fine.x`` around the cells whose state changed.

    Only worth it for a few changed cells: a generic initial (say zeros) changes them all.

    Args:
        counts: Per-plane change counts from the split load (then no serial full scan).
        listed: (padded idx, count) of a carried-over iterate (then no scan at all).

    Returns:
        The city-block radius around the changed cells within which ``fine.x`` changed.
    """
    from psf_gym.poisson import multigrid as mg

    cap = max(64, int(np.prod(prob.shape)) // 50)
    if listed is not None:
        idx, count = listed
    elif counts is None:
        idx = np.empty((cap, 3), dtype=np.int64)
        count = int(find_changed(prob.initial, nat.m, idx))
    else:
        idx = np.empty((cap, 3), dtype=np.int64)
        count = int(counts.sum())
        if 0 < count <= cap:
            gather_changed(prob.initial, fine.m, counts, idx)
    if not 0 < count <= cap:
        return 0
    if mg.SHELL and const and hier is not None and isinstance(fine, SplitFine):
        # Over-relax a shell around the change first (:mod:`._shell`): the first cycle then
        # removes much more of the warm start's residual.
        if hier.shell is None:
            hier.shell = Shell(prob.shape)
        if hier.shell.relax(fine.x, fine.m, bc, fine.s2, idx, count, loose):
            return hier.shell.radius(loose)
    fine.relax_around(b0, bc, const, idx, count)
    return 3  # (the 3x3x3 blocks: city-block distance up to 3)


def patch_mask(prob: Problem, hier: Hierarchy) -> tuple[np.ndarray, int] | None:
    """Patch the cached hierarchy around the cells where ``prob.free`` differs from its mask
    (:mod:`._patch`) instead of rebuilding its coarse levels; a large change rebuilds.

    Returns:
        (idx (cap, 3) unpadded, count) of the changed cells when they were listed, else None.
    """
    from psf_gym.poisson import hierarchy as hierarchy_mod
    from psf_gym.poisson import multigrid as mg

    prev = hier.last_free
    if (prev is None or not hier.levels or hier.levels[0].spacing != prob.spacing
            or not hierarchy_mod.PATCH):
        return None
    # (The cap keeps large changes off the serial patch kernels: on the 100^3 benchmark one
    # obstacle moved 1 cm changes 389 cells, all ten 5056.)
    cap = max(int(mg.PATCH_MAX_CHANGED * prob.free.size), mg.PATCH_MIN_CHANGED)
    idx = np.empty((cap, 3), dtype=np.int64)
    count = int(diff_mask_par(prob.free, prev, idx))
    if count > len(idx):
        return None
    if count:
        hier.patch(prob.free, idx, count)
    return idx, count


def load_warm_start(prob: Problem, hier: Hierarchy, nat: Level, fine, target, b0, bc: float,
                    const: bool, loose: bool, loaded: bool, resume: bool,
                    changed: tuple | None, restricted: bool, kept_rel: float) -> tuple | None:
    """Load ``prob.initial`` into ``target`` (the finest level, or its float32 twin for the
    loose update) and relax it around the changed cells.

    Args:
        loaded: The windowed update left its iterate in ``nat`` (natural layout).
        resume: ``initial`` is the previous loose solve's answer, whose float32 iterate is
            still in ``target.x`` (``hier.take_iterate``).
        changed: :func:`patch_mask`'s output.
        restricted, kept_rel: The rest of ``hier.take_iterate``'s record.

    Returns:
        The ``carried`` argument of :func:`.mixed.solve_loose` when the iterate and its
        restriction were carried over, else None.
    """
    from psf_gym.poisson import mixed

    carried_over = False
    if loaded:
        if fine is not nat:
            # The windowed update left its iterate in the natural-layout level 0.
            fine.load(fine.x, nat.x[1:-1, 1:-1, 1:-1])
        counts, bad = None, 0  # try_local checked ``initial`` already
    elif resume and changed is not None:
        # Carry the iterate over to the new mask instead of loading it (bitwise the load).
        counts, bad = None, 0
        idx, count = changed
        pidx = np.empty((max(count, 1), 3), dtype=np.int64)
        resume_changed(target.x, target.m, idx, count, pidx)
        changed, carried_over = (pidx, count), True
    elif fine is not nat:
        counts = np.empty(prob.shape[0], dtype=np.int64)
        bad = int(load_counting(target.x, prob.initial, target.m, counts))
    else:
        counts, bad = None, fine.load(fine.x, prob.initial)
    if bad:
        raise bad_initial_error(bad)
    # Also after a failed windowed update: ``initial`` may come from another mask than the
    # cached one, and its zero pattern shows where.
    region = relax_changed(prob, nat, target, b0, bc, const, counts, hier, loose,
                           changed if carried_over else None)
    if carried_over and restricted and mixed.CARRY_RESTRICTION:
        # The residual changed only within the relaxed region plus the stencil's reach.
        return changed[0], changed[1], region + 1, kept_rel
    return None
