"""``SafetyFilter``: the multi-constraint CBF-QP over joint velocities (seed paper, III.D).

    v* = argmin ½‖v − v_nom‖²  s.t. for every movable sample i:
         ∇h(y_i)ᵀJ_i v + ∂h/∂t ≥ −α h(y_i) + ε₀‖∇h(y_i)ᵀJ_i‖² + margin_i(v),
         joint limits as CBFs, |v| ≤ v_max, and an optional soft end-effector CLF.

With ``dt`` the margin is the sampled-data term (dt/2)·K_i(v) of :mod:`psf_gym.filter.margin`:
a velocity held for dt then keeps h(y_i(t+τ)) ≥ (1 − ατ)·h(y_i(t)) ≥ 0 for every
τ ∈ [0, dt] (static field, or one moving affinely over the period), provided α·dt ≤ 1.
K_i(v) is quadratic in v; the QP carries it through a speed scale s (|v_j| ≤ s·v̄_j) with a
coefficient exact at v_nom. Every returned velocity is certified with K_i at that very
velocity (``SampleCBF.verify``); one that fails is re-solved with the rigorous secant
coefficients, valid on the whole box, so the guarantee never rests on the linearisation.

Fallbacks (``filter`` never raises on runtime data and never returns NaN):

* NaN/inf in ``v_nominal``: it is replaced by zero and filtered (``nominal_valid`` False).
* NaN/inf in ``q``: zero velocity, ``INVALID_STATE`` (no kinematics can be evaluated).
* Non-finite field values: ``BRAKE``.
* Infeasible QP or solver failure, ``fallback="auto"``: if no sample sees an approaching
  obstacle (∂h/∂t ≥ 0 everywhere), ``BRAKE``: a kinematic arm at v = 0 keeps every point where
  it is, so no h can decrease over the period — exactly safe, whereas any relaxed solution
  violates some row. If an obstacle approaches, braking lets it run into a standing arm, so
  the least-violating velocity of the slack-relaxed QP (``RELAXED``: velocity and joint
  limits hard, all CBF rows relaxed by one common slack σ ≥ 0 with a large penalty) is
  returned instead; it violates no row by more than braking would. ``"brake"``/``"relax"``
  force one policy. A sample with h ≤ 0 needs no special case: its row asks for ḣ ≥ −αh ≥ 0
  (recovery) and the QP, or the fallback above, handles it; ``FilterResult.unsafe`` flags it.
"""

from __future__ import annotations

import math
import time

import numba as nb
import numpy as np

from psf_gym.errors import FilterError, InvalidInputError
from psf_gym.filter.base import FilterContext, VariableLayout
from psf_gym.filter.clf import EndEffectorCLF
from psf_gym.filter.constraints import (
    JointPositionLimit,
    NominalSpeedBox,
    SampleCBF,
    SpeedScale,
    VelocityLimit,
)
from psf_gym.filter.escape import VERIFY_TOL, escape
from psf_gym.filter.local_bounds import local_field_bounds, supports_local_bounds
from psf_gym.filter.margin import joint_support, reach_all
from psf_gym.filter.params import FilterParams, validate
from psf_gym.filter.qp import QPBuilder
from psf_gym.filter.result import FilterResult, FilterStatus
from psf_gym.filter.solvers import SolveStatus, make_solver

ACTIVE_TOL = 1e-9
_MODES = {"approaching": 0, "full": 1, "ignore": 2}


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
def _clip(x, lo, hi, out):
    for j in range(out.shape[0]):
        out[j] = min(max(x[j], lo[j]), hi[j])
    return out


class SafetyFilter:
    """Full-body safety filter of joint velocities through a PSF.

    Args:
        robot: Object with ``nq``, ``q_min``, ``q_max``, ``v_max`` (n,),
            ``kinematics(q, samples) -> (positions (N,3), jacobians (N,3,n))`` and, for the
            CLF, ``ee_position(q)``/``ee_jacobian(q)``. Joints: revolute, serial, base → tip.
        samples: ``SurfaceSamples``-like NamedTuple (``points`` (N,3), ``link`` (N,),
            ``movable`` (N,) bool); only movable samples become CBF rows.
        alpha: α > 0 [1/s], scalar or (N,) per sample.
        solver: ``"daqp"`` (default) or ``"osqp"``.
        dt: Control (hold) period [s]; enables the sampled-data margin. Requires α·dt ≤ 1.
        robustness: ISSf coefficient ε₀ ≥ 0 (0 = off).
        clf_gain: γ > 0 [1/s] of the end-effector CLF, or None (off).
        clf_penalty: p > 0, linear (exact) penalty p·δ on the CLF slack.
        joint_limit_alpha: α_q [1/s] of the joint-limit CBFs; default 1/dt (exactly
            q + dt·v ∈ [q_min, q_max]) or α without dt. Requires α_q·dt ≤ 1.
        v_max: (n,) or scalar velocity limit [rad/s]; default ``robot.v_max``.
        fallback: ``"auto"``, ``"brake"`` or ``"relax"`` (see the module docstring).
        time_derivative: How rows use ∂h/∂t: ``"approaching"`` (min(∂h/∂t, 0): no credit for
            receding obstacles, so a field that certifies the whole period at t — obstacles
            inflated by their motion over it — stays valid), ``"full"`` (the seed paper's
            row) or ``"ignore"``.
        hessian_bound: M_h override; default ``psf.hessian_bound()`` (needed with ``dt``).
        gradient_bound: L_h override; default ``psf.gradient_bound()`` if present, else inf.
        dhdt_lipschitz: L_t override; default ``psf.dhdt_gradient_bound()`` if present, else 0.
        d2hdt2_bound: Bound on |∂²h/∂t²| [h/s²] for fields not affine in time over one
            period (e.g. a rigidly translating obstacle: M_h·|u|²); default 0.
        speed_floor: With ``dt``, the QP keeps |v_j| ≤ max(|v_nom,j|, speed_floor·v_max,j)
            and sizes the margin for that box (see ``NominalSpeedBox``); 1 = the full box.
        solver_options: Backend settings passed to the solver.
        level: h₀ ≥ 0 [h units]: the rows are the CBF of h − h₀, so they keep h ≥ h₀ (a
            subset of the safe set h ≥ 0). Against moving obstacles a level where |∇h| is
            still large keeps an escape feasible: near h = 0 the C¹ field flattens
            (|∇h| → 0) while the sampled-data margin does not (see :mod:`psf_gym.filter.escape`).

    Raises:
        FilterError: On an invalid parameter; UnknownOptionError for an unknown option.
    """

    def __init__(self, robot, samples, alpha=10.0, solver: str = "daqp", dt: float | None = None,
                 robustness: float = 0.0, clf_gain: float | None = None,
                 clf_penalty: float = 1000.0, joint_limit_alpha: float | None = None,
                 v_max=None, fallback: str = "auto", time_derivative: str = "approaching",
                 hessian_bound: float | None = None, gradient_bound: float | None = None,
                 dhdt_lipschitz: float | None = None, d2hdt2_bound: float = 0.0,
                 speed_floor: float = 0.1, solver_options: dict | None = None,
                 level: float = 0.0) -> None:
        p: FilterParams = validate(robot, samples, alpha, solver, dt, robustness, clf_gain,
                                   clf_penalty, joint_limit_alpha, v_max, fallback,
                                   time_derivative, hessian_bound, gradient_bound,
                                   dhdt_lipschitz, d2hdt2_bound, speed_floor, level)
        self.params, self.robot, self.samples = p, robot, samples
        self.n, self.dt = p.n, p.dt
        idx = p.movable_index
        M = idx.shape[0]
        # Movable samples form one contiguous block of the kinematics call, so every
        # per-sample array of the hot path is a view; h is reported in the caller's order.
        if np.array_equal(idx, np.arange(idx[0], idx[0] + M)):
            self._kin_samples, self._block, self._order = samples, slice(idx[0], idx[0] + M), None
        else:
            order = np.concatenate([idx, np.flatnonzero(~np.asarray(samples.movable))])
            self._kin_samples = samples._replace(link=np.asarray(samples.link)[order],
                                                 points=np.asarray(samples.points)[order],
                                                 movable=np.asarray(samples.movable)[order])
            self._block, self._order = slice(0, M), np.argsort(order)
        support = joint_support(robot, samples)[idx]
        self.cbf = SampleCBF(p.alpha, p.robustness, p.dt, support, p.d2hdt2_bound)
        self.clf = EndEffectorCLF(p.clf_gain, p.clf_penalty) if p.clf_gain else None
        cons = [VelocityLimit(p.v_max)]
        self._box = NominalSpeedBox(p.v_max, p.speed_floor) if p.dt is not None else None
        if self._box is not None:
            cons.append(self._box)
        cons.append(JointPositionLimit(p.q_min, p.q_max, p.joint_alpha, p.v_max))
        if p.dt is not None:
            cons.append(SpeedScale())
        cons.append(self.cbf)
        if self.clf is not None:
            cons.append(self.clf)
        self.constraints = cons
        lay = VariableLayout(p.n, int(p.dt is not None), int(self.clf is not None))
        self.builder = QPBuilder(lay, cons, p.clf_penalty)
        self.relaxed = QPBuilder(lay._replace(relax=1), cons, p.clf_penalty)
        opts = dict(solver_options or {})
        self.solver = make_solver(p.solver, self.builder.qp, self.builder.pattern, **opts)
        self.relaxed_solver = make_solver(p.solver, self.relaxed.qp, self.relaxed.pattern, **opts)
        self._rows = self.builder.rows_of(self.cbf)
        self._zeros = np.zeros(p.n)
        self._h = np.empty(M)
        self._dhdt = np.empty(M)
        self._margin = np.zeros(M)
        self._reach = np.zeros(M)
        self._v_max = np.ascontiguousarray(np.abs(p.v_max), dtype=np.float64)
        self._mode = _MODES[p.time_derivative]
        self._best = None  # least-violating escape candidate of this call (see _line_search)

    # ------------------------------------------------------------------ helpers
    def _bounds(self, psf, pos, jac):
        """(M_h, L_h, L_t): per-sample local bounds (M,) over the reach of one hold period
        when the field exposes its coefficients and no override is given, else scalars."""
        p = self.params
        if (p.dt is not None and p.hessian_bound is None and p.gradient_bound is None
                and supports_local_bounds(psf)):
            reach = self._reach  # |y(τ) − y(0)| ≤ dt·Σ_j d̄_j v_max,j [m]
            reach_all(jac, self.cbf.support, self._v_max, p.dt, reach)
            grad, hess = local_field_bounds(psf, pos, reach)
            return hess, grad, self._lipschitz(psf)
        hess = p.hessian_bound
        if hess is None and p.dt is not None:
            fn = getattr(psf, "hessian_bound", None)
            if fn is None:
                raise FilterError("dt is set but the field has no hessian_bound(); pass "
                                  "hessian_bound=... to SafetyFilter")
            hess = float(fn())
        grad = p.gradient_bound
        if grad is None:
            fn = getattr(psf, "gradient_bound", None)
            grad = float(fn()) if fn is not None else math.inf
        return float(hess or 0.0), grad, self._lipschitz(psf)

    def _lipschitz(self, psf) -> float:
        p = self.params
        lip = p.dhdt_lipschitz
        if lip is None:
            fn = getattr(psf, "dhdt_gradient_bound", None)
            lip = float(fn()) if (fn is not None and p.time_derivative != "ignore") else 0.0
        return lip

    def _result(self, v, status, h_all, margin, qp_time, t0, nominal_valid, clf_slack=0.0,
                violation=0.0) -> FilterResult:
        N = self.params.num_samples
        active = np.zeros(N, dtype=bool)
        full = np.zeros(N)
        b = self._block
        if margin is not None:
            full[b] = margin
            self.builder.report(v, self._rows, margin, ACTIVE_TOL, active[b])
        h_min = float(h_all[b].min())
        if self._order is not None:
            h_all, active, full = h_all[self._order], active[self._order], full[self._order]
        return FilterResult(v, status, h_min, h_all, active, qp_time, full, max(violation, 0.0),
                            float(clf_slack), nominal_valid, time.perf_counter() - t0)

    def _certified(self, ctx, out, qp):
        """The solver's v if it is optimal, finite and certified with the exact margin."""
        if out.status is not SolveStatus.OPTIMAL or not math.isfinite(float(out.x.sum())):
            return None
        if self.cbf.verify(ctx, qp, self._rows.start, out.x, self._margin) > VERIFY_TOL:
            return None
        return _clip(out.x, qp.lo, qp.hi, np.empty(self.n))

    def _fallback(self, ctx, v_nom, approaching: bool):
        """(v, status, solver time, clf slack) after an infeasible or failed QP."""
        mode = self.params.fallback
        if mode == "brake" or (mode == "auto" and not approaching):
            return self._zeros.copy(), FilterStatus.BRAKE, 0.0, 0.0
        qp = self.relaxed.build(ctx, v_nom)
        self.cbf.use_secant(qp, self.relaxed.rows_of(self.cbf).start)
        out = self.relaxed_solver.solve(qp)
        lay = self.relaxed.layout
        if out.status is SolveStatus.OPTIMAL and math.isfinite(float(out.x.sum())):
            x = out.x
            hard = max(float(np.max(qp.lo - x)), float(np.max(x - qp.hi)))
            if hard <= VERIFY_TOL:
                v = _clip(x, qp.lo, qp.hi, np.empty(lay.n))
                d = float(x[lay.delta]) if lay.clf else 0.0
                return v, FilterStatus.RELAXED, out.time, d
        return self._zeros.copy(), FilterStatus.BRAKE, out.time, 0.0

    # ------------------------------------------------------------------ main entry
    def filter(self, q, v_nominal, psf, t: float | None = None, ee_target=None) -> FilterResult:
        """Return the safe joint velocity for configuration ``q`` and command ``v_nominal``.

        Args:
            q: (n,) joint positions [rad].
            v_nominal: (n,) nominal joint velocity [rad/s].
            psf: Field with ``query(points (N,3)) -> FieldQuery(value, gradient, dhdt)``.
            t: Current time [s]; if later than ``psf.t`` the field is extrapolated to it
                with the rows' ∂h/∂t (never crediting receding obstacles by default).
            ee_target: (3,) end-effector target [m] for the CLF, or None.

        Returns:
            :class:`FilterResult`; ``v`` is finite and within the velocity limits.

        Raises:
            InvalidInputError: Only for arrays of the wrong shape (a programming error).
        """
        t0 = time.perf_counter()
        n = self.n
        q = np.asarray(q, dtype=np.float64)
        v_nom = np.asarray(v_nominal, dtype=np.float64)
        if q.shape != (n,) or v_nom.shape != (n,):
            raise InvalidInputError(f"q and v_nominal must have shape ({n},), got {q.shape} "
                                    f"and {v_nom.shape}")
        nominal_valid = math.isfinite(float(v_nom.sum()))
        if not nominal_valid:
            v_nom = self._zeros
        if not math.isfinite(float(q.sum())):
            N = self.params.num_samples
            return FilterResult(self._zeros.copy(), FilterStatus.INVALID_STATE, -math.inf,
                                np.zeros(N), np.zeros(N, bool), 0.0, np.zeros(N), 0.0, 0.0,
                                nominal_valid, time.perf_counter() - t0)
        pos, jac = self.robot.kinematics(q, self._kin_samples)
        fq = psf.query(pos)
        b = self._block
        h_all = fq.value
        stale = 0.0 if t is None else float(t) - float(getattr(psf, "t", t))
        h, dhdt = self._h, self._dhdt
        finite, approaching = _prepare(h_all, fq.gradient, fq.dhdt, b.start, b.stop, self._mode,
                                       stale, h, dhdt)
        if not finite:
            return self._result(self._zeros.copy(), FilterStatus.BRAKE,
                                np.nan_to_num(h_all, nan=-math.inf), None, 0.0, t0, nominal_valid)
        grad, jac = fq.gradient[b], jac[b]
        if self.params.level > 0.0:
            h -= self.params.level
        hess, gbound, lip = self._bounds(psf, pos[b], jac)
        ee = (None, None, None)
        if self.clf is not None and ee_target is not None:
            ee = (self.robot.ee_position(q), self.robot.ee_jacobian(q),
                  np.asarray(ee_target, dtype=np.float64).reshape(3))
        ctx = FilterContext(q, h, grad, dhdt, jac, hess, gbound, lip, *ee, v_nom)
        builder, cbf, r0 = self.builder, self.cbf, self._rows.start
        qp = builder.build(ctx, v_nom)
        margin = self._margin
        if cbf.verify(ctx, qp, r0, builder.lift(v_nom), margin) <= 0.0:
            return self._result(v_nom.copy(), FilterStatus.NOMINAL, h_all, margin, 0.0, t0,
                                nominal_valid)
        lay = builder.layout
        out = self.solver.solve(qp)
        qp_time = out.time
        v = self._certified(ctx, out, qp)
        if v is None and lay.speed and out.status is not SolveStatus.INFEASIBLE:
            # the rows exact at v_nom did not certify this v: the secant rows always do
            cbf.use_secant(qp, r0)
            out = self.solver.solve(qp)
            qp_time += out.time
            v = self._certified(ctx, out, qp)
        if v is None and lay.speed and approaching:
            # only an approaching obstacle needs more speed than the configured box: for a
            # static field braking (v = 0) is always certified while h ≥ 0
            v, out, qp, t_esc = escape(self, ctx, v_nom)
            qp_time += t_esc
        if v is not None:
            d = float(out.x[lay.delta]) if lay.clf else 0.0
            return self._result(v, FilterStatus.SOLVED, h_all, margin, qp_time, t0,
                                nominal_valid, d)
        v, status, t_fb, d = self._fallback(ctx, v_nom, approaching)
        viol = cbf.verify(ctx, qp, r0, builder.lift(v, d), margin)
        best = self._best if approaching and lay.speed else None
        if best is not None and best[1] < viol and status is FilterStatus.RELAXED:
            # the escape search's least-violating velocity (full box) beats the relaxed QP's
            v, viol = best[0], best[1]
            margin[:] = best[2]
        return self._result(v, status, h_all, margin, qp_time + t_fb, t0, nominal_valid, d, viol)
