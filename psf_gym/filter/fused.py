"""Fused hot path of :meth:`SafetyFilter.filter`: from q to the verified QP in one compiled call.

The reference path (``SafetyFilter.filter(..., reference=True)``) runs the stages as separate
calls: kinematics, the PSF query, ``_prepare``, the local field bounds, every constraint's
``fill_bounds``/``fill`` through :class:`~psf_gym.filter.qp.QPBuilder`, then the lift and the
exact verification of v_nom. Each is a small compiled kernel, and at 40–200 rows the Python
glue between them (argument unboxing, NamedTuples, temporaries) costs more than their
arithmetic. :func:`_front` calls the very same kernels in the same order on buffers owned by
:class:`FusedStep`, so the QP it leaves in the builder's :class:`~psf_gym.filter.base.QPData`
and the cbf's per-row coefficients are bit-identical to the reference ones (no ``fastmath``),
and every later stage (solve, secant re-solve, escape, fallbacks) runs unchanged on them.

It covers a :class:`~psf_gym.robot.RobotModel` with a :class:`~psf_gym.field.SafetyFunction`
(exact types: a subclass may override ``query``) and no CLF target in the call; anything else,
and the rare calls whose reach boxes are too wide for the block cache or whose points leave the
finite range, take the reference path.
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np

from psf_gym.field import SafetyFunction, _eval_range
from psf_gym.field_bounds import _box_bounds
from psf_gym.filter.base import INF, FilterContext, intersect_box
from psf_gym.filter.certify import _certify, exact_violation
from psf_gym.filter.constraints import _cbf_rows, _joint_box, _speed_box, _speed_rows
from psf_gym.filter.local_bounds import dhdt_lipschitz, global_bounds, uses_local_bounds
from psf_gym.filter.margin import reach_all
from psf_gym.filter.qp import _lift, _report
from psf_gym.filter.result import FilterResult, FilterStatus
from psf_gym.robot.kinematics import point_kinematics
from psf_gym.robot.model import RobotModel

#: Outcomes of :func:`_front`.
SOLVE, NOMINAL, NONFINITE, UNSUPPORTED = 0, 1, 2, 3
# Slots of the scalar parameter arrays (float ``par``, int ``ipar``) of _front.
_STALE, _LEVEL, _BSPEED, _DT, _EPS0, _CONST, _LIP, _JALPHA = range(8)
_R0, _R1, _MODE, _LOCAL, _SCOL, _DCOL, _CLFROW, _CBFROW, _SPEEDROW = range(9)


@nb.njit(cache=True, fastmath=False)
def _front(q, v_nom, kin, field, cache, cons, buf, qp, par, ipar):
    """Kinematics → field → rows → exact check of v_nom; returns (outcome, approaching).

    Tuples group the arguments: ``kin`` the 12 constants of ``point_kinematics`` after q,
    ``field`` (h, rate, lower, inv), ``cache`` the block cache's ``kernel_arrays``, ``cons``
    the constraints' constants, ``buf`` the per-call buffers, ``qp`` (A, lower, upper, lo,
    hi, f, x) of the builder; see :class:`FusedStep` for their order.
    """
    (parent, rot0, pos0, axis, prismatic, idx_q, csup, fjoint, frot, fpos, plink, pts) = kin
    fh, frate, flower, finv = field
    bh, blocks, filled, blower, binv = cache
    support, alpha, neg_vmax, vmax, box_floor, box_vmax, q_min, q_max, jl_vmax, vabs = cons
    (pos, jac, val, grad, rate, h, dhdt, reach, hess_r, grad_r, wide, dbar, c, secant,
     nominal, margin) = buf
    A, lower, upper, lo, hi, f, x = qp
    r0, r1, scol, dcol = ipar[_R0], ipar[_R1], ipar[_SCOL], ipar[_DCOL]
    dt, lip = par[_DT], par[_LIP]
    p, jk, status = point_kinematics(q, parent, rot0, pos0, axis, prismatic, idx_q, csup,
                                     fjoint, frot, fpos, plink, pts, True)
    if status != 0:
        return UNSUPPORTED, False
    pos[:] = p
    jac[:] = jk
    if _eval_range(fh, frate, True, flower, finv, pos, val, grad, rate, 0, pos.shape[0]):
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
        reach_all(jb, support, vabs, dt, reach)
        _box_bounds(bh, blocks, filled, blower, binv, pos[r0:r1], reach, grad_r, hess_r, wide)
        for i in range(wide.shape[0]):
            if wide[i]:
                return UNSUPPORTED, approaching
    # QPBuilder.build with the constraint order VelocityLimit, NominalSpeedBox, JointPosition-
    # Limit, SpeedScale, SampleCBF, EndEffectorCLF (vacuous: no target in a fused call)
    lo[:] = -INF
    hi[:] = INF
    intersect_box(lo, hi, neg_vmax, vmax)
    if scol >= 0:
        _speed_box(lo, hi, v_nom, box_floor, box_vmax)
    _joint_box(lo, hi, q, q_min, q_max, par[_JALPHA], jl_vmax)
    if scol >= 0:
        lo[scol], hi[scol] = 0.0, 1.0
    if dcol >= 0:
        lo[dcol], hi[dcol] = 0.0, 0.0
        A[ipar[_CLFROW], :] = 0.0
        lower[ipar[_CLFROW]], upper[ipar[_CLFROW]] = -INF, INF
    if scol >= 0:
        _speed_rows(A, lower, upper, lo, hi, ipar[_SPEEDROW], scol)
    rc0 = ipar[_CBFROW]
    _cbf_rows(h, gb, dhdt, jb, alpha, par[_EPS0], support, dt, hess_r, grad_r, lip,
              par[_CONST], lo, hi, v_nom, A, lower, upper, rc0, scol, dbar, c, secant, nominal)
    for j in range(v_nom.shape[0]):
        f[j] = -v_nom[j]
    _lift(v_nom, lo, hi, x, scol, dcol, -1, 0.0)
    viol = exact_violation(A, lower, upper, lo, hi, x, rc0, rc0 + h.shape[0], scol, jb, gb,
                           support, dbar, dt, hess_r, grad_r, lip, margin)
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
def _finish(x, qp, jb, gb, support, dbar, dt, hess, grad_r, lip, margin, verify_tol, scol, rc0,
            active_tol, value, r0, order, v_out, h_out, active_out, margin_out):
    """Certify the solver's x (:func:`~psf_gym.filter.certify._certify`) and, if certified,
    write the result arrays (:func:`outputs`); returns (violation, h_min)."""
    A, lower, upper, lo, hi, _, _ = qp
    m = margin.shape[0]
    viol = _certify(A, lower, upper, lo, hi, x, rc0, rc0 + m, scol, jb, gb, support, dbar, dt,
                    hess, grad_r, lip, margin, v_out)
    if not viol <= verify_tol:
        return viol, np.nan
    return viol, outputs(A, lower, v_out, rc0, margin, active_tol, value, r0, order, h_out,
                         active_out, margin_out)


class FusedStep:
    """Buffers and constants of :func:`_front` for one :class:`SafetyFilter` ``filt``."""

    def __init__(self, filt) -> None:
        p, robot = filt.params, filt.robot
        self.enabled = type(robot) is RobotModel  # its kinematics is what the kernel fuses
        kin_samples = filt._kin_samples
        N, n, M = len(kin_samples.link), p.n, filt._h.shape[0]
        self._kin = robot.kernel_arguments(kin_samples) if self.enabled else None
        b = filt._block
        cons = {type(c).__name__: c for c in filt.constraints}
        vel, jl, box = cons["VelocityLimit"], cons["JointPositionLimit"], filt._box
        self._box = box
        self._cons_head = (filt.cbf.support, filt.cbf.alpha, vel._neg, vel.v_max)
        self._cons_tail = (jl.q_min, jl.q_max, jl.v_max, filt._v_max)
        self.pos, self.jac = np.zeros((N, 3)), np.zeros((N, 3, n))
        self.value, self.gradient, self.rate = np.zeros(N), np.zeros((N, 3)), np.zeros(N)
        self._jb, self._gb = self.jac[b], self.gradient[b]  # the movable block, as views
        self.hess, self.grad_bound = np.zeros(M), np.zeros(M)
        self._wide = np.zeros(M, dtype=np.bool_)
        cbf = filt.cbf
        self._buf = (self.pos, self.jac, self.value, self.gradient, self.rate, filt._h,
                     filt._dhdt, filt._reach, self.hess, self.grad_bound, self._wide, cbf.dbar,
                     cbf.c, cbf.secant, cbf.nominal, filt._margin)
        qp = filt.builder.qp
        self._qp = (qp.A, qp.lower, qp.upper, qp.lo, qp.hi, qp.f, filt.builder._x)
        lay = filt.builder.layout
        self._par = np.array([0.0, p.level, 0.0, p.dt or 0.0, p.robustness, cbf.const, 0.0,
                              jl.alpha])
        clf_row = filt.builder.rows_of(filt.clf).start if filt.clf is not None else -1
        speed_row = next((off for c, off in zip(filt.builder.constraints,
                                                filt.builder.offsets, strict=True)
                          if type(c).__name__ == "SpeedScale"), -1)
        self._ipar = np.array([b.start, b.stop, filt._mode, 0, lay.s, lay.delta, clf_row,
                               filt._rows.start, speed_row], dtype=np.int64)
        # stands in for the block cache without local bounds (never read); read-only like a
        # field's coefficients, so both cases share one compiled specialization of _front
        self._no_cache = (np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 9)),
                          np.zeros((0, 0, 0), dtype=np.bool_), np.zeros(3), 1.0)
        self._no_cache[0].setflags(write=False)

    def supports(self, psf, ee_target) -> bool:
        """Whether this call can take the fused path."""
        return self.enabled and ee_target is None and type(psf) is SafetyFunction

    def run(self, filt, q, v_nom, psf, stale: float) -> tuple[int, bool]:
        """Fill the builder's QP for this call; (outcome, approaching) as in :func:`_front`.

        With local bounds the per-row (M_h, L_h) come from the field's block cache inside
        the kernel; otherwise the filter's scalar bounds are broadcast into the rows first.
        """
        par, ipar = self._par, self._ipar
        par[_STALE] = stale
        par[_BSPEED] = psf.boundary_speed
        local = uses_local_bounds(filt.params, psf)
        ipar[_LOCAL] = local
        if local:
            par[_LIP] = dhdt_lipschitz(filt.params, psf)
            cache = psf.block_bounds().kernel_arrays()
        else:
            hess, grad, par[_LIP] = global_bounds(filt.params, psf)
            self.hess.fill(hess)
            self.grad_bound.fill(grad)
            cache = self._no_cache
        box = self._box
        floor = box.floor if box is not None else self._no_cache[3]
        box_vmax = box.v_max if box is not None else self._no_cache[3]
        cons = (*self._cons_head, floor, box_vmax, *self._cons_tail)
        return _front(q, v_nom, self._kin, psf.kernel_arrays(), cache, cons, self._buf,
                      self._qp, par, ipar)

    def context(self, filt, q, v_nom) -> FilterContext:
        """The :class:`FilterContext` of the call :meth:`run` just prepared (views)."""
        return FilterContext(q, filt._h, self._gb, filt._dhdt, self._jb, self.hess,
                             self.grad_bound, self._par[_LIP], None, None, None, v_nom)

    def finish(self, filt, x, qp_time: float, clf_slack: float, t0: float,
               nominal_valid: bool, verify_tol: float, active_tol: float):
        """The SOLVED :class:`FilterResult` of the solver's x (nx,) if the exact margin
        certifies it, in one compiled call; else None (``filt._margin`` then holds the
        margins at x, as after ``SampleCBF.verify``)."""
        N, n, b = filt.params.num_samples, filt.n, filt._block
        v, h, active, full = np.empty(n), np.empty(N), np.empty(N, dtype=np.bool_), np.empty(N)
        cbf = filt.cbf
        viol, h_min = _finish(x, self._qp, self._jb, self._gb, cbf.support, cbf.dbar,
                              self._par[_DT], self.hess, self.grad_bound, self._par[_LIP],
                              filt._margin, verify_tol, self._ipar[_SCOL],
                              self._ipar[_CBFROW], active_tol, self.value, b.start,
                              filt._order_k, v, h, active, full)
        if not viol <= verify_tol:
            return None
        return FilterResult(v, FilterStatus.SOLVED, h_min, h, active, qp_time, full, 0.0,
                            float(clf_slack), nominal_valid, time.perf_counter() - t0)
