"""The fused hot path of ``SafetyFilter.filter`` against the stage-by-stage reference path.

The fused kernel (:mod:`psf_gym.filter.fused`) must leave exactly the QP that the constraint
objects build through ``QPBuilder`` (``reference=True``), so every result field must agree to
round-off (in fact bitwise: the same compiled kernels run in the same order) on states near
the obstacles of a real FR3 scene, across the filter's options, and the calls it leaves out
must take the reference path.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym.field import FieldQuery
from psf_gym.filter import FilterStatus, SafetyFilter
from psf_gym.filter import safety_filter as sf_mod
from psf_gym.filter.margin import kinematic_bounds
from psf_gym.geometry import Box, Sphere
from psf_gym.grid import VoxelGrid
from psf_gym.pipeline import PSFPipeline
from psf_gym.robot import fr3

DT = 0.01
SHAPES = (Box((0.55, 0.35, 0.3), (0.08, 0.08, 0.3)), Sphere((0.45, -0.35, 0.7), 0.1),
          Box((-0.3, 0.5, 0.9), (0.1, 0.1, 0.05)))
FIELDS = ("v", "h", "active", "margin")


@pytest.fixture(scope="module")
def scene():
    robot = fr3()
    samples = robot.sample_surface(0.1)
    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (50, 50, 50))
    pipe = PSFPipeline(grid, samples.coverage_radius, border=(True,) * 4 + (False, True))
    pipe.build_from_shapes(SHAPES)
    rng = np.random.default_rng(0)
    states = []
    while len(states) < 12:
        q = np.clip(robot.q_home + rng.normal(size=robot.nq) * 0.5, robot.q_min, robot.q_max)
        h = pipe.psf.query(robot.positions(q, samples)).value[samples.movable]
        if 0.0 < h.min() <= 0.02:
            v = rng.uniform(-1.0, 1.0, robot.nq) * robot.v_max
            states.append((q, v))
    return robot, samples, pipe.psf, states


def _same(a, b):
    """Every FilterResult field of a (fused) equals b's (reference) to 1e-12."""
    assert a.status is b.status
    for name in FIELDS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12,
                                   err_msg=name)
    for name in ("h_min", "violation", "clf_slack"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), abs=1e-12), name


def _no_reference(monkeypatch):
    """Make the reference front end fail, so that a call proves it took the fused path."""
    def boom(*args, **kwargs):
        raise AssertionError("the reference path ran")
    monkeypatch.setattr(sf_mod, "reference_front", boom)


def _qp_state(f):
    qp, cbf = f.builder.qp, f.cbf
    return [a.copy() for a in (qp.A, qp.blower, qp.bupper, qp.f, cbf.dbar, cbf.c, cbf.secant,
                               cbf.nominal, f._h, f._dhdt)]


def test_fused_rows_are_the_reference_rows(scene, monkeypatch):
    robot, samples, psf, states = scene
    fused, ref = SafetyFilter(robot, samples, dt=DT), SafetyFilter(robot, samples, dt=DT)
    statuses = set()
    for q, v in states:
        for cmd in (v, 0.05 * v):  # adversarial (QP) and slow (mostly nominal) commands
            b = ref.filter(q, cmd, psf, reference=True)
            with monkeypatch.context() as m:
                _no_reference(m)
                a = fused.filter(q, cmd, psf)
            _same(a, b)
            statuses.add(a.status)
            for x, y in zip(_qp_state(fused), _qp_state(ref), strict=True):
                np.testing.assert_array_equal(x, y)
    assert {FilterStatus.NOMINAL, FilterStatus.SOLVED} <= statuses


OPTIONS = [
    {},
    {"dt": None},
    {"time_derivative": "full"},
    {"time_derivative": "ignore", "robustness": 0.01},
    {"level": 0.002, "d2hdt2_bound": 0.5},
    {"hessian_bound": 50.0, "gradient_bound": 2.0},  # global scalar bounds, broadcast
    {"speed_floor": 1.0, "alpha": 50.0},
    {"clf_gain": 2.0},  # CLF configured, no target in the call: still fused
]


@pytest.mark.parametrize("options", OPTIONS, ids=[str(o) for o in OPTIONS])
def test_fused_matches_reference_for_every_option(scene, options):
    robot, samples, psf, states = scene
    kw = {"dt": DT, **options}
    fused, ref = SafetyFilter(robot, samples, **kw), SafetyFilter(robot, samples, **kw)
    for k, (q, v) in enumerate(states[:6]):
        t = psf.t + 0.003 * k  # stale field: the rows extrapolate h with ∂h/∂t
        _same(fused.filter(q, v, psf, t=t), ref.filter(q, v, psf, t=t, reference=True))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.0, 1.0), speed=st.floats(0.0, 0.5))
def test_fused_matches_reference_on_random_states(scene, seed, scale, speed):
    robot, samples, psf, states = scene
    rng = np.random.default_rng(seed)
    q0, _ = states[seed % len(states)]
    q = np.clip(q0 + rng.normal(size=robot.nq) * 0.05, robot.q_min, robot.q_max)
    v = rng.uniform(-scale, scale, robot.nq) * robot.v_max
    psf.boundary_speed = speed  # the query's moving-boundary worst case
    try:
        fused, ref = _filters(robot, samples)
        _same(fused.filter(q, v, psf), ref.filter(q, v, psf, reference=True))
    finally:
        psf.boundary_speed = 0.0


_CACHE = {}


def _filters(robot, samples):
    if "f" not in _CACHE:
        _CACHE["f"] = SafetyFilter(robot, samples, dt=DT), SafetyFilter(robot, samples, dt=DT)
    return _CACHE["f"]


def test_non_contiguous_movable_block_is_reordered(scene, monkeypatch):
    robot, samples, psf, states = scene
    mov = np.roll(samples.movable, 5)
    s2 = samples._replace(movable=mov)
    fused, ref = SafetyFilter(robot, s2, dt=DT), SafetyFilter(robot, s2, dt=DT)
    assert fused._order is not None
    for q, v in states[:4]:
        b = ref.filter(q, v, psf, reference=True)
        with monkeypatch.context() as m:
            _no_reference(m)
            a = fused.filter(q, v, psf)
        _same(a, b)
        assert np.all(a.margin[~mov] == 0.0) and not a.active[~mov].any()


class _Proxy:
    """A field with only ``query``: the fused path cannot read its coefficients."""

    def __init__(self, psf):
        self._psf = psf

    def query(self, points) -> FieldQuery:
        return self._psf.query(points)

    def hessian_bound(self):
        return self._psf.hessian_bound()


def test_unsupported_calls_take_the_reference_path(scene, monkeypatch):
    robot, samples, psf, states = scene
    q, v = states[0]
    f = SafetyFilter(robot, samples, dt=DT, clf_gain=2.0)
    calls = []
    front = sf_mod.reference_front
    monkeypatch.setattr(sf_mod, "reference_front", lambda *a: calls.append(1) or front(*a))
    f.filter(q, v, _Proxy(psf))
    f.filter(q, v, psf, ee_target=robot.ee_position(q) + 0.1)
    assert len(calls) == 2
    f.filter(q, v, psf)
    assert len(calls) == 2


def test_wide_reach_boxes_fall_back_to_the_reference_path(scene, monkeypatch):
    """dt = 1 s: every reach box covers more blocks than the cache serves; the fused kernel
    hands the call to the reference path, which uses the global bounds there."""
    robot, samples, psf, states = scene
    q, v = states[1]
    fused = SafetyFilter(robot, samples, dt=1.0, alpha=1.0)
    ref = SafetyFilter(robot, samples, dt=1.0, alpha=1.0)
    b = ref.filter(q, v, psf, reference=True)
    calls = []
    front = sf_mod.reference_front
    monkeypatch.setattr(sf_mod, "reference_front", lambda *a: calls.append(1) or front(*a))
    _same(fused.filter(q, v, psf), b)
    assert calls == [1]


def test_non_finite_field_brakes_on_both_paths(scene):
    robot, samples, psf, states = scene
    q, v = states[2]
    bad = pickle.loads(pickle.dumps(psf))
    # Corrupt ∂h/∂t behind the field's back (its previous samples): the filter must brake.
    bad._prev, bad._dt_inv, bad._rate = np.full_like(bad.h, np.inf), 1.0, None
    a = SafetyFilter(robot, samples, dt=DT).filter(q, v, bad)
    b = SafetyFilter(robot, samples, dt=DT).filter(q, v, bad, reference=True)
    assert a.status is b.status is FilterStatus.BRAKE
    assert np.all(a.v == 0.0)
    _same(a, b)


def test_pickled_filter_keeps_its_fused_buffers_linked(scene):
    robot, samples, psf, states = scene
    f = SafetyFilter(robot, samples, dt=DT)
    clone = pickle.loads(pickle.dumps(f))
    qp = clone.builder.qp
    assert np.shares_memory(qp.lo, qp.blower) and np.shares_memory(qp.lower, qp.blower)
    for q, v in states[:4]:
        _same(clone.filter(q, v, psf), f.filter(q, v, psf, reference=True))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), dt=st.floats(1e-3, 0.5))
def test_grown_distances_are_the_matrix_exponential(seed, n, dt):
    """d̄ = exp(B·dt)·d, (B x)_j = Σ_{k>j} v̄_k x_k on supported joints (margin docstring)."""
    rng = np.random.default_rng(seed)
    jac = rng.normal(size=(1, 3, n))
    vb = rng.uniform(0.0, 3.0, n)
    support = rng.uniform(size=(1, n)) > 0.3
    dbar, _ = kinematic_bounds(jac, vb, dt, support)
    s = support[0]
    B = np.triu(np.ones((n, n)), 1) * vb[None, :] * s[:, None]
    d = np.linalg.norm(jac[0], axis=0) * s
    expected = scipy.linalg.expm(B * dt) @ d
    np.testing.assert_allclose(dbar[0], expected, rtol=1e-12, atol=1e-15)


def test_updated_field_is_reread_by_the_fused_path(scene, monkeypatch):
    """The fused step caches a field's arrays and bounds per coefficient array: an update
    (new arrays, new block cache, a ∂h/∂t) must be seen by the very next call."""
    robot, samples, psf, states = scene
    moved = pickle.loads(pickle.dumps(psf))
    fused, ref = SafetyFilter(robot, samples, dt=DT), SafetyFilter(robot, samples, dt=DT)
    q, v = states[3]
    before = fused.filter(q, v, moved)
    moved.update(np.roll(moved.h, 1, axis=0), moved.t + 0.05)  # the scene shifts by a cell
    with monkeypatch.context() as m:
        _no_reference(m)
        after = fused.filter(q, v, moved)
    _same(after, ref.filter(q, v, moved, reference=True))
    assert not np.array_equal(after.h, before.h)


def test_filter_buffers_are_views_of_the_arena(scene):
    robot, samples, _, _ = scene
    f = SafetyFilter(robot, samples, dt=DT)
    fb = f._fused._args[0]
    qp = f.builder.qp
    for a in (f._h, f._dhdt, f._margin, f.cbf.dbar, f.cbf.nominal, qp.A, qp.blower, qp.f,
              f.builder._x, f._fused.jac):
        assert np.shares_memory(a, fb)
    assert np.shares_memory(qp.lo, qp.blower) and f.solver.template is qp


def test_arena_views_hold_the_arrays():
    from psf_gym.errors import FilterError
    from psf_gym.filter.arena import Arena, view1, view2, view3

    rng = np.random.default_rng(0)
    arrays = [rng.normal(size=(2, 3, 4)), np.arange(5), rng.normal(size=(3, 2)),
              rng.uniform(size=(4, 3)) > 0.5, np.zeros(0), rng.normal(size=7)]
    arena = Arena(arrays)
    for a, v in zip(arrays, arena.views, strict=True):
        assert v.dtype == a.dtype and v.shape == a.shape
        np.testing.assert_array_equal(v, a)
    fb, ib, bb = arena.buffers
    lay = arena.layout
    np.testing.assert_array_equal(view3(fb, lay, 0), arrays[0])
    np.testing.assert_array_equal(view1(ib, lay, 1), arrays[1])
    np.testing.assert_array_equal(view2(fb, lay, 2), arrays[2])
    np.testing.assert_array_equal(view2(bb, lay, 3), arrays[3])
    np.testing.assert_array_equal(view1(fb, lay, 5), arrays[5])
    view1(fb, lay, 5)[:] = 1.0  # kernel views write through to the Python views
    assert np.all(arena.views[5] == 1.0)
    with pytest.raises(FilterError, match="float32"):
        Arena([np.zeros(3, dtype=np.float32)])
    with pytest.raises(FilterError, match="ndim 4"):
        Arena([np.zeros((1, 1, 1, 1))])


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_point_kinematics_into_is_point_kinematics(scene, seed):
    from psf_gym.robot.kinematics import point_kinematics, point_kinematics_into

    robot, samples, _, _ = scene
    q = np.random.default_rng(seed).uniform(robot.q_min, robot.q_max)
    args = robot.kernel_arguments(samples)
    pos, jac, status = point_kinematics(q, *args, True)
    out, jout = np.full(pos.shape, np.nan), np.full(jac.shape, np.nan)
    assert status == 0 and point_kinematics_into(q, *args, out, jout) == 0
    np.testing.assert_array_equal(out, pos)
    np.testing.assert_array_equal(jout, jac)
    q[2] = np.nan
    assert point_kinematics_into(q, *args, out, jout) == 1


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.0, 1.0))
def test_margin_free_lower_bound_never_exceeds_the_exact_violation(scene, seed, scale):
    """The fused check of v_nom skips the margins when the rows without them already fail:
    valid only if that bound is never above the exact violation."""
    from psf_gym.filter.certify import exact_violation, violation_lower_bound

    robot, samples, psf, states = scene
    f, _ = _filters(robot, samples)
    rng = np.random.default_rng(seed)
    q, _ = states[seed % len(states)]
    f.filter(q, rng.uniform(-1.0, 1.0, robot.nq) * robot.v_max, psf)  # fills the QP
    qp, r0, m = f.builder.qp, f._rows.start, f._h.shape[0]
    x = f.builder.lift(rng.uniform(-scale, scale, robot.nq) * robot.v_max).copy()
    s = qp.layout.s
    lb = violation_lower_bound(qp.A, qp.lower, qp.upper, qp.lo, qp.hi, x, r0, r0 + m, s)
    margin = np.empty(m)
    exact = exact_violation(qp.A, qp.lower, qp.upper, qp.lo, qp.hi, x, r0, r0 + m, s,
                            f._fused._jb, f._fused._gb, f.cbf.support, f.cbf.dbar, DT,
                            f._fused.hess, f._fused.grad_bound, 0.0, margin)
    assert np.all(margin >= 0.0)
    assert lb <= exact
