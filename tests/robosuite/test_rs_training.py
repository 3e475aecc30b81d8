"""Gymnasium plumbing of the adapter: registration, env checker, pickling, SB3 training."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("robosuite")
from psf_gym.integrations.robosuite._compat import MAX_MUJOCO, mujoco_version

if mujoco_version() > MAX_MUJOCO:
    pytest.skip("robosuite 1.5.2 needs mujoco <= 3.9.0", allow_module_level=True)

from psf_gym.integrations.robosuite import ROBOSUITE_ENV_IDS, RobosuiteAdapter, register
from psf_gym.wrappers import PSFSafetyWrapper

pytestmark = pytest.mark.robosuite


def test_registered_ids_make_adapters():
    register()
    register()  # idempotent
    for env_id in ROBOSUITE_ENV_IDS:
        assert env_id in gym.registry
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(ROBOSUITE_ENV_IDS[1], horizon=5)
    assert isinstance(env.unwrapped, RobosuiteAdapter)
    assert env.unwrapped.env_name == "Stack"
    env.reset(seed=0)
    for _ in range(5):
        *_, truncated, info = env.step(np.zeros(7, np.float32))
    assert truncated and info["min_distance"] > 0
    env.close()


def test_gymnasium_env_checker_passes(lift):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(lift, skip_render_check=True)


def test_seeded_resets_are_reproducible(lift):
    a, _ = lift.reset(seed=11)
    b, _ = lift.reset(seed=11)
    c, _ = lift.reset(seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)  # the cube is placed at random


def test_pickle_round_trip_keeps_the_state(lift):
    lift.reset(seed=2)
    for _ in range(3):
        lift.step(np.full(7, 0.3, np.float32))
    clone = pickle.loads(pickle.dumps(lift))
    try:
        np.testing.assert_array_equal(clone.joint_positions(), lift.joint_positions())
        assert clone.min_distance() == pytest.approx(lift.min_distance(), abs=1e-12)
        assert clone.time == lift.time
    finally:
        clone.close()


def test_bad_inputs_raise_clear_errors(lift):
    from psf_gym.errors import InvalidInputError, InvalidParameterError, UnknownOptionError

    lift.reset(seed=0)
    with pytest.raises(InvalidInputError):
        lift.step(np.full(6, 0.1))
    with pytest.raises(InvalidInputError):
        lift.step(np.array([np.nan] * 7))
    with pytest.raises(InvalidParameterError, match="gripper"):
        lift.set_gripper(2.0)
    with pytest.raises(UnknownOptionError, match="Panda"):
        RobosuiteAdapter("Lift", robots="Sawyer")
    with pytest.raises(InvalidParameterError, match="controller_configs"):
        RobosuiteAdapter("Lift", controller_configs={})
    with pytest.raises(InvalidParameterError, match="tracking_margin"):
        RobosuiteAdapter("Lift", tracking_margin=-0.01)


def test_short_ppo_run_through_the_safety_wrapper():
    from stable_baselines3 import PPO

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = PSFSafetyWrapper(RobosuiteAdapter("Lift", horizon=64), resolution=0.04)
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0,
                    policy_kwargs={"net_arch": [16]}, device="cpu")
        model.learn(total_timesteps=192)
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, _, _, info = env.step(action)
        assert np.isfinite(reward) and info["min_distance"] > 0
        assert info["psf"]["qp_status"] not in ("invalid_state", "invalid_action_brake")
    env.close()
