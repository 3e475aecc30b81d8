"""EndEffectorVelocityAction: task-space actions on top of the safety filter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import psf_gym.envs  # noqa: F401
from psf_gym.agents.make_env import make_env
from psf_gym.envs import ENV_IDS
from psf_gym.errors import InvalidInputError, InvalidParameterError, UnknownOptionError
from psf_gym.wrappers import EndEffectorVelocityAction, PSFSafetyWrapper

CLUTTER = ENV_IDS[0]


@pytest.fixture(scope="module")
def env():
    e = EndEffectorVelocityAction(PSFSafetyWrapper(gym.make(CLUTTER), resolution=0.04))
    e.reset(seed=0)
    yield e
    e.close()


def test_unsaturated_action_moves_the_end_effector_at_the_commanded_velocity():
    base = gym.make(CLUTTER)
    e = EndEffectorVelocityAction(base, max_speed=0.2, posture_gain=0.0, damping=1e-4)
    e.reset(seed=1)
    robot, q = base.unwrapped.robot, base.unwrapped.joint_positions()
    for a in ([0.3, 0.0, 0.0], [0.0, -0.5, 0.2], [0.1, 0.1, 0.1]):
        v = e.joint_velocity(np.array(a))
        assert robot.ee_jacobian(q) @ v == pytest.approx(np.array(a) * 0.2, abs=1e-5)


def test_posture_term_lies_in_the_null_space():
    base = gym.make(CLUTTER)
    e0 = EndEffectorVelocityAction(base, posture_gain=0.0, damping=1e-4)
    e1 = EndEffectorVelocityAction(base, posture_gain=2.0, damping=1e-4)
    base.reset(seed=2)
    robot = base.unwrapped.robot
    base.unwrapped.set_joint_positions(robot.q_home + 0.3)  # away from the posture target
    q = base.unwrapped.joint_positions()
    a = np.array([0.2, -0.1, 0.3])
    dv = e1.joint_velocity(a) - e0.joint_velocity(a)
    assert np.linalg.norm(dv) > 1e-3
    assert np.linalg.norm(robot.ee_jacobian(q) @ dv) < 1e-5 * np.linalg.norm(dv) + 1e-9


def test_steps_through_the_filter_with_joint_velocity_info(env):
    assert env.action_space.shape == (3,)
    for _ in range(5):
        a = env.action_space.sample()
        a_copy = a.copy()
        _, _, _, _, info = env.step(a)
        np.testing.assert_array_equal(a, a_copy)
        psf = info["psf"]
        assert psf["action_nominal"].shape == (7,) and psf["action_safe"].shape == (7,)
        assert np.all(np.abs(psf["action_nominal"]) <= 1.0 + 1e-6)
        assert info["min_distance"] > 0.0


def test_nan_action_reaches_the_filters_invalid_action_policy(env):
    with pytest.raises(InvalidInputError, match="NaN"):
        env.step(np.array([np.nan, 0.0, 0.0], dtype=np.float32))
    braking = EndEffectorVelocityAction(
        PSFSafetyWrapper(gym.make(CLUTTER), resolution=0.04, on_invalid_action="brake"))
    braking.reset(seed=0)
    _, _, _, _, info = braking.step(np.array([np.inf, 0.0, 0.0], dtype=np.float32))
    assert info["psf"]["qp_status"] == "invalid_action_brake"
    assert np.all(info["psf"]["action_safe"] == 0.0)


def test_bad_parameters_and_envs():
    with pytest.raises(InvalidParameterError, match="max_speed"):
        EndEffectorVelocityAction(gym.make(CLUTTER), max_speed=0.0)
    with pytest.raises(InvalidParameterError, match="robot"):
        EndEffectorVelocityAction(gym.make("Pendulum-v1"))
    with pytest.raises(UnknownOptionError, match="joint"):
        make_env(CLUTTER, action_space="cartesian")
    env = make_env(CLUTTER, action_space="ee", wrapper_kwargs={"resolution": 0.04})
    assert env.action_space.shape == (3,)
    with pytest.raises(InvalidInputError, match=r"\(3,\)"):
        EndEffectorVelocityAction(gym.make(CLUTTER)).joint_velocity(np.zeros(7))
