"""The V-cycle on the small coarse levels as one compiled call.

Below level 2 of a 100³ hierarchy (13³, 7³, 4³ cells) a level's kernels take microseconds,
and a V-cycle there was mostly Python: ~26 method calls and numba dispatches per visit
(0.13 ms per visit against ~0.03 ms of kernels; a loose warm update visits twice per step, a
cold solve ~12 times). :func:`v_cycle` runs the same sequence of the same serial kernels in one
call, with the dense extrapolation and fold (bitwise their lists, see :mod:`._extrap` and
:mod:`._fold`), so the iterates are bitwise those of
:func:`~psf_gym.poisson.multigrid._correction_cycle`'s Python recursion (a test compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from psf_gym.poisson import _coarsen as co
from psf_gym.poisson import _stencil as st
from psf_gym.poisson.sor import box_optimal_omega


@njit(cache=True, fastmath=False)
def _v_cycle(xs, bs, ms, ds, dinvs, ths, s2, inv_s2, omega, last_omega, last_sweeps, nu_pre,
             nu_post, weight):
    # Level l of the tuples is the cycle's l-th level (0: where it starts, x = 0 there).
    n = len(xs)
    zero = s2[:1][0] * 0  # 0 in the levels' type
    for l in range(n - 1):
        x = xs[l]
        x[...] = 0
        st.rb_sweeps_ser(x, ms[l], bs[l], zero, False, dinvs[l], False, s2[l], omega, nu_pre)
        st.residual_restrict_ser(x, ms[l], bs[l], zero, False, ds[l], False, inv_s2[l],
                                 bs[l + 1], ms[l + 1])
        co.fold_blocked(bs[l + 1], ms[l + 1], weight)
    x = xs[n - 1]
    x[...] = 0
    st.rb_sweeps_ser(x, ms[n - 1], bs[n - 1], zero, False, dinvs[n - 1], False, s2[n - 1],
                     last_omega, last_sweeps)
    for l in range(n - 2, -1, -1):
        co.extrapolate_into_blocked_ser(xs[l + 1], ms[l + 1], ths[l + 1])
        st.prolong_add_ser(xs[l], ms[l], xs[l + 1])
        st.rb_sweeps_ser(xs[l], ms[l], bs[l], zero, False, dinvs[l], False, s2[l], omega,
                         nu_post)


def fusable(levels: list) -> bool:
    """Whether :func:`v_cycle` can run on ``levels`` (coarse, serial, one storage type)."""
    return all(lev.coarse and not lev.parallel and lev.x.dtype == levels[0].x.dtype
               for lev in levels)


def v_cycle(levels: list, omega: float, nu_pre: int, nu_post: int, last_sweeps: int,
            fold_weight: float) -> None:
    """Approximately solve ``A x = b`` on ``levels[0]`` from ``x = 0``: a V-cycle down to
    ``levels[-1]``, solved there by ``last_sweeps`` box-optimal SOR sweeps.

    Args:
        levels: Consecutive coarse levels (:func:`fusable`), ``levels[0].b`` already folded.
        omega: Smoother relaxation factor.
        nu_pre, nu_post: Sweeps before the restriction and after the prolongation.
        last_sweeps: Sweeps on the last level.
        fold_weight: Weight of the restricted residual's fold (``level.FOLD_WEIGHT``).
    """
    t = levels[0].x.dtype.type
    _v_cycle(tuple(lev.x for lev in levels), tuple(lev.b for lev in levels),
             tuple(lev.m for lev in levels), tuple(lev.d for lev in levels),
             tuple(lev.dinv for lev in levels), tuple(lev.th for lev in levels),
             np.array([lev.s2 for lev in levels], dtype=t),
             np.array([1.0 / lev.s2 for lev in levels], dtype=t), t(omega),
             t(box_optimal_omega(levels[-1].shape)), int(last_sweeps), int(nu_pre),
             int(nu_post), float(fold_weight))
