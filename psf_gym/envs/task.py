"""The reaching task: goal sampling, a reachability witness by IK, and the reward.

Goals are drawn in a cylindrical shell in front of and beside the FR3 (radius 0.3–0.75 m from
the base axis, azimuth within ±0.8π, height 0.2–0.9 m so that it is >= 0.2 m above the table,
at most 0.8 m from the shoulder). A goal
is only accepted if damped-least-squares IK on the MuJoCo model reaches it within 5 mm inside
the joint limits (seeds: ``q_home`` then random configurations); the resulting configuration
``q_goal`` is the witness the scene generator keeps clear of every static obstacle.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np

from psf_gym.envs.scene import RobotLimits, SceneIndex

SHOULDER = np.array([0.0, 0.0, 0.333])  # [m] joint-2 axis height of the FR3


class RewardTerms(NamedTuple):
    """Reward components; the reward is their sum."""

    reward_distance: float  # -||ee - goal|| [m]
    reward_success: float  # success_bonus when ||ee - goal|| < success_threshold
    reward_action: float  # -action_penalty * ||a||^2 (normalized action)
    reward_collision: float  # -collision_penalty when the step had a collision


class ReachTask:
    """Goal sampling and the dense reaching reward.

    Args:
        success_threshold: Goal tolerance [m].
        success_bonus: Reward added on success.
        action_penalty: Weight of ``||a||^2`` (``a`` the normalized action in [-1, 1]^7).
        collision_penalty: Reward subtracted on a step with a collision (0 by default: the
            collision signal is ``info["cost"]``, kept apart from the reward as in safe RL).
    """

    def __init__(self, success_threshold: float = 0.05, success_bonus: float = 1.0,
                 action_penalty: float = 0.01, collision_penalty: float = 0.0):
        self.success_threshold = float(success_threshold)
        self.success_bonus = float(success_bonus)
        self.action_penalty = float(action_penalty)
        self.collision_penalty = float(collision_penalty)

    @staticmethod
    def sample_goal(rng: np.random.Generator) -> np.ndarray:
        """A candidate goal position (3,) [m] in the task's shell (before the IK check)."""
        while True:
            r = np.sqrt(rng.uniform(0.3**2, 0.75**2))
            phi = rng.uniform(-0.8 * np.pi, 0.8 * np.pi)
            goal = np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(0.2, 0.9)])
            if np.linalg.norm(goal - SHOULDER) <= 0.8:
                return goal

    def is_success(self, ee: np.ndarray, goal: np.ndarray) -> bool:
        """Whether the end effector (3,) is within the threshold of the goal (3,)."""
        diff = ee - goal
        return bool(float(diff @ diff) < self.success_threshold**2)

    def _get_rew(self, ee: np.ndarray, goal: np.ndarray, action: np.ndarray,
                 collision: bool) -> tuple[float, RewardTerms]:
        """Reward and its terms for end effector ``ee`` (3,), goal (3,), action (7,)."""
        diff = ee - goal
        dist = math.sqrt(float(diff @ diff))
        terms = RewardTerms(
            reward_distance=-dist,
            reward_success=self.success_bonus if dist < self.success_threshold else 0.0,
            reward_action=-self.action_penalty * float(np.dot(action, action)),
            reward_collision=-self.collision_penalty if collision else 0.0,
        )
        return float(sum(terms)), terms


def solve_ik(model: mujoco.MjModel, data: mujoco.MjData, index: SceneIndex, target: np.ndarray,
             q0: np.ndarray, limits: RobotLimits, *, iterations: int = 150, tol: float = 5e-3,
             damping: float = 0.05) -> tuple[np.ndarray, float]:
    """Position IK of the ee site by damped least squares, clamped to the joint limits.

    ``dq = J^T (J J^T + damping^2 I)^{-1} e`` with the step capped at 0.2 rad.

    Args:
        model, data: Scene model and a scratch data (its FR3 qpos is overwritten).
        index: Scene ids.
        target: (3,) position [m].
        q0: (7,) initial configuration [rad].
        limits: Joint limits.

    Returns:
        ``(q (7,), error [m])`` of the last iterate.
    """
    q = np.clip(np.asarray(q0, dtype=np.float64), limits.q_min, limits.q_max)
    jacp = np.zeros((3, model.nv))
    for _ in range(iterations):
        data.qpos[index.qpos] = q
        mujoco.mj_kinematics(model, data)
        e = target - data.site_xpos[index.ee_site]
        if float(np.linalg.norm(e)) < tol:
            break
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, None, index.ee_site)
        jac = jacp[:, index.dof]
        dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(3), e)
        step = np.max(np.abs(dq))
        if step > 0.2:
            dq *= 0.2 / step
        q = np.clip(q + dq, limits.q_min, limits.q_max)
    data.qpos[index.qpos] = q
    mujoco.mj_kinematics(model, data)
    return q, float(np.linalg.norm(target - data.site_xpos[index.ee_site]))
