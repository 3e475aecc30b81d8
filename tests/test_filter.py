"""Tests of psf_gym.filter on an analytic spatial arm and analytic safety functions.

The arm (4 revolute joints, base → tip) and the fields (a Poisson solution in a spherical
shell, optionally translating; a half-space) have closed-form kinematics, gradients and
Hessian bounds, so every claim of the filter is checked against exact geometry.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from psf_gym.errors import FilterError, InvalidInputError, UnknownOptionError
from psf_gym.filter import (
    FilterContext,
    FilterStatus,
    Inequality,
    JointPositionLimit,
    SafetyFilter,
    VariableLayout,
    VelocityLimit,
    interval_lower_bound,
    joint_support,
    margin_coefficients,
    sampled_data_margin,
)
from psf_gym.filter.margin import kinematic_bounds
from psf_gym.filter.solvers import SolveOutput, SolveStatus

# ----------------------------------------------------------------------------- fixtures


class Samples(NamedTuple):
    link: np.ndarray
    points: np.ndarray
    coverage_radius: float
    movable: np.ndarray
    eps: float = 0.1
    delta: float = 0.0


def _rot(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (T, 3, 3) about a unit axis by angles (T,) (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    v = 1.0 - c
    return np.stack([np.stack([c + x * x * v, x * y * v - z * s, x * z * v + y * s], -1),
                     np.stack([y * x * v + z * s, c + y * y * v, y * z * v - x * s], -1),
                     np.stack([z * x * v - y * s, z * y * v + x * s, c + z * z * v], -1)], -2)


def _cross(a, b):
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


class SpatialArm:
    """4-DOF revolute arm: yaw about z, two pitches about y, a roll about the forearm x."""

    axes = np.array([[0, 0, 1.0], [0, 1.0, 0], [0, 1.0, 0], [1.0, 0, 0]])
    offsets = np.array([[0, 0, 0.1], [0, 0, 0.25], [0.35, 0, 0], [0.3, 0, 0]])
    nq = 4
    joint_names = ("j1", "j2", "j3", "j4")
    q_min = np.full(4, -2.5)
    q_max = np.full(4, 2.5)
    v_max = np.array([1.5, 1.5, 2.0, 2.5])
    q_home = np.array([0.3, -0.4, 0.9, 0.2])
    ee_local = np.array([0.15, 0.05, 0.0])

    def _frames(self, Q):
        """Joint frames for configurations Q (T, n): rotations (T, n, 3, 3), origins (T, n, 3)."""
        T = Q.shape[0]
        rot = np.broadcast_to(np.eye(3), (T, 3, 3))
        pos = np.zeros((T, 3))
        rots, poss = [], []
        for j in range(self.nq):
            pos = pos + rot @ self.offsets[j]
            rot = rot @ _rot(self.axes[j], Q[:, j])
            rots.append(rot)
            poss.append(pos)
        return np.stack(rots, 1), np.stack(poss, 1)

    def positions_batch(self, Q, samples):
        """World positions (T, N, 3) of the samples at configurations Q (T, n)."""
        rots, poss = self._frames(np.atleast_2d(Q))
        link = np.asarray(samples.link)
        return np.einsum("tnab,nb->tna", rots[:, link], samples.points) + poss[:, link]

    def kinematics(self, q, samples):
        q = np.asarray(q, dtype=np.float64)[None]
        rots, poss = self._frames(q)
        y = self.positions_batch(q, samples)[0]
        link = np.asarray(samples.link)
        world_axes = np.einsum("jab,jb->ja", rots[0], self.axes)
        col = _cross(world_axes[None], y[:, None] - poss[0][None])  # (N, n, 3)
        col = np.where((link[:, None] >= np.arange(self.nq)[None])[..., None], col, 0.0)
        return y, np.ascontiguousarray(col.transpose(0, 2, 1))

    def positions(self, q, samples):
        return self.positions_batch(np.asarray(q, dtype=np.float64)[None], samples)[0]

    def jacobians(self, q, samples):
        return self.kinematics(q, samples)[1]

    def _ee(self):
        return Samples(np.array([3]), self.ee_local[None], 0.0, np.array([True]))

    def ee_position(self, q):
        return self.positions(q, self._ee())[0]

    def ee_jacobian(self, q):
        return self.kinematics(q, self._ee())[1][0]


def arm_samples(base: bool = True) -> Samples:
    """Samples on every link (points off the joint axes), plus one fixed base sample."""
    pts = [[0.03, 0.02, 0.05], [0.02, 0.03, 0.1], [0.0, 0.04, 0.2], [0.1, 0.03, 0.02],
           [0.25, -0.03, 0.0], [0.1, 0.0, 0.03], [0.2, 0.03, 0.0], [0.3, 0.0, -0.03],
           [0.15, 0.05, 0.0]]
    link = [0, 0, 1, 1, 1, 2, 2, 2, 3]
    if base:
        pts.insert(0, [0.0, 0.0, 0.0])
        link.insert(0, 0)
    movable = np.ones(len(link), dtype=bool)
    if base:
        movable[0] = False
    return Samples(np.array(link), np.array(pts, dtype=float), 0.05, movable)


class FieldQuery(NamedTuple):
    value: np.ndarray
    gradient: np.ndarray
    dhdt: np.ndarray


class ShellField:
    """Poisson solution Δh = −1 in the shell r_in < |y − c(t)| < r_out, h = 0 on both spheres.

    h(r) = −r²/6 + A/r + B; the centre moves as c(t) = c0 + u·t. Exact bounds: ‖∇²h‖ ≤
    1/3 + 2|A|/r_in³ in the shell, |∇h| ≤ max(|h'(r_in)|, |h'(r_out)|).
    """

    def __init__(self, center=(0.4, 0.0, 0.45), r_in=0.12, r_out=1.6, velocity=(0, 0, 0), t=0.0):
        self.c0 = np.asarray(center, dtype=float)
        self.u = np.asarray(velocity, dtype=float)
        self.r_in, self.r_out, self.t = r_in, r_out, t
        self.A = -(r_in + r_out) * r_in * r_out / 6.0
        self.B = r_in**2 / 6.0 - self.A / r_in

    def center(self, t=None):
        return self.c0 + self.u * (self.t if t is None else t)

    def value(self, y, t=None):
        r = np.linalg.norm(np.atleast_2d(y) - self.center(t), axis=1)
        return -(r**2) / 6.0 + self.A / np.maximum(r, 1e-9) + self.B

    def query(self, points):
        d = np.atleast_2d(points) - self.center()
        r = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        dh = -r / 3.0 - self.A / r**2
        grad = (dh / r)[:, None] * d
        return FieldQuery(self.value(points), grad, -(grad @ self.u))

    def hessian_bound(self):
        return 1.0 / 3.0 + 2.0 * abs(self.A) / self.r_in**3

    def gradient_bound(self):
        return max(abs(-r / 3.0 - self.A / r**2) for r in (self.r_in, self.r_out))

    def dhdt_gradient_bound(self):
        return self.hessian_bound() * float(np.linalg.norm(self.u))


class PlaneField:
    """Half-space h = n·y − b (|n| = 1): zero Hessian, unit gradient."""

    def __init__(self, normal=(0, 0, 1.0), offset=0.0):
        self.n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        self.b = float(offset)

    def query(self, points):
        p = np.atleast_2d(points)
        return FieldQuery(p @ self.n - self.b, np.tile(self.n, (len(p), 1)), np.zeros(len(p)))

    def hessian_bound(self):
        return 0.0

    def gradient_bound(self):
        return 1.0


class NaNField(PlaneField):
    def query(self, points):
        q = super().query(points)
        return FieldQuery(np.full_like(q.value, np.nan), q.gradient, q.dhdt)


ARM = SpatialArm()
SAMPLES = arm_samples()
MOV = SAMPLES.movable
DT = 0.02


def _safe_state(rng, field, min_h=1e-4, max_h=0.05, batch=4000):
    """A configuration whose closest movable sample has h in (min_h, max_h)."""
    for _ in range(10):
        Q = rng.uniform(-2.0, 2.0, (batch, ARM.nq))
        Y = ARM.positions_batch(Q, SAMPLES)[:, MOV]
        h = field.query(Y.reshape(-1, 3)).value.reshape(batch, -1).min(axis=1)
        ok = np.flatnonzero((h > min_h) & (h < max_h))
        if ok.size:
            return Q[ok[0]]
    raise RuntimeError("no configuration found in the requested h range")


def _toward(field, q, scale):
    """A nominal velocity that drives the samples down the gradient of h (adversarial)."""
    y, J = ARM.kinematics(q, SAMPLES)
    fq = field.query(y)
    g = np.einsum("na,nab->nb", fq.gradient[MOV], J[MOV])
    worst = np.argmin(fq.value[MOV])
    v = -g[worst] / (np.linalg.norm(g[worst]) + 1e-12)
    return scale * v * ARM.v_max


def _box(q, v_nom, dt, floor=0.1):
    """The QP's velocity box, rebuilt independently: limits ∩ nominal box ∩ joint-limit CBFs."""
    vm = ARM.v_max
    lo, hi = -vm.copy(), vm.copy()
    if dt is not None:
        b = np.minimum(np.maximum(np.abs(v_nom), floor * vm), vm)
        lo, hi = np.maximum(lo, np.minimum(-b, hi)), np.minimum(hi, np.maximum(b, lo))
    a = 1.0 / dt if dt is not None else 10.0
    new_lo = np.minimum(a * (ARM.q_min - q), vm)
    new_hi = np.maximum(a * (ARM.q_max - q), -vm)
    lo = np.maximum(lo, np.minimum(new_lo, hi))
    hi = np.minimum(hi, np.maximum(new_hi, lo))
    return lo, hi


def _rows(field, q, v, v_nom, alpha, eps0=0.0, dt=None, mode="approaching"):
    """Left minus right side of every CBF row at v (the exact ℓ1 margin), independent of the QP."""
    y, J = ARM.kinematics(q, SAMPLES)
    fq = field.query(y)
    g = np.einsum("na,nab->nb", fq.gradient, J)[MOV]
    dhdt = fq.dhdt[MOV]
    dhdt = np.minimum(dhdt, 0.0) if mode == "approaching" else dhdt
    rhs = -alpha * fq.value[MOV] + eps0 * np.sum(g**2, axis=1)
    if dt is not None:
        # the certified bound: K = M·S² + L̃·A + 2L_t·S with S = min(|Jv| + dt·A, Σ dbar|v|)
        sup = joint_support(ARM, SAMPLES)[MOV]
        lo, hi = _box(q, v_nom, dt)
        vb = np.maximum(np.abs(lo), np.abs(hi))
        dbar, c = kinematic_bounds(J[MOV], vb, dt, sup)
        # |ÿ| ≤ Σ_j |v_j|(2 d̄_j Σ_{k<j}|v_k| + Σ_{k≥j}|v_k| d̄_k): the box bound c at |v|
        a = np.abs(v)
        prefix = np.cumsum(a) - a
        suffix = np.cumsum((a * dbar)[:, ::-1], axis=1)[:, ::-1]
        acc = np.sum(sup * a * (2.0 * dbar * prefix + suffix), axis=1)
        assert np.any(np.abs(v) > vb + 1e-12) or np.all(acc <= c @ a * (1 + 1e-12) + 1e-15)
        speed = np.minimum(np.linalg.norm(J[MOV] @ v, axis=1) + dt * acc, dbar @ np.abs(v))
        M, lt = field.hessian_bound(), getattr(field, "dhdt_gradient_bound", lambda: 0.0)()
        lip = np.minimum(field.gradient_bound(),
                         np.linalg.norm(fq.gradient[MOV], axis=1) + M * dt * speed)
        rhs = rhs + 0.5 * dt * (M * speed**2 + lip * acc + 2 * lt * speed)
        # never above the rigorous secant margin, for v in the box it was sized for
        k = margin_coefficients(J[MOV], fq.gradient[MOV], vb, dt, M, field.gradient_bound(),
                                lt, sup)
        certified = 0.5 * dt * (M * speed**2 + lip * acc + 2 * lt * speed)
        assert np.any(np.abs(v) > vb) or np.all(
            certified <= sampled_data_margin(k, v, dt) * (1 + 1e-12) + 1e-15)
    return g @ v + dhdt - rhs


def _simulate_min_h(field, q, v, dt, steps=200):
    """min over τ ∈ [0, dt] (fine grid) of h(y_i(t+τ), t+τ) − (1 − ατ)h_i, and of h itself."""
    taus = np.linspace(0.0, dt, steps + 1)
    Y = ARM.positions_batch(q[None] + taus[:, None] * v[None], SAMPLES)[:, MOV]
    if isinstance(field, ShellField):
        hs = np.array([field.value(y, field.t + tau) for y, tau in zip(Y, taus, strict=True)])
    else:
        hs = field.query(Y.reshape(-1, 3)).value.reshape(len(taus), -1)
    return taus, hs


# ----------------------------------------------------------------------------- fixtures' own checks


def test_arm_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-2, 2, ARM.nq)
        _, J = ARM.kinematics(q, SAMPLES)
        e = 1e-6
        for j in range(ARM.nq):
            dq = np.zeros(ARM.nq)
            dq[j] = e
            fd = (ARM.positions(q + dq, SAMPLES) - ARM.positions(q - dq, SAMPLES)) / (2 * e)
            np.testing.assert_allclose(J[:, :, j], fd, atol=1e-8)


def test_shell_field_gradient_dhdt_and_bounds():
    rng = np.random.default_rng(1)
    f = ShellField(velocity=(0.1, -0.05, 0.02), t=0.3)
    y = f.center() + rng.normal(size=(50, 3)) * 0.4
    fq = f.query(y)
    e = 1e-6
    for a in range(3):
        d = np.zeros(3)
        d[a] = e
        fd = (f.value(y + d) - f.value(y - d)) / (2 * e)
        np.testing.assert_allclose(fq.gradient[:, a], fd, atol=1e-7)
    fd_t = (f.value(y, f.t + e) - f.value(y, f.t - e)) / (2 * e)
    np.testing.assert_allclose(fq.dhdt, fd_t, atol=1e-7)
    np.testing.assert_allclose(f.value(f.center() + np.array([f.r_in, 0, 0])), 0.0, atol=1e-12)
    np.testing.assert_allclose(f.value(f.center() + np.array([0, 0, f.r_out])), 0.0, atol=1e-12)
    # the Hessian bound holds in the shell: gradients are M-Lipschitz along random segments
    r = np.linalg.norm(y - f.center(), axis=1)
    inside = y[(r > f.r_in) & (r < f.r_out)]
    g0 = f.query(inside).gradient
    step = rng.normal(size=inside.shape) * 1e-3
    g1 = f.query(inside + step).gradient
    lip = np.linalg.norm(g1 - g0, axis=1) / np.linalg.norm(step, axis=1)
    assert np.all(lip <= f.hessian_bound() * (1 + 1e-6))
    assert np.all(np.linalg.norm(g0, axis=1) <= f.gradient_bound() * (1 + 1e-9))


# ----------------------------------------------------------------------------- sampled-data margin


def test_joint_support_is_structural():
    sup = joint_support(ARM, SAMPLES)
    link = SAMPLES.link
    expected = np.arange(ARM.nq)[None, :] <= link[:, None]
    # the base sample lies on the yaw axis: no joint moves it
    expected[0] = False
    np.testing.assert_array_equal(sup, expected)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), dt=st.sampled_from([0.01, 0.02, 0.05, 0.1]))
def test_kinematic_bounds_hold_along_constant_velocity_paths(seed, dt):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.5, 2.5, ARM.nq)
    v = rng.uniform(-1, 1, ARM.nq) * ARM.v_max
    sup = joint_support(ARM, SAMPLES)
    _, J0 = ARM.kinematics(q, SAMPLES)
    dbar, c = kinematic_bounds(J0, ARM.v_max, dt, sup)
    e = 1e-5
    taus = np.linspace(0.0, dt, 21)
    for tau in taus[::4]:
        d = np.linalg.norm(ARM.kinematics(q + tau * v, SAMPLES)[1], axis=1)
        assert np.all(d <= dbar + 1e-12)
    Y = ARM.positions_batch(q + np.concatenate([taus - e, taus, taus + e])[:, None] * v,
                            SAMPLES).reshape(3, len(taus), -1, 3)
    ydot = (Y[2] - Y[0]) / (2 * e)
    yddot = (Y[2] - 2 * Y[1] + Y[0]) / e**2
    assert np.all(np.linalg.norm(ydot, axis=2) <= dbar @ np.abs(v) + 1e-6)
    assert np.all(np.linalg.norm(yddot, axis=2) <= c @ np.abs(v) + 1e-4)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), moving=st.booleans())
def test_taylor_lower_bound_holds_on_the_whole_period(seed, moving):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=3) * 0.2 if moving else np.zeros(3)
    field = ShellField(velocity=u)
    q = _safe_state(rng, field, max_h=0.2)
    v = rng.uniform(-1, 1, ARM.nq) * ARM.v_max
    y, J = ARM.kinematics(q, SAMPLES)
    fq = field.query(y)
    sup = joint_support(ARM, SAMPLES)
    k = margin_coefficients(J[MOV], fq.gradient[MOV], ARM.v_max, DT, field.hessian_bound(),
                            field.gradient_bound(), field.dhdt_gradient_bound(), sup[MOV])
    # a translating field is not affine in time: add its ∂²h/∂t² bound M|u|²
    curv_t = field.hessian_bound() * float(u @ u)
    hdot = np.einsum("na,nab,b->n", fq.gradient, J, v)[MOV] + fq.dhdt[MOV]
    taus, hs = _simulate_min_h(field, q, v, DT, steps=100)
    bound = interval_lower_bound(fq.value[MOV], hdot, k, v, taus) - 0.5 * taus[:, None]**2 * curv_t
    # valid while the path stays in the shell (where the Hessian bound holds)
    inside = np.cumprod(np.all(hs > 0, axis=1)).astype(bool)
    assert np.all(hs[inside] >= bound[inside] - 1e-12)


def test_margin_vanishes_at_rest_and_grows_with_speed():
    q = ARM.q_home
    y, J = ARM.kinematics(q, SAMPLES)
    fq = ShellField().query(y)
    k = margin_coefficients(J, fq.gradient, ARM.v_max, DT, 3.0, np.inf, 0.0)
    assert np.all(k >= 0)
    assert np.all(sampled_data_margin(k, np.zeros(ARM.nq), DT) == 0)
    v = np.array([0.3, -0.2, 0.5, 0.1])
    m1, m2 = sampled_data_margin(k, v, DT), sampled_data_margin(k, 2 * v, DT)
    np.testing.assert_allclose(m2, 2 * m1)
    # longer periods and larger boxes can only enlarge the coefficients
    assert np.all(margin_coefficients(J, fq.gradient, ARM.v_max, 2 * DT, 3.0) >= k)
    assert np.all(margin_coefficients(J, fq.gradient, 2 * ARM.v_max, DT, 3.0) >= k)


@pytest.mark.parametrize("moving", [False, True])
def test_filtered_velocity_keeps_h_nonnegative_over_the_period(moving):
    """Random states near the obstacle, adversarial commands: h ≥ (1 − ατ)h₀ on a fine τ grid."""
    rng = np.random.default_rng(7 if moving else 3)
    alpha = 20.0
    checked = intervened = 0
    for _ in range(60):
        u = rng.normal(size=3) * 0.3 if moving else np.zeros(3)
        field = ShellField(velocity=u, t=0.0)
        curv_t = field.hessian_bound() * float(u @ u)
        f = SafetyFilter(ARM, SAMPLES, alpha=alpha, dt=DT, time_derivative="full",
                         d2hdt2_bound=curv_t)
        q = _safe_state(rng, field, max_h=0.03)
        v_nom = _toward(field, q, rng.uniform(0.2, 1.0)) + rng.normal(size=ARM.nq) * 0.3
        res = f.filter(q, v_nom, field)
        if res.status is not FilterStatus.SOLVED and res.status is not FilterStatus.NOMINAL:
            continue
        intervened += res.status is FilterStatus.SOLVED
        h0 = field.query(ARM.positions(q, SAMPLES)).value[MOV]
        taus, hs = _simulate_min_h(field, q, res.v, DT)
        assert np.all(hs >= (1 - alpha * taus[:, None]) * h0[None] - 1e-12)
        assert hs.min() > 0
        checked += 1
    assert checked >= 40 and intervened >= 20


def test_closed_loop_rollout_never_enters_the_obstacle():
    """Drive the arm straight at the obstacle for many periods; h stays positive in between."""
    field = ShellField()
    rng = np.random.default_rng(11)
    f = SafetyFilter(ARM, SAMPLES, alpha=0.5 / DT, dt=DT)
    approached = 0
    for _ in range(5):
        q = _safe_state(rng, field, min_h=0.05, max_h=0.2)
        h_start = field.query(ARM.positions(q, SAMPLES)).value[MOV].min()
        min_h = np.inf
        for _ in range(60):
            res = f.filter(q, _toward(field, q, 1.0), field)
            assert res.status in (FilterStatus.NOMINAL, FilterStatus.SOLVED, FilterStatus.BRAKE)
            _, hs = _simulate_min_h(field, q, res.v, DT, steps=20)
            min_h = min(min_h, hs.min())
            q = q + DT * res.v
        # h decays toward the boundary (the CBF lets it approach) but never crosses it
        assert min_h >= -1e-12
        approached += min_h < 0.2 * h_start
    assert approached >= 3


# ----------------------------------------------------------------------------- the QP


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.0, 1.5),
       dt=st.sampled_from([None, 0.01, DT]), eps0=st.sampled_from([0.0, 0.5]))
def test_result_satisfies_every_constraint_and_is_minimal(seed, scale, dt, eps0):
    rng = np.random.default_rng(seed)
    field = ShellField()
    q = _safe_state(rng, field, max_h=0.1)
    v_nom = _toward(field, q, scale) + rng.normal(size=ARM.nq) * 0.2 * scale
    f = SafetyFilter(ARM, SAMPLES, alpha=20.0, dt=dt, robustness=eps0)
    res = f.filter(q, v_nom, field)
    assert np.all(np.isfinite(res.v))
    lo, hi = _box(q, v_nom, dt)
    if res.status is FilterStatus.NOMINAL:
        assert res.v is not v_nom and np.array_equal(res.v, v_nom)
        assert np.all(_rows(field, q, v_nom, v_nom, 20.0, eps0, dt) >= 0)
        return
    # v_nom violated something (a row or the box), else it would have been returned as is
    assert np.any(_rows(field, q, v_nom, v_nom, 20.0, eps0, dt) < 0) or np.any(
        (v_nom < lo) | (v_nom > hi)) or dt is not None
    if res.status is FilterStatus.SOLVED:
        assert np.all(res.v >= lo - 1e-12) and np.all(res.v <= hi + 1e-12)
        assert np.all(_rows(field, q, res.v, v_nom, 20.0, eps0, dt) >= -1e-8)
        assert f.builder.violation(f.builder.lift(res.v)) <= 1e-8
        assert res.violation <= 1e-8
        assert not res.active[~MOV].any()
    else:
        assert res.status is FilterStatus.BRAKE and np.array_equal(res.v, np.zeros(ARM.nq))


def test_nominal_is_returned_exactly_when_feasible():
    field = ShellField()
    rng = np.random.default_rng(5)
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0, dt=DT)
    q = _safe_state(rng, field, min_h=0.05, max_h=0.3)
    v_nom = np.array([0.011, -0.0203, 0.0077, 0.05])
    res = f.filter(q, v_nom, field)
    assert res.status is FilterStatus.NOMINAL and not res.intervened
    assert np.array_equal(res.v, v_nom) and res.solve_time == 0.0
    # ... and a command into the obstacle near it is changed
    q = _safe_state(rng, field, max_h=0.01)
    res = f.filter(q, _toward(field, q, 1.0), field)
    assert res.status is FilterStatus.SOLVED and res.intervened


def test_single_active_row_matches_the_closed_form_projection():
    """One sample, one half-space, no margin: v* = v_nom + max(0, b − g·v_nom)/|g|² · g."""
    samples = Samples(np.array([3]), np.array([[0.1, 0.02, 0.0]]), 0.05, np.array([True]))
    q = np.array([0.2, -0.5, 0.8, 0.3])
    normal = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    field = PlaneField(normal=normal, offset=ARM.positions(q, samples)[0] @ normal - 0.01)
    alpha = 5.0
    f = SafetyFilter(ARM, samples, alpha=alpha)
    y, J = ARM.kinematics(q, samples)
    fq = field.query(y)
    g = fq.gradient[0] @ J[0]
    assert fq.value[0] > 0
    v_nom = -0.05 * g / np.linalg.norm(g) - (alpha * fq.value[0]) * g / (g @ g)
    b = -alpha * fq.value[0]
    expected = v_nom + max(0.0, b - g @ v_nom) / (g @ g) * g
    for solver in ("daqp", "osqp"):
        res = SafetyFilter(ARM, samples, alpha=alpha, solver=solver).filter(q, v_nom, field)
        assert res.status is FilterStatus.SOLVED
        np.testing.assert_allclose(res.v, expected, atol=1e-8)
        assert res.active[0]
    assert f.filter(q, v_nom, field).active.all()


def test_daqp_and_osqp_agree():
    field = ShellField()
    rng = np.random.default_rng(21)
    filters = {s: SafetyFilter(ARM, SAMPLES, alpha=15.0, dt=DT, solver=s) for s in ("daqp", "osqp")}
    compared = 0
    for _ in range(40):
        q = _safe_state(rng, field, max_h=0.05)
        v_nom = _toward(field, q, rng.uniform(0.3, 1.0)) + rng.normal(size=ARM.nq) * 0.3
        out = {s: f.filter(q, v_nom, field) for s, f in filters.items()}
        assert out["daqp"].status is out["osqp"].status
        if out["daqp"].status is FilterStatus.SOLVED:
            np.testing.assert_allclose(out["daqp"].v, out["osqp"].v, atol=1e-6)
            compared += 1
    assert compared >= 20
    # OSQP kept one workspace for the fixed sparsity pattern
    assert filters["osqp"].solver._solver is not None


class MovingPlane(PlaneField):
    """A half-space whose boundary advances: ∂h/∂t = −speed."""

    def __init__(self, speed, **kw):
        super().__init__(**kw)
        self.speed = speed

    def query(self, points):
        fq = super().query(points)
        return FieldQuery(fq.value, fq.gradient, np.full_like(fq.value, -self.speed))


WALL = {"normal": (-1.0, 0.0, 0.0), "offset": -0.3}  # safe side: x < 0.3


def _buried(field):
    """The forearm through the wall: recovery needs a large ḣ."""
    q = np.array([0.0, 0.3, 0.5, 0.0])
    h = field.query(ARM.positions(q, SAMPLES)).value[MOV]
    assert h.min() < 0
    return q


def test_infeasible_static_qp_brakes():
    field = PlaneField(**WALL)
    q = _buried(field)
    f = SafetyFilter(ARM, SAMPLES, alpha=20.0, dt=DT, v_max=0.05)
    res = f.filter(q, np.full(ARM.nq, 0.04), field)
    assert res.status is FilterStatus.BRAKE and res.status.is_fallback
    assert np.array_equal(res.v, np.zeros(ARM.nq)) and res.unsafe and res.violation > 0


def test_infeasible_with_approaching_obstacle_returns_least_violating_velocity():
    field = MovingPlane(0.5, **WALL)
    q = _buried(field)
    f = SafetyFilter(ARM, SAMPLES, alpha=20.0, dt=DT, v_max=0.05, speed_floor=1.0)
    res = f.filter(q, np.zeros(ARM.nq), field)
    assert res.status is FilterStatus.RELAXED and np.all(np.isfinite(res.v))
    assert np.all(np.abs(res.v) <= 0.05 + 1e-12)
    # it violates the rows by less than braking would
    brake = f.builder.row_violation(f.builder.lift(np.zeros(ARM.nq)), f._rows)
    assert 0 < res.violation < brake
    forced = SafetyFilter(ARM, SAMPLES, alpha=20.0, dt=DT, v_max=0.05, fallback="brake")
    assert forced.filter(q, np.zeros(ARM.nq), field).status is FilterStatus.BRAKE
    relax = SafetyFilter(ARM, SAMPLES, alpha=20.0, dt=DT, v_max=0.05, fallback="relax")
    assert relax.filter(q, np.zeros(ARM.nq), PlaneField(**WALL)).status is FilterStatus.RELAXED


def test_relaxed_fallback_outruns_an_approaching_obstacle_to_first_order():
    # No certified velocity exists. The fallback must use the whole velocity box (not the
    # 10% floor a zero command sizes) and beat braking on the continuous-time rows
    # ∇hᵀJv + ∂h/∂t + αh: the margin-weighted least violation chose near-standstill here.
    field = MovingPlane(0.5, **WALL)
    q = _buried(field)
    f = SafetyFilter(ARM, SAMPLES, alpha=20.0, dt=DT, v_max=1.0)
    res = f.filter(q, np.zeros(ARM.nq), field)
    assert res.status is FilterStatus.RELAXED and np.all(np.isfinite(res.v))
    assert np.all(np.abs(res.v) <= 1.0 + 1e-12) and np.max(np.abs(res.v)) > 0.1 + 1e-6
    y, J = ARM.kinematics(q, SAMPLES)
    fq = field.query(y)

    def worst_rate(v):
        return float((np.einsum("na,nab,b->n", fq.gradient, J, v) + fq.dhdt
                      + 20.0 * fq.value)[MOV].min())

    assert worst_rate(res.v) > worst_rate(np.zeros(ARM.nq)) + 0.05


def test_sample_below_zero_is_driven_back_when_possible():
    field = PlaneField(**WALL)
    q = _buried(field)
    f = SafetyFilter(ARM, SAMPLES, alpha=1.0, dt=DT, speed_floor=1.0)
    res = f.filter(q, np.zeros(ARM.nq), field)
    assert res.status is FilterStatus.SOLVED and res.unsafe
    y, J = ARM.kinematics(q, SAMPLES)
    hdot = np.einsum("na,nab,b->n", field.query(y).gradient, J, res.v)[MOV]
    low = res.h[MOV] < 0
    assert np.all(hdot[low] >= -1.0 * res.h[MOV][low] - 1e-9)


def test_solver_failure_and_garbage_answers_fall_back(monkeypatch):
    field = ShellField()
    rng = np.random.default_rng(2)
    q = _safe_state(rng, field, max_h=0.05)
    v_nom = _toward(field, q, 1.0)
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0, dt=DT)
    nx = f.builder.layout.nx
    monkeypatch.setattr(f.solver, "solve", lambda qp: SolveOutput(np.zeros(nx),
                                                                  SolveStatus.FAILED, 0, 0.0))
    assert f.filter(q, v_nom, field).status is FilterStatus.BRAKE
    # an "optimal" answer that violates the rows is not trusted
    bad = np.concatenate([v_nom, np.zeros(nx - ARM.nq)])
    monkeypatch.setattr(f.solver, "solve", lambda qp: SolveOutput(bad, SolveStatus.OPTIMAL, 1,
                                                                  0.0))
    res = f.filter(q, v_nom, field)
    assert res.status is FilterStatus.BRAKE and np.array_equal(res.v, np.zeros(ARM.nq))


def test_non_finite_inputs_never_raise_nor_return_nan():
    field = ShellField()
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0, dt=DT)
    q = ARM.q_home
    res = f.filter(q, np.array([np.nan, 0.1, np.inf, 0.0]), field)
    assert not res.nominal_valid and np.all(np.isfinite(res.v))
    assert res.status is FilterStatus.NOMINAL and np.array_equal(res.v, np.zeros(ARM.nq))
    res = f.filter(np.array([0.0, np.nan, 0.0, 0.0]), np.ones(ARM.nq), field)
    assert res.status is FilterStatus.INVALID_STATE and np.array_equal(res.v, np.zeros(ARM.nq))
    assert res.h_min == -np.inf and np.all(np.isfinite(res.h))
    res = f.filter(q, np.ones(ARM.nq), NaNField())
    assert res.status is FilterStatus.BRAKE and np.array_equal(res.v, np.zeros(ARM.nq))
    with pytest.raises(InvalidInputError):
        f.filter(np.zeros(3), np.zeros(ARM.nq), field)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"alpha": 0.0}, "alpha"), ({"alpha": -1.0}, "alpha"), ({"alpha": np.ones(3)}, "alpha"),
    ({"alpha": 100.0, "dt": DT}, "alpha·dt"), ({"dt": -0.1}, "dt"),
    ({"robustness": -1.0}, "robustness"), ({"clf_gain": 0.0}, "clf_gain"),
    ({"v_max": np.ones(3)}, "v_max"), ({"v_max": 0.0}, "v_max"),
    ({"joint_limit_alpha": 1000.0, "dt": DT}, "joint_limit_alpha"),
    ({"speed_floor": 2.0}, "speed_floor"), ({"clf_penalty": 0.0}, "clf_penalty"),
])
def test_bad_parameters_raise_clear_errors(kwargs, match):
    with pytest.raises(FilterError, match=match):
        SafetyFilter(ARM, SAMPLES, **kwargs)


def test_bad_samples_and_options_raise():
    with pytest.raises(UnknownOptionError, match="'daqp', 'osqp'"):
        SafetyFilter(ARM, SAMPLES, solver="cvxpy")
    with pytest.raises(UnknownOptionError, match="fallback"):
        SafetyFilter(ARM, SAMPLES, fallback="pray")
    with pytest.raises(FilterError, match="points"):
        SafetyFilter(ARM, SAMPLES._replace(points=np.zeros((len(SAMPLES.link), 2))))
    with pytest.raises(FilterError, match="movable"):
        SafetyFilter(ARM, SAMPLES._replace(movable=SAMPLES.movable[:-1]))
    with pytest.raises(FilterError, match="no movable"):
        SafetyFilter(ARM, SAMPLES._replace(movable=np.zeros(len(SAMPLES.link), bool)))
    with pytest.raises(FilterError, match="robot must provide"):
        SafetyFilter(object(), SAMPLES)


def test_robustness_term_tightens_the_rows():
    field = ShellField()
    rng = np.random.default_rng(8)
    eps0 = 0.02
    plain = SafetyFilter(ARM, SAMPLES, alpha=10.0)
    robust = SafetyFilter(ARM, SAMPLES, alpha=10.0, robustness=eps0)
    tightened = 0
    for _ in range(30):
        q = _safe_state(rng, field, max_h=0.05)
        v_nom = _toward(field, q, 0.2)
        a, b = plain.filter(q, v_nom, field), robust.filter(q, v_nom, field)
        if b.status is not FilterStatus.SOLVED:
            assert b.status is FilterStatus.NOMINAL or b.status is FilterStatus.BRAKE
            continue
        assert np.all(_rows(field, q, b.v, v_nom, 10.0, eps0=eps0) >= -1e-8)
        y, J = ARM.kinematics(q, SAMPLES)
        g = np.einsum("na,nab->nb", field.query(y).gradient, J)[MOV]
        worst = np.argmin(field.query(y).value[MOV])
        # the robust velocity pushes the closest sample away at least as hard
        assert g[worst] @ b.v >= g[worst] @ a.v - 1e-8
        tightened += a.status is FilterStatus.NOMINAL and b.status is FilterStatus.SOLVED
    assert tightened >= 3


def test_clf_pulls_toward_the_target_and_stays_soft():
    field = PlaneField(offset=-5.0)  # far away: only the CLF acts
    q = ARM.q_home.copy()
    target = ARM.ee_position(q) + np.array([0.05, -0.04, 0.03])
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0, dt=DT, clf_gain=5.0, clf_penalty=10.0)
    idle = f.filter(q, np.zeros(ARM.nq), field)
    assert idle.status is FilterStatus.NOMINAL  # no target: the CLF row is vacuous
    res = f.filter(q, np.zeros(ARM.nq), field, ee_target=target)
    assert res.status is FilterStatus.SOLVED and res.clf_slack >= 0
    err = ARM.ee_position(q) - target
    vdot = err @ ARM.ee_jacobian(q) @ res.v
    V = 0.5 * err @ err
    assert vdot < 0 and vdot <= -5.0 * V + res.clf_slack + 1e-9
    # following the filtered velocity reaches the target
    for _ in range(300):
        q = q + DT * f.filter(q, np.zeros(ARM.nq), field, ee_target=target).v
    assert np.linalg.norm(ARM.ee_position(q) - target) < 0.3 * np.linalg.norm(err)
    # the CLF never overrides safety: against a nearby obstacle the rows still hold
    shell = ShellField()
    rng = np.random.default_rng(4)
    f2 = SafetyFilter(ARM, SAMPLES, alpha=10.0, dt=DT, clf_gain=5.0)
    for _ in range(10):
        q = _safe_state(rng, shell, max_h=0.03)
        tgt = shell.center()  # inside the obstacle: unreachable
        res = f2.filter(q, np.zeros(ARM.nq), shell, ee_target=tgt)
        assert res.status is FilterStatus.SOLVED or res.status is FilterStatus.NOMINAL
        assert np.all(_rows(shell, q, res.v, np.zeros(ARM.nq), 10.0, dt=DT) >= -1e-8)


def test_constraint_compute_returns_consistent_inequalities():
    q = np.array([2.45, -2.49, 0.0, 1.0])
    v_nom = np.array([1.0, -1.0, 0.5, 0.0])
    lay = VariableLayout(ARM.nq)
    ctx = FilterContext(q, np.zeros(1), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3, 4)),
                        v_nominal=v_nom)
    G, h = VelocityLimit(ARM.v_max).compute(ctx, lay)
    np.testing.assert_array_equal(G, np.vstack([np.eye(4), -np.eye(4)]))
    np.testing.assert_array_equal(h, np.concatenate([ARM.v_max, ARM.v_max]))
    ineq = JointPositionLimit(ARM.q_min, ARM.q_max, 1.0 / DT, ARM.v_max).compute(ctx, lay)
    assert isinstance(ineq, Inequality)
    # the filtered velocity keeps q + dt·v inside the range exactly
    res = SafetyFilter(ARM, SAMPLES, dt=DT).filter(q, v_nom, PlaneField(offset=-5.0))
    assert np.all(ineq.G @ res.v <= ineq.h + 1e-12)
    q_next = q + DT * res.v
    assert np.all(q_next <= ARM.q_max + 1e-12) and np.all(q_next >= ARM.q_min - 1e-12)
    assert q_next[0] > 2.45 and abs(q_next[1] - ARM.q_min[1]) < 1e-12


def test_cbf_compute_matches_independent_rows():
    field = ShellField()
    rng = np.random.default_rng(13)
    q = _safe_state(rng, field, max_h=0.05)
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0)
    y, J = ARM.kinematics(q, SAMPLES)
    fq = field.query(y)
    ctx = FilterContext(q, fq.value[MOV], fq.gradient[MOV], fq.dhdt[MOV], J[MOV])
    G, h = f.cbf.compute(ctx, f.builder.layout)
    v = rng.normal(size=ARM.nq)
    np.testing.assert_allclose(h - G @ v, _rows(field, q, v, v, 10.0), atol=1e-12)


def test_reports_follow_the_samples_order():
    """A non-movable sample in the middle: h and active are reported in the caller's order."""
    samples = SAMPLES._replace(movable=np.roll(SAMPLES.movable, 4))
    field = ShellField()
    rng = np.random.default_rng(3)
    q = _safe_state(rng, field, max_h=0.05)
    f = SafetyFilter(ARM, samples, alpha=10.0, dt=DT)
    res = f.filter(q, _toward(field, q, 1.0), field)
    np.testing.assert_allclose(res.h, field.query(ARM.positions(q, samples)).value)
    assert res.h_min == res.h[samples.movable].min()
    assert not res.active[~samples.movable].any() and np.all(res.margin[~samples.movable] == 0)


def test_stale_field_is_extrapolated_with_approaching_rate():
    field = MovingPlane(0.2, offset=-0.05)
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0)
    field.t = 0.0
    fresh = f.filter(ARM.q_home, np.zeros(ARM.nq), field, t=0.0)
    stale = f.filter(ARM.q_home, np.zeros(ARM.nq), field, t=0.1)
    assert stale.h_min == pytest.approx(fresh.h_min)  # h is reported as queried ...
    assert np.all(f._h <= fresh.h[MOV] - 0.2 * 0.1 + 1e-12)  # ... the rows use h + Δt·∂h/∂t


# ---------------------------------------------------------------- local bounds, escape, level
def test_local_field_bounds_hold_on_their_boxes_and_beat_the_global_ones():
    from psf_gym.field import SafetyFunction
    from psf_gym.filter.local_bounds import local_field_bounds
    from psf_gym.grid import VoxelGrid

    rng = np.random.default_rng(0)
    grid = VoxelGrid((0, 0, 0), (0.4, 0.4, 0.4), (10, 10, 10))
    h = np.maximum(rng.normal(size=(10, 10, 10)).cumsum(0).cumsum(1) * 0.01, 0.0)
    psf = SafetyFunction(grid, h)
    centres = rng.uniform(-0.02, 0.42, (40, 3))
    radius = rng.uniform(0.0, 0.05, 40)
    gb, hb = local_field_bounds(psf, centres, radius)
    assert np.all(gb <= psf.gradient_bound() + 1e-12) and np.all(hb <= psf.hessian_bound() + 1e-9)
    assert hb.min() < psf.hessian_bound()
    step = 1e-6
    for c, r, g_max, h_max in zip(centres, radius, gb, hb, strict=True):
        y = c + rng.uniform(-1, 1, (64, 3)) * r
        e = rng.normal(size=(64, 3))
        e /= np.linalg.norm(e, axis=1)[:, None]
        _, g0 = psf.evaluate(y)
        _, g1 = psf.evaluate(y + step * e)
        assert np.all(np.linalg.norm(g0, axis=1) <= g_max + 1e-9)
        # ∇h is Lipschitz with the local constant along each short segment inside the box
        ok = np.all(np.abs(y + step * e - c) <= r, axis=1)
        lip = np.linalg.norm(g1 - g0, axis=1)[ok] / step
        assert np.all(lip <= h_max * (1 + 1e-6) + 1e-6)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 1.0))
def test_candidate_curvature_never_exceeds_the_box_form(seed, scale):
    from psf_gym.filter.margin import candidate_curvature, curvature_at

    rng = np.random.default_rng(seed)
    q = rng.uniform(-2, 2, ARM.nq)
    _, J = ARM.kinematics(q, SAMPLES)
    support = joint_support(ARM, SAMPLES)
    dbar, c = kinematic_bounds(J, ARM.v_max, DT, support)
    v = rng.uniform(-1, 1, ARM.nq) * ARM.v_max * scale
    for i in np.flatnonzero(MOV):
        args = (0.3, v, DT, 5.0, 2.0, 0.7)
        exact = candidate_curvature(J[i], support[i], dbar[i], *args)
        box = curvature_at(J[i], dbar[i], c[i], *args)
        assert 0.0 <= exact <= box * (1 + 1e-12) + 1e-15


def _hold_ok(field, q, v, h0_level, alpha, dt, taus=64):
    """Whether every movable sample keeps H(τ) − ℓ ≥ (1 − ατ)(H(0) − ℓ) on [0, dt]."""
    h0 = field.value(ARM.positions(q, SAMPLES)[MOV], field.t)
    for tau in np.linspace(0.0, dt, taus):
        h = field.value(ARM.positions(q + tau * v, SAMPLES)[MOV], field.t + tau)
        if np.any(h - h0_level < (1 - alpha * tau) * (h0 - h0_level) - 1e-9):
            return False
    return True


def test_escape_from_an_approaching_obstacle_is_certified_over_the_hold_period():
    rng = np.random.default_rng(3)
    alpha = 10.0
    f = SafetyFilter(ARM, SAMPLES, alpha=alpha, dt=DT)  # default speed floor 0.1
    escaped = wide = 0
    for _ in range(30):
        still = ShellField()
        q = _safe_state(rng, still, min_h=1e-3, max_h=0.02)
        y = ARM.positions(q, SAMPLES)[MOV]
        i = np.argmin(still.value(y))
        towards = y[i] - still.center()
        field = ShellField(velocity=0.3 * towards / np.linalg.norm(towards))  # shell closes in
        res = f.filter(q, np.zeros(ARM.nq), field)
        if res.status is FilterStatus.NOMINAL:
            continue  # standing still is certified here: nothing to escape from
        if res.status is FilterStatus.SOLVED:
            escaped += 1
            wide += bool(np.any(np.abs(res.v) > 0.1 * ARM.v_max + 1e-9))  # beyond the floor
            assert res.violation == 0.0 and np.all(np.abs(res.v) <= ARM.v_max + 1e-12)
            assert _hold_ok(field, q, res.v, 0.0, alpha, DT)
    assert escaped >= 3 and wide >= 1


def _line_search_reference(f, ctx, qp, v_nom):
    # The Python loop that escape.line_search compiled into SampleCBF.scan (session 6 code).
    from psf_gym.filter.escape import ESCAPE_SAMPLES, LINE_SEARCH_STEPS, VERIFY_TOL

    rows, n = f._rows, f.n
    demand = qp.lower[rows] - qp.A[rows, :n] @ v_nom
    worst = np.argsort(demand)[::-1][:ESCAPE_SAMPLES]
    worst = worst[np.linalg.norm(ctx.gradient[worst], axis=1) > 0.0]
    if worst.size == 0:
        return None
    g = ctx.gradient[worst] / np.linalg.norm(ctx.gradient[worst], axis=1)[:, None]
    groups = [[k] for k in range(worst.size)] + ([list(range(worst.size))]
                                                  if worst.size > 1 else [])
    lo, hi = qp.lo[:n], qp.hi[:n]
    for grp in groups:
        J = ctx.jacobians[worst[grp]].reshape(-1, n)
        d = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(J.shape[0]), g[grp].reshape(-1))
        d /= max(float(np.linalg.norm(ctx.jacobians[worst[grp[0]]] @ d)), 1e-12)
        for base in (v_nom, f._zeros):
            for lam in LINE_SEARCH_STEPS:
                v = base + lam * d
                if np.any(v < lo - 1e-12) or np.any(v > hi + 1e-12):
                    break
                if f.cbf.verify(ctx, qp, rows.start, f.builder.lift(v), f._margin) <= VERIFY_TOL:
                    return np.clip(v, lo, hi)
    return None


def test_compiled_line_search_equals_the_python_loop(monkeypatch):
    from psf_gym.filter import escape as escape_mod

    real, seen = escape_mod.line_search, []

    def checked(f, ctx, qp, v_nom):
        want = _line_search_reference(f, ctx, qp, v_nom)
        got = real(f, ctx, qp, v_nom)
        seen.append(got is not None)
        assert (got is None) == (want is None)
        if got is not None:
            np.testing.assert_array_equal(got, want)
        return got

    monkeypatch.setattr(escape_mod, "line_search", checked)
    rng = np.random.default_rng(3)
    f = SafetyFilter(ARM, SAMPLES, alpha=10.0, dt=DT)
    # The default tolerance (the searches here all fail, as in the moving scene), then looser
    # ones so that candidates at every step index certify.
    for tol in (escape_mod.VERIFY_TOL, 3e-3, 3e-2, 1e3):
        monkeypatch.setattr(escape_mod, "VERIFY_TOL", tol)
        for speed in (0.3, 1.2):
            for _ in range(6):
                still = ShellField()
                q = _safe_state(rng, still, min_h=1e-3, max_h=0.02)
                y = ARM.positions(q, SAMPLES)[MOV]
                towards = y[np.argmin(still.value(y))] - still.center()
                field = ShellField(velocity=speed * towards / np.linalg.norm(towards))
                f.filter(q, rng.uniform(-0.5, 0.5, ARM.nq) * ARM.v_max, field)
                f.filter(q, np.zeros(ARM.nq), field)  # held still: one base, not two
    assert seen.count(True) >= 3 and False in seen  # certified and failed searches compared


def test_level_keeps_h_above_it_over_the_hold_period():
    rng = np.random.default_rng(4)
    field, level, alpha = ShellField(), 0.01, 20.0
    f = SafetyFilter(ARM, SAMPLES, alpha=alpha, dt=DT, level=level)
    for _ in range(5):
        q = _safe_state(rng, field, min_h=level + 1e-3, max_h=level + 0.02)
        res = f.filter(q, _toward(field, q, 1.0), field)
        assert res.status is FilterStatus.SOLVED
        assert _hold_ok(field, q, res.v, level, alpha, DT)
    with pytest.raises(FilterError, match="level"):
        SafetyFilter(ARM, SAMPLES, level=-1.0)
