"""``GoalObservation``: the goal-conditioned dict observation that hindsight relabeling needs.

stable-baselines3's ``HerReplayBuffer`` (hindsight experience replay, Andrychowicz et al.
2017) relabels stored transitions with goals the arm actually reached later in the episode,
so every episode teaches reaching, not only the few that hit their own goal. It needs the
observation split as ``{"observation", "achieved_goal", "desired_goal"}`` and a vectorized
``compute_reward(achieved_goal, desired_goal, info)`` that reproduces the env's reward.

The flat observation of the reaching envs (:mod:`psf_gym.envs.observation`) is split as:

* ``observation`` (65,): joint positions and velocities, the TCP position and the 8 × 6
  obstacle features (entries ``[0:17]`` and ``[23:71]``);
* ``achieved_goal`` (3,): the TCP position [m] (entries ``[14:17]``);
* ``desired_goal`` (3,): the goal [m] (entries ``[17:20]``); ``goal − ee`` (``[20:23]``)
  is dropped, the policy network sees both goals.

The reward is the task's goal term ``−‖a_g − d_g‖ + bonus·[‖a_g − d_g‖ < threshold]``
(:class:`~psf_gym.envs.task.ReachTask`) plus whatever the rest of the chain adds that does
not depend on the goal (the action penalty, a collision penalty, the filter's intervention
penalty). The wrapper records that goal-free part in ``info["reward_goal_free"]`` and
``compute_reward`` adds it back when it is given the step's ``info``; a replay buffer that
does not keep infos (SB3's default ``copy_info_dict=False``) gets the goal term alone, which
is exact when those penalties are zero — the setting ``psf-gym train --her`` uses.

Stack it outermost, after the action wrappers: ``GoalObservation(EndEffectorVelocityAction(
PSFSafetyWrapper(env)))``; actions and ``info["psf"]`` pass through unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from psf_gym.errors import InvalidInputError

GOAL_FREE_KEY = "reward_goal_free"
_KEEP = np.r_[0:17, 23:71]
_ACHIEVED, _DESIRED = slice(14, 17), slice(17, 20)


class GoalObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Flat reaching observation (71,) → goal-conditioned ``Dict`` observation.

    Args:
        env: A psf-gym reaching env (or a wrapper of one) with the 71-entry observation of
            :mod:`psf_gym.envs.observation` and a ``task`` (:class:`~psf_gym.envs.task.ReachTask`)
            on its ``unwrapped`` env.

    Raises:
        InvalidInputError: The env's observation is not that layout or it has no task.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (71,):
            raise InvalidInputError(
                f"GoalObservation needs the psf-gym reaching observation Box of shape (71,), "
                f"got {space}")
        task = getattr(env.unwrapped, "task", None)
        if task is None or not hasattr(task, "success_threshold"):
            raise InvalidInputError("GoalObservation needs a psf-gym reaching env (its "
                                    "unwrapped env has no ReachTask `task`)")
        self._task = task
        low, high = space.low, space.high

        def box(idx):
            return gym.spaces.Box(low[idx], high[idx], dtype=np.float32)

        self.observation_space = gym.spaces.Dict({
            "observation": box(_KEEP), "achieved_goal": box(_ACHIEVED),
            "desired_goal": box(_DESIRED)})

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        """Split the flat observation (71,) into the three goal-conditioned parts."""
        return {"observation": observation[_KEEP], "achieved_goal": observation[_ACHIEVED].copy(),
                "desired_goal": observation[_DESIRED].copy()}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        base = self.env.unwrapped
        goal_term = float(self.goal_reward(base.ee_position(), base.goal))
        info[GOAL_FREE_KEY] = float(reward) - goal_term
        return self.observation(obs), reward, terminated, truncated, info

    def goal_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """The task's goal term for TCP positions ``achieved_goal`` and goals ``desired_goal``.

        Args:
            achieved_goal, desired_goal: (..., 3) positions [m], broadcast together.

        Returns:
            (...) ``−‖a − d‖ + bonus·[‖a − d‖ < threshold]``, float64.
        """
        diff = np.asarray(achieved_goal, np.float64) - np.asarray(desired_goal, np.float64)
        dist = np.sqrt(np.einsum("...i,...i->...", diff, diff))
        return -dist + self._task.success_bonus * (dist < self._task.success_threshold)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray,
                       info: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None) -> np.ndarray:
        """Reward of reaching ``achieved_goal`` when ``desired_goal`` was asked (vectorized).

        Args:
            achieved_goal, desired_goal: (..., 3) positions [m].
            info: The step's info dict, an array/list of them (one per row), or None. Their
                ``reward_goal_free`` entries are added; missing entries count as 0.

        Returns:
            (...) float64 rewards; equal to the env's step reward when given that step's info.
        """
        reward = self.goal_reward(achieved_goal, desired_goal)
        if info is None:
            return reward
        if isinstance(info, Mapping):
            return reward + float(info.get(GOAL_FREE_KEY, 0.0))
        extra = np.fromiter((float(i.get(GOAL_FREE_KEY, 0.0)) if i else 0.0 for i in info),
                            dtype=np.float64, count=len(info))
        return reward + extra.reshape(np.shape(reward))
