"""How far the simulated arm strays from the single-integrator path the filter certifies.

The filter certifies ``q(t + τ) = q + v τ`` over one control period; robosuite's
torque-limited arm lags behind velocity reversals. :func:`path_deviation` measures, at the
end of a step, the largest distance between surface points where the model put them and
where the arm went; the adapter reports it in ``info["tracking_deviation"]`` and grows the
obstacles by a margin that covers it.
"""

from __future__ import annotations

import numpy as np

from psf_gym.robot import RobotModel, SurfaceSamples


def movable_samples(robot: RobotModel, eps: float) -> SurfaceSamples:
    """The robot's surface samples at radius ``eps`` [m] on movable links only."""
    s = robot.sample_surface(eps)
    keep = s.movable
    return s._replace(link=s.link[keep], points=s.points[keep], movable=s.movable[keep])


def path_deviation(robot: RobotModel, samples: SurfaceSamples, q0: np.ndarray, v: np.ndarray,
                   dt: float, q1: np.ndarray) -> float:
    """Largest distance [m] between the samples at ``q1`` and at ``clip(q0 + v dt)``.

    Args:
        robot: The robot model.
        samples: Surface points to compare (N of them).
        q0: (n,) configuration at the start of the step [rad].
        v: (n,) commanded joint velocity [rad/s].
        dt: Control period [s].
        q1: (n,) configuration reached [rad].
    """
    ideal = np.clip(np.asarray(q0) + np.asarray(v) * dt, robot.q_min, robot.q_max)
    diff = robot.positions(ideal, samples) - robot.positions(q1, samples)
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", diff, diff))))
