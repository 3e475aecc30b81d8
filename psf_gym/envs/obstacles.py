"""Obstacle descriptions, smooth bounded-speed motions and their samplers.

Three kinds of obstacle live in the scene slots of :mod:`.scene`:

* :class:`StaticObstacle` — a box (half extents, yaw rotation) or a sphere, fixed to the world;
* :class:`MovingSphere` — a sphere whose centre follows a :class:`SmoothPath`;
* :class:`ArmMotion` — the obstacle arm (the 3-link ``scene.ARM_MJCF`` carrying a ball, or the
  UR5e of :mod:`.ur5e_motion`) whose joint angles follow a :class:`SmoothPath`.

A :class:`SmoothPath` is ``x(t) = offset + sum_k A_k * sin(omega_k t + phi_k)`` (per component
phases), so ``|dx/dt| <= sum_k omega_k ||A_k||`` for all ``t``: the samplers scale the amplitudes
so that this bound is at most the requested speed. For the arm every point lies within
``ARM_REACH`` of each joint axis, so its surface speed is at most
``sum_j reach_j * sum_k omega_k |A_kj|``, which the sampler keeps below the same speed bound.
Aimed obstacles follow a :func:`strike_path`: a smooth back-and-forth along a line (for the arm,
a joint-space direction) whose near extreme, reached at ``strike_time``, puts a target point on
the FR3's surface inside the obstacle, then keeps oscillating through that region.
All randomness comes from the ``numpy.random.Generator`` passed in (the env's ``np_random``).
:mod:`.obstacle_sim` puts them into the MuJoCo scene.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from psf_gym.envs import scene

# Largest distance of any arm point from the yaw, pitch and elbow axes [m].
ARM_REACH = np.array([
    sum(scene.ARM_LINKS) + scene.ARM_BALL_RADIUS,
    sum(scene.ARM_LINKS) + scene.ARM_BALL_RADIUS,
    scene.ARM_LINKS[1] + scene.ARM_BALL_RADIUS,
])


class SmoothPath(NamedTuple):
    """``offset (d,) + sum_k amplitudes[k] * sin(omegas[k] * t + phases[k])``."""

    offset: np.ndarray  # (d,)
    amplitudes: np.ndarray  # (K, d)
    omegas: np.ndarray  # (K,) [rad/s]
    phases: np.ndarray  # (K, d) [rad]

    def at(self, t) -> np.ndarray:
        """Value at time(s) ``t`` [s]: (d,) for a scalar, (T, d) for an array."""
        tt = np.asarray(t, dtype=np.float64)
        arg = self.omegas[:, None] * tt.reshape(-1)[None, :]  # (K, T)
        s = np.sin(arg[:, :, None] + self.phases[:, None, :])  # (K, T, d)
        out = self.offset + np.einsum("kd,ktd->td", self.amplitudes, s)
        return out[0] if tt.ndim == 0 else out

    def rate(self, t) -> np.ndarray:
        """Time derivative at ``t`` [unit/s], same shapes as :meth:`at`."""
        tt = np.asarray(t, dtype=np.float64)
        arg = self.omegas[:, None] * tt.reshape(-1)[None, :]
        c = np.cos(arg[:, :, None] + self.phases[:, None, :])
        out = np.einsum("kd,ktd->td", self.amplitudes * self.omegas[:, None], c)
        return out[0] if tt.ndim == 0 else out

    def speed_bound(self) -> float:
        """``sum_k omega_k ||A_k||``: bounds ``||rate(t)||`` for every ``t``."""
        return float(np.sum(self.omegas * np.linalg.norm(self.amplitudes, axis=1)))


class StaticObstacle(NamedTuple):
    """A fixed box or sphere in the world frame."""

    kind: str  # "box" | "sphere"
    center: np.ndarray  # (3,) [m]
    size: np.ndarray  # (3,) half extents for a box, (1,) radius for a sphere [m]
    rotation: np.ndarray  # (3, 3)


class MovingSphere(NamedTuple):
    """A sphere of ``radius`` [m] whose centre follows ``path`` (d = 3)."""

    radius: float
    path: SmoothPath
    strike_time: float | None = None  # [s] when the centre reaches its target point, if aimed


class ArmMotion(NamedTuple):
    """The obstacle arm: mount position (3,) [m] and joint path [rad].

    The joints are (yaw, pitch, elbow) for the simple arm, the UR5e's 6 joints for it;
    ``reach`` (n_joints,) [m] bounds every arm point's distance from each joint axis
    (default :data:`ARM_REACH`, the simple arm's; the UR5e's is ``UR5eGeometry.reach``).
    """

    mount: np.ndarray
    joints: SmoothPath
    strike_time: float | None = None  # [s] when the ball (UR5e: wrist) reaches its target
    reach: np.ndarray | None = None

    def speed_bound(self) -> float:
        """Bound on the speed of every point of the arm (and its ball) [m/s]."""
        rates = np.abs(self.joints.amplitudes) * self.joints.omegas[:, None]  # (K, n_joints)
        reach = ARM_REACH if self.reach is None else self.reach
        return float(reach @ rates.sum(axis=0))


class ObstacleSet(NamedTuple):
    """Everything that occupies the scene's obstacle slots (the table is implicit)."""

    static: tuple[StaticObstacle, ...] = ()
    moving: tuple[MovingSphere, ...] = ()
    arm: ArmMotion | None = None


def _scaled_path(rng, offset, amp_scale, speed, n_terms, omega_range) -> SmoothPath:
    """Random sum of sinusoids whose speed bound is ``speed`` times U(0.6, 1)."""
    d = len(offset)
    amps = rng.normal(size=(n_terms, d)) * np.asarray(amp_scale)
    omegas = rng.uniform(*omega_range, size=n_terms)
    phases = rng.uniform(-np.pi, np.pi, size=(n_terms, d))
    path = SmoothPath(np.asarray(offset, dtype=np.float64), amps, omegas, phases)
    return path._replace(amplitudes=amps * (speed * rng.uniform(0.6, 1.0) / path.speed_bound()))


def _in_shell(rng, r_range, z_range) -> np.ndarray:
    r = np.sqrt(rng.uniform(r_range[0] ** 2, r_range[1] ** 2))
    phi = rng.uniform(-np.pi, np.pi)
    return np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(*z_range)])


def sample_static(rng: np.random.Generator) -> StaticObstacle:
    """A box (60 %, half extents 4–15 cm, random yaw) or a sphere (radius 4–12 cm), 0.3–0.95 m
    from the base axis, resting on the table or floating up to 1.1 m (never below the top)."""
    center = _in_shell(rng, (0.3, 0.95), (0.0, 1.1))
    if rng.uniform() < 0.6:
        half = rng.uniform(0.04, 0.15, size=3)
        if rng.uniform() < 0.5:  # resting on the table, else floating above it
            center[2] = half[2]
        center[2] = max(center[2], half[2])
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return StaticObstacle("box", center, half, rot)
    radius = rng.uniform(0.04, 0.12)
    center[2] = max(center[2], radius)
    return StaticObstacle("sphere", center, np.array([radius]), np.eye(3))


class StrikeTargets(NamedTuple):
    """Points on the FR3's collision surface at ``q_home`` and their outward directions."""

    points: np.ndarray  # (N, 3) [m], world frame
    normals: np.ndarray  # (N, 3) unit


def strike_path(hit, retreat, omega: float, t_hit: float, side_amps=None,
                side_omegas=None) -> SmoothPath:
    """``hit + retreat (1 - cos(omega (t - t_hit))) + sum_k side_amps[k] sin(side_omegas[k]
    (t - t_hit))``: a back-and-forth along ``retreat`` (d,) whose near extreme, reached at
    ``t_hit`` [s], is ``hit`` (d,), plus side oscillations (K, d) that vanish at ``t_hit``."""
    hit, retreat = np.asarray(hit, dtype=np.float64), np.asarray(retreat, dtype=np.float64)
    d = hit.size
    amps = np.vstack([retreat[None], np.zeros((0, d)) if side_amps is None else side_amps])
    omegas = np.concatenate([[omega], [] if side_omegas is None else side_omegas])
    phases = np.repeat(-omegas[:, None] * t_hit, d, axis=1)
    phases[0] -= np.pi / 2  # retreat * sin(. - pi/2) = -retreat * cos(.)
    return SmoothPath(hit + retreat, amps, omegas.astype(np.float64), phases)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _side_terms(rng, axis: np.ndarray, budget: float, gain) -> tuple[np.ndarray, np.ndarray]:
    """Two oscillations orthogonal to ``axis`` whose ``sum_k omega_k gain(A_k)`` is ``budget``."""
    dirs = rng.normal(size=(2, axis.size))
    dirs = dirs - np.outer(dirs @ axis, axis) / (axis @ axis)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    omegas = rng.uniform(0.4, 1.2, size=2)
    share = rng.dirichlet((2.0, 2.0)) * budget
    amps = dirs * (share / (omegas * np.array([gain(u) for u in dirs])))[:, None]
    return amps, omegas


def _strike_timing(rng, start_distance: float, main_speed: float) -> tuple[float, float, float]:
    """Amplitude [m], angular frequency [rad/s] and hit time [s] of a strike starting
    ``start_distance`` [m] back from the hit point; ``theta = omega t_hit`` near 2.33 rad
    minimizes ``t_hit = theta / (1 - cos theta) * start_distance / main_speed``."""
    theta = rng.uniform(2.0, 2.6)
    amp = start_distance / (1.0 - np.cos(theta))
    omega = main_speed / amp
    return amp, omega, theta / omega


def sample_moving_sphere(rng: np.random.Generator, speed: float,
                         targets: StrikeTargets | None = None) -> MovingSphere:
    """A 4–10 cm sphere with speed bound <= ``speed`` [m/s].

    With ``targets`` it strikes: its centre goes back and forth (90 % of the speed budget) along
    a line whose near end puts a random target point 30–60 % of the radius deep inside the
    sphere; it starts 0.33–0.4 m back along the line, roughly along the surface's outward
    direction, and reaches the target at ``strike_time`` (1.7–2.3 s at 0.3 m/s, as 1/speed);
    side oscillations use the other 10 %. Without, it wanders on a random 3-term path.
    """
    radius = float(rng.uniform(0.04, 0.1))
    if targets is None:
        offset = _in_shell(rng, (0.4, 0.85), (0.2, 1.0))
        return MovingSphere(radius, _scaled_path(rng, offset, (1.0, 1.0, 0.6), speed, 3,
                                                 (0.4, 1.6)))
    i = int(rng.integers(targets.points.shape[0]))
    normal = targets.normals[i]
    hit = targets.points[i] + normal * radius * rng.uniform(0.4, 0.7)
    way = _unit(normal + 0.3 * rng.normal(size=3))
    v = speed * rng.uniform(0.9, 1.0)
    amp, omega, t_hit = _strike_timing(rng, rng.uniform(0.33, 0.4), 0.9 * v)
    side = _side_terms(rng, way, 0.1 * v, np.linalg.norm)
    return MovingSphere(radius, strike_path(hit, amp * way, omega, t_hit, *side), t_hit)


def _arm_ball(mount: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ball centre (3,) [m] and its Jacobian (3, 3) w.r.t. (yaw, pitch, elbow)."""
    (l1, l2), (yaw, pitch, elbow) = scene.ARM_LINKS, q
    h = l1 * np.cos(pitch) + l2 * np.cos(pitch + elbow)
    z = -(l1 * np.sin(pitch) + l2 * np.sin(pitch + elbow))
    dh = np.array([0.0, z, -l2 * np.sin(pitch + elbow)])  # d h / d q
    dz = np.array([0.0, -h, -l2 * np.cos(pitch + elbow)])
    c, s = np.cos(yaw), np.sin(yaw)
    ball = mount + np.array([h * c, h * s, scene.ARM_SHOULDER_HEIGHT + z])
    jac = np.vstack([dh * c + np.array([-h * s, 0, 0]), dh * s + np.array([h * c, 0, 0]), dz])
    return ball, jac


def sample_arm(rng: np.random.Generator, speed: float, hit: np.ndarray | None = None,
               away: np.ndarray | None = None) -> ArmMotion:
    """Arm mounted 1.1–1.3 m from the FR3 base; every arm point moves at <= ``speed`` [m/s].

    With ``hit`` (3,) [m] and ``away`` (3,) (unit, out of the FR3's surface) the ball centre
    strikes ``hit`` (as :func:`sample_moving_sphere`, in joint space): it starts 0.36–0.44 m
    back along a joint direction that moves it within 45 deg of ``away``, and reaches ``hit``
    at ``strike_time``. Without, the ball oscillates about a point
    0.55–0.8 m from the FR3's base axis (0.3–0.9 m high).
    """
    if hit is None:
        beta = rng.uniform(-np.pi, np.pi)
        rho = rng.uniform(0.55, 0.8)
        hit = np.array([rho * np.cos(beta), rho * np.sin(beta), rng.uniform(0.3, 0.9)])
        aim = False
    else:
        beta, aim = float(np.arctan2(hit[1], hit[0])), True
        away = np.asarray(away, dtype=np.float64)
    alpha = beta + rng.uniform(-0.3, 0.3)
    dist = rng.uniform(1.1, 1.3)
    mount = np.array([dist * np.cos(alpha), dist * np.sin(alpha), 0.0])
    rel = hit - mount
    h, dz = float(np.hypot(rel[0], rel[1])), hit[2] - scene.ARM_SHOULDER_HEIGHT
    l1, l2 = scene.ARM_LINKS
    reach = min(np.hypot(h, dz), l1 + l2 - 1e-3)
    # Planar two-link IK; pitch and elbow angles are positive downwards (rotation about +y).
    elbow = np.arccos(np.clip((reach**2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0))
    pitch = np.arctan2(-dz, h) - np.arctan2(l2 * np.sin(elbow), l1 + l2 * np.cos(elbow))
    centre = np.array([np.arctan2(rel[1], rel[0]), pitch, elbow])
    if not aim:
        joints = _scaled_path(rng, centre, (1.0, 0.6, 0.8), 1.0, 2, (0.3, 1.2))
        motion = ArmMotion(mount, joints)
        scale = speed * rng.uniform(0.6, 1.0) / motion.speed_bound()
        return motion._replace(joints=joints._replace(amplitudes=joints.amplitudes * scale))
    # Joint directions ``dq`` per unit ball speed; ARM_REACH @ |dq| bounds the arm's speed per
    # unit ball speed. Of 64 random ones, take the tightest bound among those retreating from
    # the FR3 (within 45 deg of ``away``), so that the ball strikes soon.
    dqs = rng.normal(size=(64, 3))
    ball_vel = dqs @ _arm_ball(mount, centre)[1].T  # (64, 3)
    gain = np.linalg.norm(ball_vel, axis=1)
    dqs, ways = dqs / gain[:, None], ball_vel / gain[:, None]
    ratio = np.abs(dqs) @ ARM_REACH
    k = int(np.argmin(np.where(ways @ away >= 0.7, ratio, np.inf)))
    if not np.isfinite(ratio[k]) or ways[k] @ away < 0.7:  # none retreats: the generator rejects
        k = int(np.argmax(ways @ away))
    v = speed * rng.uniform(0.9, 1.0)
    amp, omega, t_hit = _strike_timing(rng, rng.uniform(0.36, 0.44), 0.9 * v / ratio[k])
    dq = dqs[k]
    side = _side_terms(rng, dq, 0.1 * v, lambda u: float(ARM_REACH @ np.abs(u)))
    return ArmMotion(mount, strike_path(centre, amp * dq, omega, t_hit, *side), t_hit)
