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

Hot path: for a :class:`~psf_gym.robot.RobotModel` and a :class:`~psf_gym.field.SafetyFunction`
one compiled call (:mod:`psf_gym.filter.fused`) runs kinematics, field query, local bounds,
row assembly and the exact check of v_nom, leaving bit-for-bit the QP that the constraint
objects build stage by stage (``filter(..., reference=True)``, also taken for any other
robot or field); the solve, the certification and the fallbacks below are shared.

Fallbacks (``filter`` never raises on runtime data and never returns NaN):

* NaN/inf in ``v_nominal``: it is replaced by zero and filtered (``nominal_valid`` False).
* NaN/inf in ``q``: zero velocity, ``INVALID_STATE`` (no kinematics can be evaluated).
* Non-finite field values: ``BRAKE``.
* Infeasible QP or solver failure: braking, or with an approaching obstacle the
  least-violating velocity of a slack-relaxed first-order QP (``fallback``: ``"auto"``,
  ``"brake"``, ``"relax"``; :mod:`psf_gym.filter.fallback`). A sample with h ≤ 0 needs no
  special case: its row asks for ḣ ≥ −αh ≥ 0 (recovery) and the QP, or the fallback above,
  handles it; ``FilterResult.unsafe`` flags it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from psf_gym.errors import InvalidInputError
from psf_gym.filter.base import VariableLayout
from psf_gym.filter.clf import EndEffectorCLF
from psf_gym.filter.constraints import SampleCBF
from psf_gym.filter.escape import VERIFY_TOL, escape
from psf_gym.filter.fallback import relaxed_fallback
from psf_gym.filter.fused import NOMINAL, NONFINITE, SOLVE, outputs
from psf_gym.filter.fused_step import FusedStep
from psf_gym.filter.limits import JointPositionLimit, NominalSpeedBox, SpeedScale, VelocityLimit
from psf_gym.filter.margin import joint_support
from psf_gym.filter.params import FilterParams, validate
from psf_gym.filter.qp import QPBuilder
from psf_gym.filter.reference import reference_front
from psf_gym.filter.result import FilterResult, FilterStatus
from psf_gym.filter.solvers import SolveStatus, make_solver

ACTIVE_TOL = 1e-9
_MODES = {"approaching": 0, "full": 1, "ignore": 2}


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
        self._order_k = (np.zeros(0, dtype=np.int64) if self._order is None
                         else self._order.astype(np.int64))
        self._fused = FusedStep(self)

    # The fused step holds views of this filter's buffers, which pickling would copy apart.
    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_fused"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._fused = FusedStep(self)

    # ------------------------------------------------------------------ helpers
    def _result(self, v, status, h_all, margin, qp_time, t0, nominal_valid, clf_slack=0.0,
                violation=0.0) -> FilterResult:
        """Fresh result arrays in the caller's sample order (``h_all`` may be a buffer)."""
        N = self.params.num_samples
        b = self._block
        if margin is None:  # no rows were built: nothing is active, no margin
            h_min = float(h_all[b].min())
            h, active, full = h_all.copy(), np.zeros(N, dtype=bool), np.zeros(N)
            if self._order is not None:
                h = h[self._order]
        else:
            h, active, full = np.empty(N), np.empty(N, dtype=bool), np.empty(N)
            h_min = outputs(self.builder.qp.A, self.builder.qp.lower, v, self._rows.start,
                            margin, ACTIVE_TOL, h_all, b.start, self._order_k, h, active, full)
        return FilterResult(v, status, h_min, h, active, qp_time, full, max(violation, 0.0),
                            float(clf_slack), nominal_valid, time.perf_counter() - t0)

    def _certified(self, ctx, out, qp):
        """The solver's v if it is optimal, finite and certified with the exact margin."""
        if out.status is not SolveStatus.OPTIMAL:
            return None
        v = np.empty(self.n)
        if self.cbf.certify(ctx, qp, self._rows.start, out.x, self._margin, v) > VERIFY_TOL:
            return None
        return v

    # ------------------------------------------------------------------ main entry
    def filter(self, q, v_nominal, psf, t: float | None = None, ee_target=None, *,
               reference: bool = False) -> FilterResult:
        """Return the safe joint velocity for configuration ``q`` and command ``v_nominal``.

        Args:
            q: (n,) joint positions [rad].
            v_nominal: (n,) nominal joint velocity [rad/s].
            psf: Field with ``query(points (N,3)) -> FieldQuery(value, gradient, dhdt)``.
            t: Current time [s]; if later than ``psf.t`` the field is extrapolated to it
                with the rows' ∂h/∂t (never crediting receding obstacles by default).
            ee_target: (3,) end-effector target [m] for the CLF, or None.
            reference: Build the QP stage by stage through the constraint objects instead
                of the fused kernel (:mod:`psf_gym.filter.fused`); same result, slower.
                For tests and debugging; calls the fused path does not cover (another
                robot or field type, a CLF target) always take it.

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
        # sum() of the Python floats: ~5x cheaper than ndarray.sum() at this size
        nominal_valid = math.isfinite(sum(v_nom.tolist()))
        if not nominal_valid:
            v_nom = self._zeros
        if not math.isfinite(sum(q.tolist())):
            N = self.params.num_samples
            return FilterResult(self._zeros.copy(), FilterStatus.INVALID_STATE, -math.inf,
                                np.zeros(N), np.zeros(N, bool), 0.0, np.zeros(N), 0.0, 0.0,
                                nominal_valid, time.perf_counter() - t0)
        stale = 0.0 if t is None else float(t) - float(getattr(psf, "t", t))
        fused = self._fused
        outcome, ctx, was_fused = None, None, False
        if not reference and fused.supports(psf, ee_target):
            q, v_nom = np.ascontiguousarray(q), np.ascontiguousarray(v_nom)
            outcome, approaching = fused.run(self, q, v_nom, psf, stale)
            h_all, was_fused = fused.value, outcome <= NONFINITE
            if outcome == SOLVE:  # the context is built only if the fused finish fails
                return self._solve(None, v_nom, approaching, h_all, t0, nominal_valid, q)
        if not was_fused:  # not fusable, or a case the kernel leaves out (UNSUPPORTED)
            outcome, approaching, h_all, ctx = reference_front(self, q, v_nom, psf, stale,
                                                               ee_target)
        if outcome == NONFINITE:
            return self._result(self._zeros.copy(), FilterStatus.BRAKE,
                                np.nan_to_num(h_all, nan=-math.inf), None, 0.0, t0, nominal_valid)
        if outcome == NOMINAL:
            return self._result(v_nom.copy(), FilterStatus.NOMINAL, h_all, self._margin, 0.0, t0,
                                nominal_valid)
        return self._solve(ctx, v_nom, approaching, h_all, t0, nominal_valid)

    def _solve(self, ctx, v_nom, approaching, h_all, t0, nominal_valid,
               q=None) -> FilterResult:
        """The QP (the builder's, filled for this call), its certification and fallbacks;
        ``ctx`` None: the fused step prepared this call for configuration ``q`` (one
        compiled certify + result; the context is built only when that fails)."""
        builder, cbf, r0, margin = self.builder, self.cbf, self._rows.start, self._margin
        qp = builder.qp
        lay = builder.layout
        out = self.solver.solve(qp)
        qp_time = out.time
        fused = ctx is None
        if fused and out.status is SolveStatus.OPTIMAL:
            d = float(out.x[lay.delta]) if lay.clf else 0.0
            res = self._fused.finish(self, out.x, qp_time, d, t0, nominal_valid, VERIFY_TOL,
                                     ACTIVE_TOL)
            if res is not None:
                return res
        if fused:
            ctx = self._fused.context(self, q, v_nom)
        v = None if fused else self._certified(ctx, out, qp)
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
        v, status, t_fb, d = relaxed_fallback(self, ctx, v_nom, approaching)
        viol = cbf.verify(ctx, qp, r0, builder.lift(v, d), margin)
        return self._result(v, status, h_all, margin, qp_time + t_fb, t0, nominal_valid, d, viol)
