"""robosuite's ``JOINT_VELOCITY`` arm controller, repaired, and the config that selects it.

robosuite 1.5.2's ``JointVelocityController`` cannot be constructed: its ``__init__`` assigns
``self.torque_compensation``, a read-only property of the base class (``AttributeError:
property 'torque_compensation' ... has no setter``), and its ``run_controller`` adds that
flag, not the compensation torques, to the command. :func:`install_joint_velocity_fix`
replaces the class that robosuite's controller factory instantiates by
:class:`JointVelocityControllerFixed`: the same PID law on the joint-velocity error
(robosuite's gains ``kp``, ``ki = 0.005 kp``, ``kd = 0.001 kp``, anti-windup, interpolation),
plus the bias torques ``qfrc_bias`` (gravity, Coriolis) as the upstream docstring intends.
The replacement is idempotent and only touches ``JOINT_VELOCITY``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from psf_gym.errors import InvalidParameterError
from psf_gym.integrations.robosuite._compat import import_robosuite

_FIXED: type | None = None


def _fixed_class() -> type:
    global _FIXED
    if _FIXED is not None:
        return _FIXED
    from robosuite.controllers.parts.generic.joint_vel import JointVelocityController

    class JointVelocityControllerFixed(JointVelocityController):
        """``JointVelocityController`` with working bias compensation (see module docs)."""

        def __init__(self, *args, **kwargs):
            self.use_torque_compensation = bool(kwargs.pop("use_torque_compensation", True))
            super().__init__(*args, **kwargs)

        @property
        def torque_compensation(self):
            return self.sim.data.qfrc_bias[self.qvel_index]

        @torque_compensation.setter
        def torque_compensation(self, value):
            # The upstream __init__ stores its flag here; it was popped into
            # use_torque_compensation before, so the assignment is dropped.
            pass

        def run_controller(self):
            if self.goal_vel is None:
                self.set_goal(np.zeros(self.joint_dim))
            self.update()
            if self.interpolator is not None and self.interpolator.order == 1:
                self.current_vel = self.interpolator.get_interpolated_goal()
            elif self.interpolator is None:
                self.current_vel = np.array(self.goal_vel)
            err = self.current_vel - self.joint_vel
            derr = err - self.last_err
            self.last_err = err
            self.derr_buf.push(derr)
            if not self.saturated:
                self.summed_err += err
            torques = self.kp * err + self.ki * self.summed_err + self.kd * self.derr_buf.average
            if self.use_torque_compensation:
                torques = torques + self.torque_compensation
            self.torques = self.clip_torques(torques)
            self.saturated = not np.array_equal(self.torques, torques)
            self.new_update = True  # what the base class's run_controller does
            return self.torques

    _FIXED = JointVelocityControllerFixed
    return _FIXED


def install_joint_velocity_fix() -> type:
    """Make robosuite's controller factory build :class:`JointVelocityControllerFixed`.

    Returns:
        The installed class. Calling again is a no-op.
    """
    import_robosuite()
    from robosuite.controllers.parts import generic

    cls = _fixed_class()
    generic.JointVelocityController = cls  # the factory looks the class up here
    return cls


def joint_velocity_config(
    v_max: ArrayLike, kp: float = 3.0, gripper: str | None = "GRIP"
) -> dict:
    """Composite controller config: ``JOINT_VELOCITY`` on the right arm, action ±1 ↦ ±v_max.

    Args:
        v_max: (n,) joint speed [rad/s] that a normalized action of ±1 commands.
        kp: robosuite's velocity gain, scaled by the actuator range (a scalar).
        gripper: Gripper controller type, or None for a robot without one.

    Returns:
        A dict for ``robosuite.make(..., controller_configs=...)``.

    Raises:
        InvalidParameterError: For non-positive speeds or gain.
    """
    v = np.asarray(v_max, dtype=np.float64).reshape(-1)
    if v.size == 0 or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise InvalidParameterError(f"v_max must be finite speeds > 0 [rad/s], got {v}")
    if not np.isfinite(kp) or kp <= 0:
        raise InvalidParameterError(f"kp must be a finite gain > 0, got {kp}")
    arm = {
        "type": "JOINT_VELOCITY",
        "input_max": 1,
        "input_min": -1,
        "output_max": v.tolist(),
        "output_min": (-v).tolist(),
        "kp": float(kp),
        "velocity_limits": [(-v).tolist(), v.tolist()],
        "interpolation": None,
        "ramp_ratio": 0.2,
    }
    if gripper is not None:
        arm["gripper"] = {"type": gripper}
    return {"type": "BASIC", "body_parts": {"right": arm}}
