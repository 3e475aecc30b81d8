"""Advancing the FR3 by one control step, kinematically or through MuJoCo physics.

Both steppers return the smallest exact robot–obstacle distance over the step's substeps.

* :class:`KinematicStepper` — ``q(t0 + s) = clip(q0 + v s)`` at ``s = k dt / n``, k = 1..n: the
  paper's single-integrator model, exact at every substep (no dynamics integration, only
  ``mj_kinematics``). Each substep has its own ``MjData`` (the last one is the env's), so one
  branch and bound (:meth:`.DistanceQuery.min_distance_multi`) covers all substeps.
* :class:`DynamicStepper` — ``mj_step`` at the model's 2 ms timestep with gravity compensation
  and the per-joint servos of :mod:`.scene` (position on an integrated reference + velocity on
  the command); obstacles are driven kinematically by overwriting their state each substep.
"""

from __future__ import annotations

import mujoco
import numpy as np

from psf_gym.envs.distance import DistanceQuery
from psf_gym.envs.obstacle_sim import MotionTable
from psf_gym.envs.scene import RobotLimits, SceneIndex

_QS = slice(0, 7)  # FR3 joints come first in the scene: qpos and qvel share one slice


class KinematicStepper:
    """Exact integration of a constant joint velocity over ``control_dt`` [s]."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, index: SceneIndex,
                 limits: RobotLimits, dist: DistanceQuery, control_dt: float, n_substeps: int):
        self.model, self.data, self.index, self.limits, self.dist = model, data, index, limits, dist
        self.control_dt = control_dt
        self.fractions = (np.arange(1, n_substeps + 1) * (control_dt / n_substeps))[:, None]
        self.datas = [mujoco.MjData(model) for _ in range(n_substeps - 1)] + [data]
        self.xpos = np.zeros((n_substeps, model.ngeom, 3))
        self.xmat = np.zeros((n_substeps, model.ngeom, 9))

    def reset(self, q: np.ndarray) -> None:
        """Nothing to reset (stateless between steps)."""

    def advance(self, v: np.ndarray, motion: MotionTable) -> float:
        """Move by ``v`` (7,) [rad/s] for one control step; return the min distance [m]."""
        m, d, lim = self.model, self.data, self.limits
        q0, t0 = d.qpos[_QS].copy(), d.time
        path = q0 + v * self.fractions  # (n_substeps, 7)
        np.minimum(np.maximum(path, lim.q_min, out=path), lim.q_max, out=path)
        moving = motion.offset.size > 0
        if moving:
            mpos, mrate = motion.evaluate(t0 + self.fractions[:, 0])
        kin, xpos, xmat = mujoco.mj_kinematics, self.xpos, self.xmat
        for k, dk in enumerate(self.datas):
            dk.qpos[_QS] = path[k]
            if moving:
                motion.apply(dk, self.index, mpos[k], mrate[k])
            kin(m, dk)
            xpos[k] = dk.geom_xpos
            xmat[k] = dk.geom_xmat
        # Velocity actually realised (differs from v only where a joint limit clamps q).
        d.qvel[_QS] = (path[-1] - q0) / self.control_dt
        d.time = t0 + self.control_dt
        return self.dist.min_distance_multi(self.datas, xpos, xmat)


class DynamicStepper:
    """MuJoCo physics with servo tracking of the commanded joint velocity."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, index: SceneIndex,
                 limits: RobotLimits, dist: DistanceQuery, control_dt: float, n_substeps: int):
        self.model, self.data, self.index, self.limits, self.dist = model, data, index, limits, dist
        self.n_substeps = n_substeps
        self.q_ref = limits.q_home.copy()

    def reset(self, q: np.ndarray) -> None:
        """Restart the servo reference at ``q`` (7,) [rad]."""
        self.q_ref = np.asarray(q, dtype=np.float64).copy()

    def advance(self, v: np.ndarray, motion: MotionTable) -> float:
        """Track ``v`` (7,) [rad/s] for one control step; return the min distance [m]."""
        m, d, lim = self.model, self.data, self.limits
        h = m.opt.timestep
        moving = motion.offset.size > 0
        if moving:
            mpos, mrate = motion.evaluate(d.time + h * np.arange(self.n_substeps + 1))
        best = None
        for k in range(self.n_substeps):
            q = d.qpos[_QS]
            # The reference integrates the command; bounding its lead on q avoids wind-up
            # when an obstacle or a joint limit blocks the arm.
            self.q_ref = np.clip(np.clip(self.q_ref + v * h, q - 0.1, q + 0.1),
                                 lim.q_min, lim.q_max)
            d.ctrl[0:14:2], d.ctrl[1:14:2] = self.q_ref, v
            if moving:
                motion.apply(d, self.index, mpos[k], mrate[k])
            mujoco.mj_step(m, d)
            if moving:
                motion.apply(d, self.index, mpos[k + 1], mrate[k + 1])
            mujoco.mj_kinematics(m, d)
            best = self.dist.min_distance(d, best)
        return best
