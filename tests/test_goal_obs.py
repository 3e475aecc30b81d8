"""GoalObservation: the goal-conditioned observation and reward that hindsight relabeling uses."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import psf_gym.envs  # noqa: F401
from psf_gym.agents.make_env import make_env
from psf_gym.envs import ENV_IDS
from psf_gym.envs.task import ReachTask
from psf_gym.errors import InvalidInputError, UnknownOptionError
from psf_gym.wrappers import GoalObservation
from psf_gym.wrappers.goal_obs import GOAL_FREE_KEY

CLUTTER = ENV_IDS[0]


def _chain(goal: bool, **env_kwargs):
    return make_env(CLUTTER, filter="on", action_space="ee", goal_observation=goal,
                    monitor=False, wrapper_kwargs={"resolution": 0.04},
                    env_kwargs={"control_dt": 0.02, "success_bonus": 10.0, **env_kwargs})


@pytest.mark.parametrize("action_penalty", [0.01, 0.0])
def test_compute_reward_reproduces_the_step_reward(action_penalty):
    env, flat = _chain(True, action_penalty=action_penalty), _chain(False,
                                                                   action_penalty=action_penalty)
    obs, _ = env.reset(seed=5)
    ref, _ = flat.reset(seed=5)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    rewards, infos, achieved, desired = [], [], [], []
    for _ in range(40):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        ref, r_ref, *_ = flat.step(a)
        # Same chain, same seed: the split observation is the flat one, reordered.
        np.testing.assert_array_equal(obs["achieved_goal"], ref[14:17])
        np.testing.assert_array_equal(obs["desired_goal"], ref[17:20])
        np.testing.assert_array_equal(obs["observation"], np.r_[ref[:17], ref[23:]])
        assert r == r_ref
        assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == (
            pytest.approx(r, abs=1e-6))
        rewards.append(r)
        infos.append(info)
        achieved.append(obs["achieved_goal"])
        desired.append(obs["desired_goal"])
        if term or trunc:
            break
    batch = env.compute_reward(np.array(achieved), np.array(desired), np.array(infos))
    np.testing.assert_allclose(batch, rewards, atol=1e-6)
    # Without infos (SB3's default replay buffer) only the goal-free terms are missing.
    bare = env.compute_reward(np.array(achieved), np.array(desired), [{}] * len(infos))
    free = np.array([i[GOAL_FREE_KEY] for i in infos])
    np.testing.assert_allclose(bare + free, rewards, atol=1e-6)
    if action_penalty == 0.0:  # the setting of `train --her`: exact without infos
        np.testing.assert_allclose(bare, rewards, atol=1e-6)
    else:
        assert np.all(free <= 0.0) and np.any(free < 0.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (5, 3), elements=st.floats(-1.0, 1.0)),
       arrays(np.float64, (5, 3), elements=st.floats(-1.0, 1.0)),
       st.floats(0.01, 0.2), st.floats(0.0, 20.0))
def test_goal_reward_matches_the_task_term_by_term(a, d, threshold, bonus):
    task = ReachTask(success_threshold=threshold, success_bonus=bonus, action_penalty=0.0)
    wrapper = GoalObservation.__new__(GoalObservation)
    wrapper._task = task
    got = wrapper.goal_reward(a, d)
    want = [task._get_rew(ai, di, np.zeros(7), False)[0] for ai, di in zip(a, d, strict=True)]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert wrapper.compute_reward(a[0], d[0], None) == pytest.approx(want[0], abs=1e-12)


def test_rejects_envs_without_the_reaching_layout():
    with pytest.raises(InvalidInputError, match=r"\(71,\)"):
        GoalObservation(gym.make("Pendulum-v1"))
    with pytest.raises(UnknownOptionError, match="goal_observation"):
        make_env("Pendulum-v1", filter="none", goal_observation=True)
