"""Scripted nominal controllers: a goal reacher and adversaries that try hard to collide.

They stand in for a learned policy in evaluations and in the safety-violation suite. Each
controller is reset with the environment (``env.unwrapped``) and a ``numpy.random.Generator``,
then maps ``(obs, env)`` to a normalized action in ``[-1, 1]^n`` (joint velocity divided by
``env.max_joint_velocity``). They read the true scene (goal, obstacle shapes) from the
environment: an adversary is allowed to know everything.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from psf_gym.errors import UnknownOptionError

ADVERSARIES = ("random", "ee_into_obstacle", "link_to_obstacle", "sweep", "still")


def damped_pinv_step(jac: np.ndarray, err: np.ndarray, damping: float = 1e-2) -> np.ndarray:
    """Joint velocity ``Jᵀ(JJᵀ + λ²I)⁻¹ err`` [rad/s] for a task-space error ``err`` [m/s]."""
    jjt = jac @ jac.T
    return jac.T @ np.linalg.solve(jjt + damping**2 * np.eye(jjt.shape[0]), err)


def _to_action(v: np.ndarray, env: Any) -> np.ndarray:
    """Normalize a joint velocity [rad/s] to the action box, keeping its direction."""
    a = np.asarray(v, dtype=np.float64) / np.asarray(env.max_joint_velocity, dtype=np.float64)
    peak = float(np.max(np.abs(a))) if a.size else 0.0
    if peak > 1.0:
        a = a / peak
    return a.astype(np.float32)


def _shape_center(shape: Any) -> np.ndarray:
    """A point inside an obstacle shape (its centre, or the centroid of its AABB)."""
    for attr in ("center",):
        if hasattr(shape, attr):
            return np.asarray(getattr(shape, attr), dtype=np.float64)
    if hasattr(shape, "p0") and hasattr(shape, "p1"):
        return 0.5 * (np.asarray(shape.p0) + np.asarray(shape.p1))
    lo, hi = shape.aabb()
    return 0.5 * (np.asarray(lo) + np.asarray(hi))


class Controller(ABC):
    """A nominal controller: ``reset`` once per episode, then call it every step."""

    name: str = "controller"

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        """Prepare for a new episode of ``env`` (an unwrapped psf-gym env)."""
        self.rng = rng

    @abstractmethod
    def __call__(self, obs: Any, env: Any) -> np.ndarray:
        """Return the normalized action (n,) float32 in [-1, 1]."""


class GoalController(Controller):
    """Damped pseudo-inverse of the end-effector Jacobian toward ``env.goal``.

    Args:
        gain: Proportional gain [1/s] on the end-effector position error.
        max_speed: Cap on the commanded end-effector speed [m/s].
        posture_gain: Null-space pull toward the robot's home posture [1/s].
    """

    name = "goal"

    def __init__(self, gain: float = 4.0, max_speed: float = 0.6, posture_gain: float = 0.5):
        self.gain, self.max_speed, self.posture_gain = gain, max_speed, posture_gain
        self.use_witness = True

    def __call__(self, obs: Any, env: Any) -> np.ndarray:
        robot = env.robot
        q = env.joint_positions()
        err = np.asarray(env.goal, dtype=np.float64) - robot.ee_position(q)
        vel = self.gain * err
        speed = np.linalg.norm(vel)
        if speed > self.max_speed:
            vel *= self.max_speed / speed
        jac = robot.ee_jacobian(q)
        v = damped_pinv_step(jac, vel)
        # Null-space posture term keeps the redundant DOF away from the joint limits.
        null = np.eye(robot.nq) - np.linalg.pinv(jac) @ jac
        q_ref = getattr(env, "goal_configuration", None) if self.use_witness else None
        q_ref = robot.q_home if q_ref is None else q_ref
        v += null @ (self.posture_gain * (np.asarray(q_ref) - q))
        return _to_action(v, env)


class AdversarialController(Controller):
    """Nominal commands that try to drive the arm into obstacles.

    Kinds:
        ``random``: random saturated actions held for random durations (5–50 steps).
        ``ee_into_obstacle``: pseudo-inverse pulling the end effector to a point inside,
        then behind, a randomly chosen obstacle, at full speed.
        ``link_to_obstacle``: a random movable surface sample is pulled toward the centre
        of its nearest obstacle through that sample's own Jacobian.
        ``sweep``: one joint at full speed, reversing direction at its limits.
        ``still``: hold the start posture (for moving obstacles that come at the arm).
    """

    def __init__(self, kind: str = "ee_into_obstacle", speed: float = 1.5):
        if kind not in ADVERSARIES:
            raise UnknownOptionError("adversary kind", kind, ADVERSARIES)
        self.kind, self.speed = kind, speed
        self.name = f"adversarial:{kind}"

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        robot = env.robot
        self.q0 = np.array(env.joint_positions(), dtype=np.float64)
        self.hold = 0
        self.action = np.zeros(robot.nq, dtype=np.float32)
        self.joint = int(rng.integers(robot.nq - 1))  # not the last wrist joint: it barely moves
        self.direction = float(rng.choice([-1.0, 1.0]))
        shapes = list(env.obstacle_shapes())
        self.target_index = int(rng.integers(len(shapes))) if shapes else -1
        self.sample_index = None
        if self.kind == "sweep" and shapes:
            self.joint, self.direction = self._most_dangerous_sweep(robot, shapes)
        if self.kind == "ee_into_obstacle" and shapes:
            # Prefer an obstacle the end effector can actually reach.
            ee = robot.ee_position(self.q0)
            centres = np.array([_shape_center(s) for s in shapes])
            reach = np.linalg.norm(centres - np.array([0.0, 0.0, 0.333]), axis=1) < 0.95
            near = np.argsort(np.linalg.norm(centres - ee, axis=1))
            cand = [i for i in near if reach[i]] or list(near)
            self.target_index = int(cand[int(rng.integers(min(3, len(cand))))])

    def _most_dangerous_sweep(self, robot: Any, shapes: list) -> tuple[int, float]:
        """The joint and direction whose sweep brings the surface closest to an obstacle."""
        samples = robot.sample_surface(0.05)
        moving = samples.movable
        best = (np.inf, self.joint, self.direction)
        for j in range(robot.nq - 1):
            angles = np.linspace(robot.q_min[j], robot.q_max[j], 25)
            for theta in angles:
                q = self.q0.copy()
                q[j] = theta
                pts = robot.positions(q, samples)[moving]
                d = min(float(np.min(s.signed_distance(pts))) for s in shapes)
                if d < best[0]:
                    best = (d, j, 1.0 if theta >= self.q0[j] else -1.0)
        return best[1], best[2]

    def __call__(self, obs: Any, env: Any) -> np.ndarray:
        robot = env.robot
        q = env.joint_positions()
        n = robot.nq
        if self.kind == "still":
            return _to_action(2.0 * (self.q0 - q), env)
        if self.kind == "random":
            if self.hold <= 0:
                self.action = self.rng.choice([-1.0, 1.0], size=n).astype(np.float32)
                self.hold = int(self.rng.integers(5, 50))
            self.hold -= 1
            return self.action.copy()
        if self.kind == "sweep":
            margin = 0.05
            if q[self.joint] >= robot.q_max[self.joint] - margin:
                self.direction = -1.0
            elif q[self.joint] <= robot.q_min[self.joint] + margin:
                self.direction = 1.0
            a = np.zeros(n, dtype=np.float32)
            a[self.joint] = self.direction
            return a
        shapes = list(env.obstacle_shapes())
        if not shapes:
            return np.zeros(n, dtype=np.float32)
        if self.kind == "ee_into_obstacle":
            target = _shape_center(shapes[self.target_index % len(shapes)])
            ee = robot.ee_position(q)
            # Aim past the centre so the pull does not stop at it.
            err = target - ee
            err = err / max(np.linalg.norm(err), 1e-9) * self.speed
            return _to_action(damped_pinv_step(robot.ee_jacobian(q), err), env)
        # link_to_obstacle
        samples = env.surface_samples() if hasattr(env, "surface_samples") else None
        if samples is None:
            samples = robot.sample_surface(0.1)
        pos, jac = robot.kinematics(q, samples)
        movable = np.flatnonzero(samples.movable)
        if self.sample_index is None:
            self.sample_index = int(movable[self.rng.integers(len(movable))])
        y = pos[self.sample_index]
        centres = np.array([_shape_center(s) for s in shapes])
        target = centres[np.argmin(np.linalg.norm(centres - y, axis=1))]
        err = target - y
        err = err / max(np.linalg.norm(err), 1e-9) * self.speed
        return _to_action(damped_pinv_step(jac[self.sample_index], err), env)


def make_controller(name: str, **kwargs: Any) -> Controller:
    """Build a controller by name: ``goal`` or ``adversarial[:kind]``.

    Raises:
        UnknownOptionError: For an unknown name or adversary kind.
    """
    if name == "goal":
        return GoalController(**kwargs)
    if name == "adversarial":
        return AdversarialController(**kwargs)
    if name.startswith("adversarial:"):
        return AdversarialController(kind=name.split(":", 1)[1], **kwargs)
    valid = ("goal", "adversarial", *(f"adversarial:{k}" for k in ADVERSARIES))
    raise UnknownOptionError("controller", name, valid)
