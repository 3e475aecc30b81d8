"""Fair random scenes: rejection sampling with exact MuJoCo distance checks.

A scene is generated from the env's ``np_random`` only, in this order:

1. **Goal.** Sample a goal (:meth:`ReachTask.sample_goal`) and solve IK to it; accept when the
   error is < 5 mm and the witness configuration ``q_goal`` keeps ``witness_clearance`` from the
   table. ``q_goal`` proves the goal is reachable by a collision-free configuration.
2. **Static obstacles** (boxes, spheres), each kept only if, by ``mj_geomDistance``: it is
   ``>= start_clearance`` from the FR3 body at ``q_home`` (fr3_link0 excluded), ``>=
   witness_clearance`` from the body at ``q_goal``, ``>= goal_margin`` from the goal point and
   outside the base keep-out cylinder (radius ``keepout_static[0]``, height
   ``keepout_static[1]``).
3. **Moving spheres and the arm** come at the FR3: each aims at a target point, a vertex of the
   collision meshes of ``STRIKE_BODIES`` (fr3_link5–7, hand) at ``q_home`` outside the moving
   keep-out cylinder, and is kept only if at its ``strike_time`` (at 0.3 m/s: 1.7–2.3 s for the
   spheres, ~2.5–7 s for the arm, whose speed bound is looser; at most ``max_strike_time``) it
   overlaps the FR3 held at ``q_home``, its speed bound is ``<= speed``, at ``t = 0`` it is
   ``>= start_clearance`` from the FR3 at ``q_home`` and, on the whole path sampled every
   ``check_dt`` over
   ``[0, horizon]`` (padded by speed bound x check_dt / 2, so the guarantee also holds between
   samples), it stays outside the moving keep-out cylinder ``keepout_moving`` (the region around
   the base where only joints 1–2 act and no control can evade, paper end of §IV.C), ``>=
   goal_margin`` from the goal and above the table; the arm's ball must also come within 0.8 m
   of the FR3's shoulder (it is driven into the workspace). The UR5e obstacle arm
   (``SceneLayout.arm == "ur5e"``) is sampled and checked the same way by
   :meth:`.ur5e_motion.UR5eArm.place`, on its mesh hulls with certified GJK distances.

The table is exempt from ``start_clearance``: the FR3 stands on it (fr3_link1 is 0.14 m above
it at every joint-1 angle). The witness ``q_goal`` is checked against static obstacles only:
moving ones may pass through it, which is what the policy (and the filter) must handle.
Candidates that fail are resampled (``tries`` per slot; a slot whose candidates all fail stays
empty, which the default ranges make rare). Where the goal lies so close to the FR3 at
``q_home`` that no target point keeps ``goal_margin``, or ``tries`` aimed candidates all fail, a
moving slot takes up to ``tries`` unaimed candidates (a random smooth path, ``strike_time`` None).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from psf_gym.envs import obstacle_sim as osim
from psf_gym.envs import obstacles as obs
from psf_gym.envs import scene
from psf_gym.envs.distance import geom_set_distance
from psf_gym.envs.task import SHOULDER, ReachTask, solve_ik
from psf_gym.errors import PSFError

# Bodies the moving obstacles aim at. fr3_link2-4 lie (mostly) inside the moving keep-out
# cylinder at q_home, and only joints 1-3 move them, so they are not targeted.
STRIKE_BODIES = ("fr3_link5", "fr3_link6", "fr3_link7", "hand")


class SceneGenerationError(PSFError, RuntimeError):
    """No scene satisfying the fairness constraints was found within the attempt budget."""


@dataclass(frozen=True)
class GenerationConfig:
    """Scene randomization and fairness parameters (lengths [m], times [s], speeds [m/s])."""

    n_static: tuple[int, int] = (4, 8)  # inclusive range of static obstacles
    n_moving: int = 0
    with_arm: bool = False
    speed: float = 0.3  # bound on every moving obstacle point's speed
    start_clearance: float = 0.25
    goal_margin: float = 0.2
    # >= the buffer of the paper's filter (eps 0.1 at 2 cm: ~0.16 m), so goals stay reachable
    witness_clearance: float = 0.2
    keepout_static: tuple[float, float] = (0.3, 0.6)  # (radius, height)
    keepout_moving: tuple[float, float] = (0.4, 0.75)
    horizon: float = 30.0
    max_strike_time: float = 10.0  # aimed obstacles must reach their target by then
    check_dt: float = 0.05
    tries: int = 40


class GeneratedScene(NamedTuple):
    """A fair scene: obstacles, goal (3,) [m] and its IK witness ``q_goal`` (7,) [rad]."""

    obstacles: obs.ObstacleSet
    goal: np.ndarray
    q_goal: np.ndarray


class SceneGenerator:
    """Samples fair scenes into ``model``'s slots (see the module docstring)."""

    def __init__(self, model: mujoco.MjModel, index: scene.SceneIndex, limits: scene.RobotLimits,
                 config: GenerationConfig, task: ReachTask):
        self.model, self.index, self.limits = model, index, limits
        self.config, self.task = config, task
        self._home = mujoco.MjData(model)
        self._goal = mujoco.MjData(model)
        self._home.qpos[index.qpos] = limits.q_home
        self._times = np.arange(0.0, config.horizon + 1e-9, config.check_dt)
        self.targets = self._strike_targets()
        self._ur5e = None
        if index.arm_base >= 0 and index.arm_kind == "ur5e":
            from psf_gym.envs.ur5e_motion import UR5eArm

            self._ur5e = UR5eArm(model, index)  # its sampling and admission (lazy import)

    def _set_probe(self, gid: int, kind: str, size, pos) -> None:
        m = self.model
        size = np.asarray(size, dtype=np.float64)
        if kind == "cylinder":
            m.geom_size[gid] = [size[0], size[1], 0.0]
            m.geom_aabb[gid] = [0, 0, 0, size[0], size[0], size[1]]
            m.geom_rbound[gid] = float(np.hypot(size[0], size[1]))
            m.geom_pos[gid] = pos
        else:
            scene.set_geom(m, gid, "sphere", size, pos)

    def _strike_targets(self) -> obs.StrikeTargets:
        """Collision-mesh vertices of ``STRIKE_BODIES`` at ``q_home`` outside the moving
        keep-out cylinder, with outward directions from their geom's centre."""
        m, d = self.model, self._home
        mujoco.mj_kinematics(m, d)
        pts, nrm = [], []
        for g in self.index.robot_geoms:
            if m.body(m.geom_bodyid[g]).name not in STRIKE_BODIES:
                continue
            mesh = m.geom_dataid[g]
            a, n = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
            rot = d.geom_xmat[g].reshape(3, 3)
            p = d.geom_xpos[g] + m.mesh_vert[a:a + n].astype(np.float64) @ rot.T
            pts.append(p)
            nrm.append((p - d.geom_xpos[g]) / np.linalg.norm(p - d.geom_xpos[g], axis=1)[:, None])
        p, n = np.concatenate(pts), np.concatenate(nrm)
        r_k, z_k = self.config.keepout_moving
        out = (np.hypot(p[:, 0], p[:, 1]) >= r_k) | (p[:, 2] >= z_k)
        return obs.StrikeTargets(p[out], n[out])

    def _targets_clear_of(self, goal: np.ndarray, radius: float) -> obs.StrikeTargets:
        """Targets that an obstacle of ``radius`` [m] can strike outside the goal margin."""
        t = self.targets
        keep = np.linalg.norm(t.points - goal, axis=1) >= self.config.goal_margin + 2 * radius
        return obs.StrikeTargets(t.points[keep], t.normals[keep])

    def _strikes(self, geoms, t: float, mid: int = -1, pos=None, arm_q=None) -> bool:
        """Whether ``geoms`` at time ``t`` [s] overlap the FR3 held at ``q_home``."""
        d = self._home
        if mid >= 0:
            d.mocap_pos[mid] = pos
        if arm_q is not None:
            d.qpos[self.index.arm_qpos] = arm_q
        self._kin()
        return geom_set_distance(self.model, d, self.index.robot_geoms, geoms, 1.0) < 0.0

    def _kin(self) -> None:
        mujoco.mj_kinematics(self.model, self._home)
        mujoco.mj_kinematics(self.model, self._goal)

    @property
    def _lifted_geoms(self) -> np.ndarray:
        # fr3_link1 turns about the vertical axis only: its 0.14 m above the table is fixed,
        # so the table clearance of a witness is measured on the links that can move up/down.
        m, ix = self.model, self.index
        link1 = m.body("fr3_link1").id
        return np.array([g for g in ix.robot_geoms if m.geom_bodyid[g] != link1])

    def _sample_goal(self, rng) -> tuple[np.ndarray, np.ndarray]:
        c, m, ix = self.config, self.model, self.index
        for _ in range(50):
            goal = self.task.sample_goal(rng)
            seeds = [self.limits.q_home] + [
                rng.uniform(self.limits.q_min, self.limits.q_max) for _ in range(3)]
            for seed in seeds:
                q, err = solve_ik(m, self._goal, ix, goal, seed, self.limits)
                if err < 5e-3 and geom_set_distance(
                        m, self._goal, self._lifted_geoms, [ix.table], 1.0) >= c.witness_clearance:
                    return goal, q
        raise SceneGenerationError("no reachable goal found in 50 samples")

    def _static_ok(self, gid: int) -> bool:
        c, m, ix = self.config, self.model, self.index
        self._kin()
        rob = ix.robot_geoms
        return (geom_set_distance(m, self._home, rob, [gid], 1.0) >= c.start_clearance
                and geom_set_distance(m, self._goal, rob, [gid], 1.0) >= c.witness_clearance
                and geom_set_distance(m, self._home, [ix.probe_goal], [gid], 1.0) >= 0.0
                and geom_set_distance(m, self._home, [ix.probe_keepout], [gid], 1.0) > 0.0)

    def _sphere_ok(self, sphere: obs.MovingSphere, goal: np.ndarray, gid: int, mid: int) -> bool:
        c = self.config
        pad = sphere.path.speed_bound() * c.check_dt / 2 + sphere.radius
        p = sphere.path.at(self._times)
        rho = np.hypot(p[:, 0], p[:, 1])
        r_k, z_k = c.keepout_moving
        if not np.all((rho >= r_k + pad) | (p[:, 2] >= z_k + pad)):
            return False
        if np.min(np.linalg.norm(p - goal, axis=1)) < c.goal_margin + pad:
            return False
        if np.min(p[:, 2]) < pad + 0.02 or np.max(np.abs(p[:, :2])) > 1.0 - pad:
            return False
        t_hit = sphere.strike_time
        if sphere.path.speed_bound() > c.speed or (t_hit is not None and (
                t_hit > c.max_strike_time
                or not self._strikes([gid], t_hit, mid, sphere.path.at(t_hit)))):
            return False
        self._home.mocap_pos[mid] = p[0]
        self._kin()
        return geom_set_distance(self.model, self._home, self.index.robot_geoms, [gid],
                                 1.0) >= c.start_clearance

    def _arm_ok(self, arm: obs.ArmMotion) -> bool:
        c, m, ix, d = self.config, self.model, self.index, self._home
        m.body_pos[ix.arm_base] = arm.mount
        t_hit = arm.strike_time
        if arm.speed_bound() > c.speed or (t_hit is not None and (
                t_hit > c.max_strike_time
                or not self._strikes(ix.arm_geoms, t_hit, arm_q=arm.joints.at(t_hit)))):
            return False
        pad = arm.speed_bound() * c.check_dt / 2
        qs = arm.joints.at(self._times)
        ball = m.geom("obstacle_arm_ball").id
        closest_ball = np.inf
        for k, q in enumerate(qs):
            d.qpos[ix.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            if k == 0 and geom_set_distance(m, d, ix.robot_geoms, ix.arm_geoms,
                                            1.0) < c.start_clearance:
                return False
            if (geom_set_distance(m, d, [ix.probe_keepout], ix.arm_geoms, 1.0) <= pad
                    or geom_set_distance(m, d, [ix.probe_goal], ix.arm_geoms, 1.0) <= pad
                    or d.geom_xpos[ball, 2] - scene.ARM_BALL_RADIUS < 0.02 + pad):
                return False
            closest_ball = min(closest_ball, float(np.linalg.norm(d.geom_xpos[ball] - SHOULDER)))
        return closest_ball <= 0.8

    def generate(self, rng: np.random.Generator) -> GeneratedScene:
        """Sample a fair scene and leave it written in the model's slots.

        Raises:
            SceneGenerationError: If the goal or the arm cannot be placed (never observed with
                the default configuration; fewer static/moving obstacles are placed silently
                when a slot's ``tries`` candidates all fail).
        """
        c, m, ix = self.config, self.model, self.index
        osim.write_static(m, ix, obs.ObstacleSet())
        osim.write_motion(self._home, ix, obs.ObstacleSet(), 0.0)
        self._set_probe(ix.probe_goal, "sphere", (c.goal_margin,), (0.0, 0.0, -10.0))
        goal, q_goal = self._sample_goal(rng)
        self._set_probe(ix.probe_goal, "sphere", (c.goal_margin,), goal)
        self._goal.qpos[ix.qpos] = q_goal
        r_k, z_k = c.keepout_static
        self._set_probe(ix.probe_keepout, "cylinder", (r_k, z_k / 2), (0, 0, z_k / 2))
        static: list[obs.StaticObstacle] = []
        slots = {"box": list(ix.boxes), "sphere": list(ix.spheres)}
        for _ in range(int(rng.integers(c.n_static[0], c.n_static[1] + 1))):
            for _ in range(c.tries):
                cand = obs.sample_static(rng)
                if not slots[cand.kind]:
                    continue
                gid = int(slots[cand.kind][0])
                scene.set_geom(m, gid, cand.kind, cand.size, cand.center, cand.rotation)
                if self._static_ok(gid):
                    static.append(cand)
                    slots[cand.kind].pop(0)
                    break
                scene.hide_geom(m, gid)
        r_k, z_k = c.keepout_moving
        self._set_probe(ix.probe_keepout, "cylinder", (r_k, z_k / 2), (0, 0, z_k / 2))
        moving: list[obs.MovingSphere] = []
        targets = self._targets_clear_of(goal, 0.04)  # the smallest sphere radius
        for i in range(min(c.n_moving, ix.moving.size)):
            gid, mid = int(ix.moving[i]), int(ix.moving_mocap[i])
            for k in range(2 * c.tries):  # aimed first; unaimed if the goal leaves no target
                aim = k < c.tries and targets.points.shape[0] > 0
                cand = obs.sample_moving_sphere(rng, c.speed, targets if aim else None)
                scene.set_geom(m, gid, "sphere", (cand.radius,), (0.0, 0.0, 0.0))
                if self._sphere_ok(cand, goal, gid, mid):
                    moving.append(cand)
                    break
            self._home.mocap_pos[mid] = (0.0, 0.0, -12.0 - i)
        arm = None
        if c.with_arm and self._ur5e is not None:
            arm = self._ur5e.place(rng, goal, self)
        elif c.with_arm and ix.arm_base >= 0:
            targets = self._targets_clear_of(goal, scene.ARM_BALL_RADIUS)
            for k in range(2 * c.tries):  # aimed first; unaimed if the goal leaves no target
                if k < c.tries and targets.points.shape[0]:
                    j = int(rng.integers(targets.points.shape[0]))
                    hit = targets.points[j] + targets.normals[j] * (
                        scene.ARM_BALL_RADIUS * rng.uniform(0.4, 0.7))
                    cand = obs.sample_arm(rng, c.speed, hit, targets.normals[j])
                else:
                    cand = obs.sample_arm(rng, c.speed)
                if self._arm_ok(cand):
                    arm = cand
                    break
            if arm is None:
                raise SceneGenerationError(f"no admissible arm motion in {2 * c.tries} samples")
        result = obs.ObstacleSet(tuple(static), tuple(moving), arm)
        osim.write_static(m, ix, result)
        self._set_probe(ix.probe_goal, "sphere", (c.goal_margin,), goal)
        return GeneratedScene(result, goal, q_goal)
