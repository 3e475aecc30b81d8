"""``EndEffectorVelocityAction``: a task-space action for joint-velocity psf-gym envs.

A policy that commands the end-effector velocity needs not learn the arm's inverse
kinematics, which is most of what makes 7-DoF joint-velocity reaching slow to learn. The
wrapper maps a normalized action ``a ∈ [-1, 1]³`` to the end-effector velocity
``a·max_speed`` [m/s], then to a joint velocity by the damped pseudo-inverse of the
end-effector Jacobian plus a null-space pull toward the home posture, and hands the result
on as the normalized joint-velocity action of the env below.

Stack it *outside* :class:`~psf_gym.wrappers.PSFSafetyWrapper`
(``EndEffectorVelocityAction(PSFSafetyWrapper(env))``): the filter then sees, filters and
logs joint velocities exactly as for a joint-space policy, so every safety guarantee and
``info["psf"]`` field is unchanged.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from psf_gym.errors import InvalidInputError, InvalidParameterError


class EndEffectorVelocityAction(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Normalized end-effector velocity action (3,) → normalized joint-velocity action (n,).

    Args:
        env: A psf-gym env (or a wrapper of one) whose ``unwrapped`` has ``robot`` (with
            ``ee_position``/``ee_jacobian``, ``q_home``), ``joint_positions()`` and
            ``max_joint_velocity`` (n,) [rad/s], and whose action is the joint velocity
            divided by ``max_joint_velocity``.
        max_speed: End-effector speed [m/s] of a unit action component.
        damping: λ of the damped pseudo-inverse ``Jᵀ(JJᵀ + λ²I)⁻¹`` [m].
        posture_gain: Null-space gain [1/s] toward ``robot.q_home`` (keeps the redundant
            DOF away from the joint limits); 0 disables it.

    Raises:
        InvalidParameterError: For a non-positive ``max_speed`` or negative gains.
    """

    def __init__(self, env: gym.Env, max_speed: float = 0.6, damping: float = 1e-2,
                 posture_gain: float = 0.5) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, max_speed=max_speed, damping=damping, posture_gain=posture_gain)
        gym.ActionWrapper.__init__(self, env)
        if not np.isfinite(max_speed) or max_speed <= 0:
            raise InvalidParameterError(f"max_speed must be a finite value > 0 [m/s], got "
                                        f"{max_speed}")
        for name, value in (("damping", damping), ("posture_gain", posture_gain)):
            if not np.isfinite(value) or value < 0:
                raise InvalidParameterError(f"{name} must be finite and >= 0, got {value}")
        base = env.unwrapped
        for attr in ("robot", "joint_positions", "max_joint_velocity"):
            if not hasattr(base, attr):
                raise InvalidParameterError(
                    f"EndEffectorVelocityAction needs a psf-gym env exposing {attr!r}; "
                    f"{type(base).__name__} does not")
        self.max_speed, self.damping = float(max_speed), float(damping)
        self.posture_gain = float(posture_gain)
        self._scale = np.asarray(base.max_joint_velocity, dtype=np.float64).copy()
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)

    def joint_velocity(self, action) -> np.ndarray:
        """Joint velocity (n,) [rad/s] commanded by a normalized end-effector action (3,)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (3,):
            raise InvalidInputError(f"action must have shape (3,), got {np.shape(action)}")
        base = self.env.unwrapped
        robot = base.robot
        q = np.asarray(base.joint_positions(), dtype=np.float64)
        jac = robot.ee_jacobian(q)
        vel = np.clip(a, -1.0, 1.0) * self.max_speed
        jjt = jac @ jac.T + self.damping**2 * np.eye(3)
        v = jac.T @ np.linalg.solve(jjt, vel)
        if self.posture_gain > 0.0:
            null = np.eye(q.shape[0]) - jac.T @ np.linalg.solve(jjt, jac)
            v += null @ (self.posture_gain * (np.asarray(robot.q_home) - q))
        return v

    def action(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(a)):
            # a diverged policy: pass the NaN on so PSFSafetyWrapper applies its
            # ``on_invalid_action`` policy (raise, or brake and say so in info)
            return np.full(self._scale.shape, np.nan, dtype=np.float32)
        joint = self.joint_velocity(a) / self._scale
        peak = float(np.max(np.abs(joint)))
        if peak > 1.0:  # keep the direction (and so the end-effector path) when saturating
            joint /= peak
        return joint.astype(np.float32)
