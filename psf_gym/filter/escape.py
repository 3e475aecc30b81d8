"""Escape search of the safety filter: a certified velocity when the configured QP has none.

An approaching obstacle can make the QP in the filter's configured speed box infeasible
(standing still lets it run into the arm), while a faster velocity would recede in time. The
sampled-data margin grows about quadratically with the speed, which the QP's linear s column
can only represent conservatively, so :func:`escape` searches instead: a full-box QP whose
rows carry fixed-point-refined constant margins, then :func:`line_search` along directions
that move the most demanding samples straight up their gradients. Every answer is certified
by :meth:`~psf_gym.filter.constraints.SampleCBF.verify` with the exact margin K_i(v), so the
search heuristics never enter the guarantee. Both functions act on a
:class:`~psf_gym.filter.SafetyFilter` ``f`` (its builder, solver, rows and buffers).
"""

from __future__ import annotations

import numpy as np

from psf_gym.filter.solvers import SolveStatus

ESCAPE_ITERATIONS = 12  # margin refinements of the full-box search (see escape)
ESCAPE_GROWTH = 0.1  # over-relaxation of those refinements
LINE_SEARCH_STEPS = tuple(np.geomspace(0.05, 3.0, 30))  # [m/s] (see line_search)
_STEPS = np.array(LINE_SEARCH_STEPS)
ESCAPE_SAMPLES = 3  # samples whose gradients give the search directions
VERIFY_TOL = 1e-6  # as in the filter: a larger violation is not certified


def escape(f, ctx, v_nom):
    """Search a certified velocity in the full box when the configured QP has none.

    The box widens to v_max (an approaching obstacle may need more speed than the
    floor allows) and each CBF row i carries a constant margin μ_i instead of the
    s column, refined by fixed-point iteration: μ⁰ = 0, then μ_i ← max(μ_i, (dt/2)·
    K_i(v_k)·(1 + ESCAPE_GROWTH)) at the last solution v_k. The margin is ≈ quadratic
    in the speed, so from the slow end the iterates rise to the slowest escape the QP
    direction allows. Only an answer that ``SampleCBF.verify`` certifies with the exact
    bound K_i(v) (rows without μ) is accepted, so the iteration is a search, not part of
    the guarantee. Returns (v or None, last solver output, the QP, solver time);
    the box is restored to the configured floor.
    """
    box, base = f._box, f._box.fraction
    rows, spent = f._rows, 0.0
    out = v = None
    box.set_floor(1.0)
    try:
        qp = f.builder.build(ctx, v_nom)
        qp.A[rows, qp.layout.s] = 0.0
        lower = qp.lower[rows].copy()
        mu = np.zeros_like(lower)
        for _ in range(ESCAPE_ITERATIONS):
            qp.lower[rows] = lower + mu
            out = f.solver.solve(qp)
            spent += out.time
            qp.lower[rows] = lower
            if out.status is not SolveStatus.OPTIMAL:
                break
            v = f._certified(ctx, out, qp)
            if v is not None:
                break
            np.maximum(mu, f._margin * (1.0 + ESCAPE_GROWTH), out=mu)
        if v is None:
            v = line_search(f, ctx, qp, v_nom)
            out = out if v is None or out is None else \
                out._replace(x=f.builder.lift(v).copy())
    finally:
        box.set_floor(base)
    if v is None:
        qp = f.builder.build(ctx, v_nom)  # the configured QP, for reporting
    return v, out, qp, spent

def line_search(f, ctx, qp, v_nom):
    """v_nom + λ·d, then λ·d, along directions d that move the most demanding samples
    straight up their gradients.

    The QP's least-|v − v_nom| direction also moves those samples sideways, and the
    margin charges the whole speed |J v|², so it can miss an escape that exists. Each d
    is a damped least-squares solution of J_k d = ∇h_k/|∇h_k| for the
    :data:`ESCAPE_SAMPLES` most demanding rows, alone and stacked. λ runs over
    :data:`LINE_SEARCH_STEPS` [m/s of those samples]; the first v inside the box that
    ``SampleCBF.verify`` certifies exactly is returned, else None (and the filter's
    relaxed fallback takes over).
    """
    rows, n = f._rows, f.n
    demand = qp.lower[rows] - qp.A[rows, :n] @ v_nom
    worst = np.argsort(demand)[::-1][:ESCAPE_SAMPLES]
    worst = worst[np.linalg.norm(ctx.gradient[worst], axis=1) > 0.0]
    if worst.size == 0:
        return None
    g = ctx.gradient[worst] / np.linalg.norm(ctx.gradient[worst], axis=1)[:, None]
    groups = [[k] for k in range(worst.size)] + ([list(range(worst.size))]
                                                  if worst.size > 1 else [])
    v = np.empty(n)
    for grp in groups:
        J = ctx.jacobians[worst[grp]].reshape(-1, n)
        d = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(J.shape[0]), g[grp].reshape(-1))
        d /= max(float(np.linalg.norm(ctx.jacobians[worst[grp[0]]] @ d)), 1e-12)
        # From the command first, then from rest (once when the command is rest: a robot
        # held still while obstacles come at it, where the second scan only repeated the first).
        for base in (v_nom, f._zeros) if np.any(v_nom) else (v_nom,):
            # One compiled call per (d, base): the steps, their box test, lift and exact
            # check (up to 240 Python-level verify calls per search otherwise, ~10 ms).
            if f.cbf.scan(ctx, qp, rows.start, base, d, _STEPS, *f.builder.lift_target,
                          f._margin, VERIFY_TOL, v) >= 0:
                return v
    return None
