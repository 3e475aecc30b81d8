"""Fallback of the safety filter after an infeasible or failed QP.

``fallback="auto"``: if no sample sees an approaching obstacle (∂h/∂t ≥ 0 everywhere),
``BRAKE``: a kinematic arm at v = 0 keeps every point where it is, so no h can decrease over
the period — exactly safe, whereas any relaxed solution violates some row. If an obstacle
approaches, braking lets it run into a standing arm, so the least-violating velocity of the
slack-relaxed first-order QP (``RELAXED``: velocity and joint limits hard over the full
velocity box, the continuous-time CBF rows relaxed by one common slack σ ≥ 0 with a large
penalty) is returned instead. It is not certified for the sampled-data system;
``FilterResult.violation`` reports by how much its certified rows are violated.
``"brake"``/``"relax"`` force one policy. :func:`relaxed_fallback` acts on a
:class:`~psf_gym.filter.SafetyFilter` ``f`` (its relaxed builder and solver, rows and box).
"""

from __future__ import annotations

import math

import numpy as np

from psf_gym.filter.escape import VERIFY_TOL
from psf_gym.filter.result import FilterStatus
from psf_gym.filter.solvers import SolveStatus


def relaxed_fallback(f, ctx, v_nom, approaching: bool):
    """(v (n,) [rad/s], status, solver time [s], clf slack) after an infeasible or failed QP.

    With an approaching obstacle the relaxed QP is the paper's continuous-time
    MC-CBF-QP (rows ∇hᵀJv + ∂h/∂t ≥ −αh, no sampled-data margin) over the full velocity
    box, every row relaxed by one common slack σ: the velocity that best outruns the
    obstacle to first order. No certified velocity exists at this point, and a
    least-violation measured with the margin (which grows ~quadratically with the
    speed) prefers slow motion exactly when an obstacle closing in needs speed: in the
    moving-obstacle suite that choice let the arm be cornered (2 of 144 episodes
    collided, 29% of the steps relaxed); this one got out of the way (0 of 24 on the
    same seeds, 14% relaxed; see ``benchmarks/safety_suite.py``).

    Args:
        f: The :class:`~psf_gym.filter.SafetyFilter`.
        ctx: This call's :class:`~psf_gym.filter.base.FilterContext`.
        v_nom: (n,) nominal joint velocity [rad/s].
        approaching: Whether some sample sees ∂h/∂t < 0.
    """
    mode = f.params.fallback
    if mode == "brake" or (mode == "auto" and not approaching):
        return f._zeros.copy(), FilterStatus.BRAKE, 0.0, 0.0
    rows = f.relaxed.rows_of(f.cbf)
    box = f._box
    if approaching and box is not None:
        floor = box.fraction
        box.set_floor(1.0)
        try:
            qp = f.relaxed.build(ctx, v_nom)
        finally:
            box.set_floor(floor)
        qp.A[rows, qp.layout.s] = 0.0  # first-order rows: no margin, s free in [0, 1]
    else:
        qp = f.relaxed.build(ctx, v_nom)
        f.cbf.use_secant(qp, rows.start)
    out = f.relaxed_solver.solve(qp)
    lay = f.relaxed.layout
    if out.status is SolveStatus.OPTIMAL and math.isfinite(sum(out.x.tolist())):
        x = out.x
        hard = max(float(np.max(qp.lo - x)), float(np.max(x - qp.hi)))
        if hard <= VERIFY_TOL:
            v = np.minimum(np.maximum(x[:lay.n], qp.lo[:lay.n]), qp.hi[:lay.n])
            d = float(x[lay.delta]) if lay.clf else 0.0
            return v, FilterStatus.RELAXED, out.time, d
    return f._zeros.copy(), FilterStatus.BRAKE, out.time, 0.0
