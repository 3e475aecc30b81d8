"""Integration of the safety filter with the real FR3 model and a real Poisson safety function.

The PSF is built as the wrapper builds it (analytic shapes inflated by the samples' coverage
radius and the interpolation margin, Poisson solve, C¹ spline), on a coarse 4 cm grid to stay
fast. The sampled-data guarantee is checked on the true kinematics: each filtered velocity is
held for dt and h is evaluated on a fine grid of instants.
"""

from __future__ import annotations

import numpy as np
import pytest

from psf_gym.filter import FilterStatus, SafetyFilter
from psf_gym.geometry import Box, Sphere
from psf_gym.grid import VoxelGrid
from psf_gym.pipeline import PSFPipeline
from psf_gym.robot import fr3

DT = 0.01
ALPHA = 10.0
SHAPES = (Box((0.55, 0.35, 0.3), (0.08, 0.08, 0.3)), Sphere((0.45, -0.35, 0.7), 0.1),
          Box((-0.3, 0.5, 0.9), (0.1, 0.1, 0.05)))


@pytest.fixture(scope="module")
def setup():
    robot = fr3()
    samples = robot.sample_surface(0.1)
    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (50, 50, 50))
    pipe = PSFPipeline(grid, samples.coverage_radius, border=(True,) * 4 + (False, True))
    pipe.build_from_shapes(SHAPES)
    return robot, samples, pipe.psf


def _states(robot, samples, psf, count, rng, max_h=0.01):
    out = []
    for _ in range(20000):
        q = np.clip(robot.q_home + rng.normal(size=robot.nq) * 0.5, robot.q_min, robot.q_max)
        h = psf.query(robot.positions(q, samples)).value[samples.movable]
        if 0.0 < h.min() <= max_h:
            out.append(q)
            if len(out) == count:
                return out
    raise RuntimeError("not enough states near the obstacles")


def _adversarial(robot, samples, psf, q, rng):
    pos, jac = robot.kinematics(q, samples)
    fq = psf.query(pos)
    m = np.flatnonzero(samples.movable)
    i = m[np.argmin(fq.value[m])]
    g = fq.gradient[i] @ jac[i]
    v = -g / (np.linalg.norm(g) + 1e-12) + rng.normal(size=robot.nq) * 0.3
    return np.clip(v, -1, 1) * robot.v_max


def _h_along(robot, samples, psf, q, v, steps=50):
    taus = np.linspace(0.0, DT, steps + 1)
    hs = np.array([psf.query(robot.positions(q + t * v, samples)).value[samples.movable]
                   for t in taus])
    return taus, hs


def test_sampled_data_guarantee_on_the_fr3(setup):
    robot, samples, psf = setup
    rng = np.random.default_rng(0)
    f = SafetyFilter(robot, samples, alpha=ALPHA, dt=DT)
    solved = 0
    for q in _states(robot, samples, psf, 25, rng):
        res = f.filter(q, _adversarial(robot, samples, psf, q, rng), psf)
        assert res.status in (FilterStatus.NOMINAL, FilterStatus.SOLVED, FilterStatus.BRAKE)
        solved += res.status is FilterStatus.SOLVED
        h0 = res.h[samples.movable]
        taus, hs = _h_along(robot, samples, psf, q, res.v)
        assert np.all(hs >= (1 - ALPHA * taus[:, None]) * h0[None] - 1e-12)
    assert solved >= 15


def test_braking_is_always_feasible_and_daqp_matches_osqp(setup):
    robot, samples, psf = setup
    rng = np.random.default_rng(1)
    fd = SafetyFilter(robot, samples, alpha=ALPHA, dt=DT)
    fo = SafetyFilter(robot, samples, alpha=ALPHA, dt=DT, solver="osqp")
    same = 0
    for q in _states(robot, samples, psf, 8, rng):
        assert fd.filter(q, np.zeros(robot.nq), psf).status is FilterStatus.NOMINAL
        v = _adversarial(robot, samples, psf, q, rng)
        a, b = fd.filter(q, v, psf), fo.filter(q, v, psf)
        assert a.status is b.status and a.violation <= 1e-8 and b.violation <= 1e-8
        np.testing.assert_allclose(a.v, b.v, atol=1e-6)
        same += 1
    assert same == 8


def _reach(robot, samples, psf, goal, f=None, steps=400, gain=3.0):
    """Damped-pseudo-inverse reaching, kinematic integration; (reached, stayed safe)."""
    q = robot.q_home.copy()
    safe = True
    for _ in range(steps):
        x = robot.ee_position(q)
        err = goal - x
        if np.linalg.norm(err) < 0.02:
            return True, safe
        J = robot.ee_jacobian(q)
        v = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), gain * err)
        v *= min(1.0, float(np.min(robot.v_max / (np.abs(v) + 1e-12))))
        if f is not None:
            v = f.filter(q, v, psf).v
        q = np.clip(q + DT * v, robot.q_min, robot.q_max)
        safe &= bool(psf.query(robot.positions(q, samples)).value[samples.movable].min() > 0)
    return False, safe


def test_goal_reaching_through_clutter_is_not_blocked(setup):
    """Goals the unfiltered reacher attains without leaving h > 0: the filtered one attains
    at least 90 % of them, and never leaves h > 0. (α·dt = 0.5: the home pose starts a few
    mm from the buffered boundary, where a small α forbids every approach.)"""
    robot, samples, psf = setup
    rng = np.random.default_rng(2)
    f = SafetyFilter(robot, samples, alpha=0.5 / DT, dt=DT)
    goals = []
    while len(goals) < 10:
        q = np.clip(robot.q_home + rng.normal(size=robot.nq) * 0.6, robot.q_min, robot.q_max)
        if psf.query(robot.positions(q, samples)).value[samples.movable].min() > 0:
            goal = robot.ee_position(q)
            reached, safe = _reach(robot, samples, psf, goal)
            if reached and safe:
                goals.append(goal)
    results = [_reach(robot, samples, psf, g, f) for g in goals]
    assert all(safe for _, safe in results)
    assert sum(r for r, _ in results) >= 9
