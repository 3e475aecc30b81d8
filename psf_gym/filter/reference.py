"""The safety filter's reference front end: the QP built stage by stage.

:func:`reference_front` runs kinematics, the field query, the local bounds, the constraint
objects' row assembly and the exact check of v_nom one after the other. The fused kernel
(:mod:`psf_gym.filter.fused`) leaves bit for bit the same QP in one compiled call; this path
is taken for ``filter(..., reference=True)``, for robots and fields the kernel does not cover
and for a CLF target. Both functions act on a :class:`~psf_gym.filter.SafetyFilter` ``f``.
"""

from __future__ import annotations

import numpy as np

from psf_gym.filter.base import FilterContext
from psf_gym.filter.fused import NOMINAL, NONFINITE, SOLVE, _prepare
from psf_gym.filter.local_bounds import (
    dhdt_lipschitz,
    global_bounds,
    local_field_bounds,
    uses_local_bounds,
)
from psf_gym.filter.margin import reach_all


def sample_bounds(f, psf, pos, jac):
    """(M_h, L_h, L_t): per-sample local bounds (M,) over the reach of one hold period when
    the field exposes its coefficients and no override is given, else scalars.

    Args:
        f: The :class:`~psf_gym.filter.SafetyFilter`.
        psf: The field.
        pos: (M, 3) movable sample positions [m].
        jac: (M, 3, n) their Jacobians [m/rad].
    """
    p = f.params
    if uses_local_bounds(p, psf):
        reach = f._reach  # |y(τ) − y(0)| ≤ dt·Σ_j d̄_j v_max,j [m]
        reach_all(jac, f.cbf.support, f._v_max, p.dt, reach)
        grad, hess = local_field_bounds(psf, pos, reach)
        return hess, grad, dhdt_lipschitz(p, psf)
    return global_bounds(p, psf)


def reference_front(f, q, v_nom, psf, stale: float, ee_target):
    """Everything up to the QP solve: (outcome, approaching, h (N,), ctx or None).

    Args:
        f: The :class:`~psf_gym.filter.SafetyFilter`; its builder's QP is filled in place.
        q: (n,) joint positions [rad].
        v_nom: (n,) nominal joint velocity [rad/s].
        psf: Field with ``query(points)``.
        stale: Time [s] from the field's ``t`` to the call's.
        ee_target: (3,) CLF target [m], or None.

    Returns:
        ``outcome`` is ``NONFINITE`` (no context), ``NOMINAL`` (v_nom is certified) or
        ``SOLVE`` (:mod:`psf_gym.filter.fused`'s codes).
    """
    pos, jac = f.robot.kinematics(q, f._kin_samples)
    fq = psf.query(pos)
    b = f._block
    h_all = fq.value
    h, dhdt = f._h, f._dhdt
    finite, approaching = _prepare(h_all, fq.gradient, fq.dhdt, b.start, b.stop, f._mode,
                                   stale, h, dhdt)
    if not finite:
        return NONFINITE, approaching, h_all, None
    grad, jac = fq.gradient[b], jac[b]
    if f.params.level > 0.0:
        h -= f.params.level
    hess, gbound, lip = sample_bounds(f, psf, pos[b], jac)
    ee = (None, None, None)
    if f.clf is not None and ee_target is not None:
        ee = (f.robot.ee_position(q), f.robot.ee_jacobian(q),
              np.asarray(ee_target, dtype=np.float64).reshape(3))
    ctx = FilterContext(q, h, grad, dhdt, jac, hess, gbound, lip, *ee, v_nom)
    qp = f.builder.build(ctx, v_nom)
    if f.cbf.verify(ctx, qp, f._rows.start, f.builder.lift(v_nom), f._margin) <= 0.0:
        return NOMINAL, approaching, h_all, ctx
    return SOLVE, approaching, h_all, ctx
