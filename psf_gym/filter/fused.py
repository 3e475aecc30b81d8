"""Fused hot path of :meth:`SafetyFilter.filter`: from q to the verified QP in one compiled call.

The reference path (``SafetyFilter.filter(..., reference=True)``) runs the stages as separate
calls: kinematics, the PSF query, ``_prepare``, the local field bounds, every constraint's
``fill_bounds``/``fill`` through :class:`~psf_gym.filter.qp.QPBuilder`, then the lift and the
exact verification of v_nom. Each is a small compiled kernel, and at 40–200 rows the Python
glue between them (argument unboxing, NamedTuples, temporaries) costs more than their
arithmetic. :func:`_front` calls the very same kernels in the same order (the kinematics
through :func:`~psf_gym.robot.kinematics.point_kinematics_into`, its allocation-free twin),
so the QP it leaves in the builder's :class:`~psf_gym.filter.base.QPData` and the cbf's
per-row coefficients are bit-identical to the reference ones (no ``fastmath``), and every
later stage (solve, secant re-solve, escape, fallbacks) runs unchanged on them.

Dispatch: numba unboxes each array argument separately (~150 ns), so the ~60 arrays the
step reads live in one :class:`~psf_gym.filter.arena.Arena` (three flat buffers); the
filter's, the cbf's and the builder's buffers are views of it. The field's arrays and
bounds are looked up once per coefficient array (``update``/``reset`` replace it).

It covers a :class:`~psf_gym.robot.RobotModel` with a :class:`~psf_gym.field.SafetyFunction`
(exact types: a subclass may override ``query``) and no CLF target in the call; anything else,
and the rare calls whose reach boxes are too wide for the block cache or whose points leave the
finite range, take the reference path.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym._field_kernels import _fast_range
from psf_gym.field_bounds import _box_bounds
from psf_gym.filter.arena import view1, view2, view3
from psf_gym.filter.base import INF, intersect_box
from psf_gym.filter.certify import _certify, exact_violation, violation_lower_bound
from psf_gym.filter.constraints import _cbf_rows
from psf_gym.filter.limits import _joint_box, _speed_box, _speed_rows
from psf_gym.filter.margin import reach_all
from psf_gym.filter.qp import _lift, _report
from psf_gym.robot.kinematics import point_kinematics_into

#: Outcomes of :func:`_front`.
SOLVE, NOMINAL, NONFINITE, UNSUPPORTED = 0, 1, 2, 3
# Slots of the scalar parameter arrays (float ``par``, int ``ipar``) of _front.
_STALE, _LEVEL, _BSPEED, _DT, _EPS0, _CONST, _LIP, _JALPHA = range(8)
_R0, _R1, _MODE, _LOCAL, _SCOL, _DCOL, _CLFROW, _CBFROW, _SPEEDROW = range(9)
#: Entries of the step's :class:`~psf_gym.filter.arena.Arena`, in layout order: constants
#: (kinematic chain and samples, constraint limits), then the per-call buffers.
ENTRIES = ("par", "rot0", "pos0", "axis", "frot", "fpos", "pts", "alpha", "neg_vmax", "vmax",
           "box_vmax", "q_min", "q_max", "jl_vmax", "vabs", "pos", "jac", "value", "gradient",
           "rate", "h", "dhdt", "reach", "hess", "grad_r", "dbar", "c", "secant", "nominal",
           "margin", "A", "blower", "bupper", "f", "x", "ipar", "parent", "idx_q", "fjoint",
           "plink", "order", "prismatic", "csup", "support", "wide")
(E_PAR, E_ROT0, E_POS0, E_AXIS, E_FROT, E_FPOS, E_PTS, E_ALPHA, E_NEG_VMAX, E_VMAX,
 E_BOX_VMAX, E_Q_MIN, E_Q_MAX, E_JL_VMAX, E_VABS, E_POS, E_JAC, E_VALUE, E_GRADIENT,
 E_RATE, E_H, E_DHDT, E_REACH, E_HESS, E_GRAD_R, E_DBAR, E_C, E_SECANT, E_NOMINAL,
 E_MARGIN, E_A, E_BLOWER, E_BUPPER, E_F, E_X, E_IPAR, E_PARENT, E_IDX_Q, E_FJOINT,
 E_PLINK, E_ORDER, E_PRISMATIC, E_CSUP, E_SUPPORT, E_WIDE) = range(len(ENTRIES))


@nb.njit(cache=True, fastmath=False)
def _kinematics(q, fb, ib, bb, lay, pos, jac):
    """:func:`~psf_gym.robot.kinematics.point_kinematics_into` on the arena's chain and
    samples, into ``pos`` and ``jac``; returns its status."""
    return point_kinematics_into(q, view1(ib, lay, E_PARENT), view3(fb, lay, E_ROT0),
                                 view2(fb, lay, E_POS0), view2(fb, lay, E_AXIS),
                                 view1(bb, lay, E_PRISMATIC), view1(ib, lay, E_IDX_Q),
                                 view2(bb, lay, E_CSUP), view1(ib, lay, E_FJOINT),
                                 view3(fb, lay, E_FROT), view2(fb, lay, E_FPOS),
                                 view1(ib, lay, E_PLINK), view2(fb, lay, E_PTS), pos, jac)


@nb.njit(cache=True, fastmath=False)
def _front(q, v_nom, fb, ib, bb, lay, floor, field, cache):
    """Kinematics → field → rows → exact check of v_nom; returns (outcome, approaching).

    ``fb``, ``ib``, ``bb`` and ``lay`` are the float, int and bool buffers and the layout
    of the step's arena (:data:`ENTRIES`), ``floor`` (n,) the speed box's floor [rad/s],
    ``field`` (h, prev, dt_inv, lower, inv) and ``cache`` the block cache's ``kernel_arrays``.
    """
    fh, fprev, fdt, flower, finv = field
    bh, blocks, blower, binv = cache
    par, ipar = view1(fb, lay, E_PAR), view1(ib, lay, E_IPAR)
    r0, r1, scol, dcol = ipar[_R0], ipar[_R1], ipar[_SCOL], ipar[_DCOL]
    dt, lip = par[_DT], par[_LIP]
    support, alpha = view2(bb, lay, E_SUPPORT), view1(fb, lay, E_ALPHA)
    pos, jac = view2(fb, lay, E_POS), view3(fb, lay, E_JAC)
    val, grad, rate = view1(fb, lay, E_VALUE), view2(fb, lay, E_GRADIENT), view1(fb, lay, E_RATE)
    h, dhdt, reach = view1(fb, lay, E_H), view1(fb, lay, E_DHDT), view1(fb, lay, E_REACH)
    hess_r, grad_r, wide = view1(fb, lay, E_HESS), view1(fb, lay, E_GRAD_R), view1(bb, lay, E_WIDE)
    A, f, x = view2(fb, lay, E_A), view1(fb, lay, E_F), view1(fb, lay, E_X)
    nx = x.shape[0]
    qlo, qhi = view1(fb, lay, E_BLOWER), view1(fb, lay, E_BUPPER)
    lo, hi, lower, upper = qlo[:nx], qhi[:nx], qlo[nx:], qhi[nx:]
    if _kinematics(q, fb, ib, bb, lay, pos, jac) != 0:
        return UNSUPPORTED, False
    if _fast_range(fh, fprev, fdt, True, flower, finv, pos, val, grad, rate, 0,
                   pos.shape[0]):
        return UNSUPPORTED, False
    bspeed = par[_BSPEED]
    if bspeed > 0.0:  # SafetyFunction.query's worst case for a moving boundary
        for i in range(val.shape[0]):
            g2 = grad[i, 0] * grad[i, 0] + grad[i, 1] * grad[i, 1] + grad[i, 2] * grad[i, 2]
            rate[i] = min(rate[i], -bspeed * np.sqrt(g2))
    finite, approaching = _prepare(val, grad, rate, r0, r1, ipar[_MODE], par[_STALE], h, dhdt)
    if not finite:
        return NONFINITE, approaching
    if par[_LEVEL] > 0.0:
        for i in range(h.shape[0]):
            h[i] -= par[_LEVEL]
    jb, gb = jac[r0:r1], grad[r0:r1]
    if ipar[_LOCAL]:
        reach_all(jb, support, view1(fb, lay, E_VABS), dt, reach)
        _box_bounds(bh, blocks, blower, binv, pos[r0:r1], reach, grad_r, hess_r, wide)
        for i in range(wide.shape[0]):
            if wide[i]:
                return UNSUPPORTED, approaching
    # QPBuilder.build with the constraint order VelocityLimit, NominalSpeedBox, JointPosition-
    # Limit, SpeedScale, SampleCBF, EndEffectorCLF (vacuous: no target in a fused call)
    lo[:] = -INF
    hi[:] = INF
    intersect_box(lo, hi, view1(fb, lay, E_NEG_VMAX), view1(fb, lay, E_VMAX))
    if scol >= 0:
        _speed_box(lo, hi, v_nom, floor, view1(fb, lay, E_BOX_VMAX))
    _joint_box(lo, hi, q, view1(fb, lay, E_Q_MIN), view1(fb, lay, E_Q_MAX), par[_JALPHA],
               view1(fb, lay, E_JL_VMAX))
    if scol >= 0:
        lo[scol], hi[scol] = 0.0, 1.0
    if dcol >= 0:
        lo[dcol], hi[dcol] = 0.0, 0.0
        A[ipar[_CLFROW], :] = 0.0
        lower[ipar[_CLFROW]], upper[ipar[_CLFROW]] = -INF, INF
    if scol >= 0:
        _speed_rows(A, lower, upper, lo, hi, ipar[_SPEEDROW], scol)
    rc0 = ipar[_CBFROW]
    dbar = view2(fb, lay, E_DBAR)
    _cbf_rows(h, gb, dhdt, jb, alpha, par[_EPS0], support, dt, hess_r, grad_r, lip,
              par[_CONST], lo, hi, v_nom, A, lower, upper, rc0, scol, dbar,
              view2(fb, lay, E_C), view1(fb, lay, E_SECANT), view1(fb, lay, E_NOMINAL))
    for j in range(v_nom.shape[0]):
        f[j] = -v_nom[j]
    _lift(v_nom, lo, hi, x, scol, dcol, -1, 0.0)
    # most calls near obstacles need the QP, and their margins at v_nom are never read
    # (the certification at the solver's x rewrites them): skip them when rows fail anyway
    if violation_lower_bound(A, lower, upper, lo, hi, x, rc0, rc0 + h.shape[0], scol) > 0.0:
        return SOLVE, approaching
    viol = exact_violation(A, lower, upper, lo, hi, x, rc0, rc0 + h.shape[0], scol, jb, gb,
                           support, dbar, dt, hess_r, grad_r, lip, view1(fb, lay, E_MARGIN))
    return (NOMINAL if viol <= 0.0 else SOLVE), approaching


@nb.njit(cache=True, fastmath=False)
def _prepare(value, gradient, dhdt, r0, r1, mode, stale, h_out, dhdt_out):
    """Copy h and the rows' ∂h/∂t of the movable block; False if any field output is non-finite."""
    finite = True
    approaching = False
    for i in range(r0, r1):
        d = dhdt[i]
        if mode == 0:
            d = min(d, 0.0)
        elif mode == 2:
            d = 0.0
        h = value[i] + (stale * d if stale > 0.0 else 0.0)
        g = gradient[i, 0] + gradient[i, 1] + gradient[i, 2]
        finite = finite and np.isfinite(h) and np.isfinite(g) and np.isfinite(d)
        approaching = approaching or d < 0.0
        h_out[i - r0], dhdt_out[i - r0] = h, d
    return finite, approaching


@nb.njit(cache=True, fastmath=False)
def outputs(A, lower, v, rc0, margin, tol, value, r0, order, h_out, active_out, margin_out):
    """FilterResult arrays in the caller's sample order; returns min h of the movable block.

    ``value`` (N,) is h in the kinematics order, ``margin`` (M,) the block's certified
    margins at ``v``; ``order`` maps caller index → kinematics index (empty: identity).
    Activity as in :meth:`~psf_gym.filter.qp.QPBuilder.report`.
    """
    m = margin.shape[0]
    act = np.zeros(m, dtype=np.bool_)
    _report(A, lower, v, rc0, rc0 + m, margin, tol, act)
    for k in range(value.shape[0]):
        src = order[k] if order.shape[0] else k
        h_out[k] = value[src]
        inside = r0 <= src < r0 + m
        active_out[k] = act[src - r0] if inside else False
        margin_out[k] = margin[src - r0] if inside else 0.0
    h_min = np.inf
    for i in range(r0, r0 + m):
        h_min = min(h_min, value[i])
    return h_min


@nb.njit(cache=True, fastmath=False)
def _finish(x, fb, ib, bb, lay, verify_tol, active_tol, v_out, h_out, active_out, margin_out):
    """Certify the solver's x (:func:`~psf_gym.filter.certify._certify`) and, if certified,
    write the result arrays (:func:`outputs`); returns (violation, h_min). The arena is
    the one :func:`_front` filled for this call."""
    par, ipar = view1(fb, lay, E_PAR), view1(ib, lay, E_IPAR)
    r0, r1, scol, rc0 = ipar[_R0], ipar[_R1], ipar[_SCOL], ipar[_CBFROW]
    A, nx = view2(fb, lay, E_A), view1(fb, lay, E_X).shape[0]
    qlo, qhi = view1(fb, lay, E_BLOWER), view1(fb, lay, E_BUPPER)
    lower, margin = qlo[nx:], view1(fb, lay, E_MARGIN)
    m = margin.shape[0]
    viol = _certify(A, lower, qhi[nx:], qlo[:nx], qhi[:nx], x, rc0, rc0 + m, scol,
                    view3(fb, lay, E_JAC)[r0:r1], view2(fb, lay, E_GRADIENT)[r0:r1],
                    view2(bb, lay, E_SUPPORT), view2(fb, lay, E_DBAR), par[_DT],
                    view1(fb, lay, E_HESS), view1(fb, lay, E_GRAD_R), par[_LIP], margin, v_out)
    if not viol <= verify_tol:
        return viol, np.nan
    return viol, outputs(A, lower, v_out, rc0, margin, active_tol, view1(fb, lay, E_VALUE), r0,
                         view1(ib, lay, E_ORDER), h_out, active_out, margin_out)
