"""The UR5e as the second-arm obstacle of ``FR3ReachDynamic``: aiming, motion and admission.

The UR5e (robosuite's collision meshes, :mod:`psf_gym.integrations.ur5e`) stands on the
table 0.85–1.05 m from the FR3's base axis, at an azimuth within 0.3 rad of its target. Like
the simple arm (:func:`.obstacles.sample_arm`), an aimed UR5e follows a joint-space
:func:`.obstacles.strike_path`: the centre of one of its forearm / wrist-1 / wrist-2 links
(the *strike point*) reaches, at ``strike_time``, a point 30–60 % of that link's radius out of
a target vertex of the FR3's links 5–7 / hand at ``q_home``, so the link overlaps a held-still
FR3; before and after, it retreats 0.36–0.44 m, the strike point moving ~20 deg (random) off
the surface's outward direction, along the joint direction of least speed bound (a small LP),
so that the strike comes early. The hit configuration comes from
damped least squares IK from a random elbow-up seed.

Speed: with ``reach = UR5eGeometry.reach`` every collision point moves at most at
``reach @ sum_k omega_k |A_k|`` [m/s] (:func:`psf_gym.integrations.ur5e.ur5e_speed_bound`);
the main stroke takes 90 % and two side oscillations 10 % of ``v <= speed``.

Admission (:meth:`UR5eArm.admissible`, on top of the checks every aimed obstacle gets) runs on
the hull vertices of the UR5e's meshes at every ``check_dt`` of ``[0, horizon]``, padded by
``speed_bound * check_dt / 2``: the joints stay in range, no mesh hull comes within the pad of
the moving keep-out cylinder or the goal sphere (certified GJK lower bounds), and no vertex of
a link that can move vertically comes below ``0.02 m + pad`` above the table.
"""

from __future__ import annotations

import mujoco
import numba as nb
import numpy as np

from psf_gym.envs import obstacles as obs
from psf_gym.envs.hull_distance import HullDistanceQuery, _posed, geom_hull
from psf_gym.envs.scene import SceneIndex
from psf_gym.envs.task import SHOULDER
from psf_gym.integrations.robosuite import _gjk
from psf_gym.integrations.ur5e import arm_geometry

STRIKE_GEOMS = ("forearm_col", "wrist1_col", "wrist2_col")  # links that strike the FR3
MOUNT_DISTANCE = (0.85, 1.05)  # [m] from the FR3's base axis
STRIKE_RADIUS = 0.06  # [m] bound on how far a strike point lies from its link's surface
_PREFIX = "obstacle_arm_"
_AMP_SCALE = (1.0, 0.6, 0.8, 0.5, 0.5, 0.5)  # unaimed wandering, per joint


@nb.njit(cache=True, fastmath=False)
def path_clear(xpos, xmat, start, verts, balls, lifts, keepout, goal, goal_radius, pad):
    """Whether the arm's hulls keep clear of the keep-out cylinder, goal and table.

    Args:
        xpos, xmat: (T, G, 3) and (T, G, 9) poses of the arm's G geoms at T instants.
        start, verts: (G + 1,) offsets of each geom's local hull vertices in ``verts`` (V, 3).
        balls: (G, 4) local centre and radius [m] of a ball containing each hull.
        lifts: (G,) whether the geom's link can move vertically (table check).
        keepout: (radius, height) [m] of the cylinder around the FR3's base axis.
        goal: (3,) goal [m]; goal_radius: its margin [m].
        pad: Extra clearance [m] everything must keep.
    """
    cyl = np.zeros(15)
    cyl[2] = keepout[1] / 2
    cyl[3], cyl[7], cyl[11] = 1.0, 1.0, 1.0
    cyl[12], cyl[13] = keepout[0], keepout[1] / 2
    ball = np.zeros(15)
    ball[0:3] = goal
    ball[3], ball[7], ball[11] = 1.0, 1.0, 1.0
    ball[12] = goal_radius
    dummy = np.zeros((1, 3))
    for t in range(xpos.shape[0]):
        for g in range(xpos.shape[1]):
            # The bounding ball decides most instants without touching the vertices: the
            # hull is clear of a convex set if its ball is.
            c = _posed(balls[g:g + 1, :3], xpos[t, g], xmat[t, g])[0]
            r = balls[g, 3]
            dr = max(np.sqrt(c[0] ** 2 + c[1] ** 2) - keepout[0], 0.0)
            dz = max(c[2] - keepout[1], -c[2], 0.0)
            near_cyl = np.sqrt(dr * dr + dz * dz) - r <= pad
            near_goal = np.sqrt(((c - goal) ** 2).sum()) - goal_radius - r <= pad
            low = lifts[g] and c[2] - r < 0.02 + pad
            if not (near_cyl or near_goal or low):
                continue
            pts = _posed(verts[start[g]:start[g + 1]], xpos[t, g], xmat[t, g])
            if low and pts[:, 2].min() < 0.02 + pad:
                return False
            if near_cyl and _gjk.gjk_bracket(pts, _gjk.CYLINDER, cyl, dummy)[0] <= pad:
                return False
            if near_goal and _gjk.gjk_bracket(pts, _gjk.SPHERE, ball, dummy)[0] <= pad:
                return False
    return True


def _cheapest_direction(jac: np.ndarray, u: np.ndarray, reach: np.ndarray) -> np.ndarray | None:
    """``argmin reach @ |dq|`` s.t. ``jac @ dq = u`` (3,), as an LP in ``dq = p - n``, p, n >= 0."""
    from scipy.optimize import linprog

    res = linprog(np.concatenate([reach, reach]), A_eq=np.hstack([jac, -jac]), b_eq=u,
                  bounds=(0, None), method="highs")
    if res.status != 0:
        return None
    dq = res.x[:6] - res.x[6:]
    # Unit strike-point speed along u exactly (the LP meets it to solver tolerance).
    return dq / float(u @ (jac @ dq))


class UR5eArm:
    """Samples and admits UR5e motions in a scene model carrying the UR5e (``arm="ur5e"``).

    Args:
        model: Scene model of :func:`.scene.build_model` with ``SceneLayout.arm == "ur5e"``.
        index: Its :class:`.scene.SceneIndex`.
    """

    def __init__(self, model: mujoco.MjModel, index: SceneIndex):
        self.model, self.index = model, index
        self.data = mujoco.MjData(model)
        self.geometry = arm_geometry(model, model.body(_PREFIX + "base").id)
        self.q_min, self.q_max = self.geometry.q_min, self.geometry.q_max
        self.geoms = np.asarray(index.arm_geoms, dtype=np.int64)
        hulls = [geom_hull(model, int(g)) for g in self.geoms]
        self._start = np.concatenate([[0], np.cumsum([len(h) for h in hulls])]).astype(np.int64)
        self._verts = np.ascontiguousarray(np.concatenate(hulls))
        centres = [0.5 * (h.min(axis=0) + h.max(axis=0)) for h in hulls]
        self._balls = np.array([[*c, np.linalg.norm(h - c, axis=1).max()]
                                for c, h in zip(centres, hulls, strict=True)])
        lift = int(model.joint(_PREFIX + "shoulder_lift_joint").bodyid[0])
        lifted = np.zeros(model.nbody, dtype=bool)
        lifted[lift] = True
        for b in range(lift + 1, model.nbody):
            lifted[b] = lifted[model.body_parentid[b]]
        self._lifts = lifted[model.geom_bodyid[self.geoms]]
        # Strike points: each strike geom's AABB centre in its body frame, and its radius.
        self.strike = []
        for name in STRIKE_GEOMS:
            g = model.geom(_PREFIX + name).id
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.geom_quat[g])
            local = model.geom_pos[g] + rot.reshape(3, 3) @ model.geom_aabb[g, :3]
            self.strike.append((int(model.geom_bodyid[g]), local,
                                float(model.geom_aabb[g, 3:].min())))
        self._jac = np.zeros((3, model.nv))
        self.fr3_distance = HullDistanceQuery(model, index.robot_geoms, self.geoms, cutoff=1.0)

    def _fk(self, mount: np.ndarray, q: np.ndarray) -> None:
        self.model.body_pos[self.index.arm_base] = mount
        self.data.qpos[self.index.arm_qpos] = q
        mujoco.mj_kinematics(self.model, self.data)

    def point(self, k: int, mount, q) -> tuple[np.ndarray, np.ndarray]:
        """Strike point ``k`` (3,) [m] and its Jacobian (3, 6) [m/rad] at joints ``q``."""
        self._fk(mount, q)
        body, local, _ = self.strike[k]
        p = self.data.xpos[body] + self.data.xmat[body].reshape(3, 3) @ local
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_jac(self.model, self.data, self._jac, None, p, body)
        return p, self._jac[:, self.index.arm_dof].copy()

    def solve_ik(self, k: int, mount, target, seed) -> tuple[np.ndarray, float]:
        """Joints (6,) [rad] putting strike point ``k`` at ``target`` (3,) [m], and the error."""
        q = np.clip(np.asarray(seed, dtype=np.float64), self.q_min, self.q_max)
        err = np.inf
        for _ in range(80):
            p, jac = self.point(k, mount, q)
            e = target - p
            err = float(np.linalg.norm(e))
            if err < 1e-3:
                break
            step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(3), e)
            step *= min(1.0, 0.3 / max(float(np.abs(step).max()), 1e-12))
            q = np.clip(q + step, self.q_min, self.q_max)
        return q, err

    def sample(self, rng: np.random.Generator, speed: float, hit=None,
               away=None) -> obs.ArmMotion | None:
        """A UR5e motion with speed bound <= ``speed`` [m/s] (see the module docstring).

        With ``hit`` (3,) [m] (a point on the FR3's surface) and ``away`` (3,) (unit, out of
        the surface) the motion is aimed; without, the strike point wanders about a point
        0.55–0.8 m from the FR3's base axis. None if the IK fails.
        """
        k = int(rng.integers(len(self.strike)))
        if hit is None:
            beta = rng.uniform(-np.pi, np.pi)
            rho = rng.uniform(0.55, 0.8)
            aim = np.array([rho * np.cos(beta), rho * np.sin(beta), rng.uniform(0.3, 0.9)])
        else:
            away = np.asarray(away, dtype=np.float64)
            aim = np.asarray(hit, dtype=np.float64) + away * self.strike[k][2] * rng.uniform(
                0.3, 0.6)
            beta = float(np.arctan2(aim[1], aim[0]))
        alpha = beta + rng.uniform(-0.3, 0.3)
        dist = rng.uniform(*MOUNT_DISTANCE)
        mount = np.array([dist * np.cos(alpha), dist * np.sin(alpha), 0.0])
        rel = aim - mount
        seed = np.array([np.arctan2(rel[1], rel[0]), rng.uniform(-1.6, -0.9),
                         rng.uniform(0.8, 2.0), rng.uniform(-2.5, -1.0),
                         rng.uniform(-np.pi, np.pi), 0.0])
        q_hit, err = self.solve_ik(k, mount, aim, seed)
        if err > 5e-3:
            return None
        reach = self.geometry.reach
        if hit is None:
            joints = obs._scaled_path(rng, q_hit, _AMP_SCALE, 1.0, 2, (0.3, 1.2))
            motion = obs.ArmMotion(mount, joints, None, reach)
            scale = speed * rng.uniform(0.6, 1.0) / motion.speed_bound()
            return motion._replace(joints=joints._replace(amplitudes=joints.amplitudes * scale))
        # Joint direction per unit strike-point speed along a retreat ``u`` (~20 deg off
        # ``away``) that minimizes the speed bound reach @ |dq| (an LP: sparse, fast strikes).
        jac = self.point(k, mount, q_hit)[1]
        u = away + 0.4 * rng.normal(size=3) / np.sqrt(3.0)
        u /= np.linalg.norm(u)
        dq = _cheapest_direction(jac, u, reach)
        if dq is None:
            return None
        ratio = float(reach @ np.abs(dq))
        v = speed * rng.uniform(0.9, 1.0)
        amp, omega, t_hit = obs._strike_timing(rng, rng.uniform(0.36, 0.44), 0.9 * v / ratio)
        side = obs._side_terms(rng, dq, 0.1 * v, lambda w: float(reach @ np.abs(w)))
        return obs.ArmMotion(mount, obs.strike_path(q_hit, amp * dq, omega, t_hit, *side),
                             t_hit, reach)

    def closest_strike_point(self, motion: obs.ArmMotion, times: np.ndarray,
                             point: np.ndarray) -> float:
        """Smallest distance [m] of any strike point from ``point`` (3,) over ``times`` (T,)."""
        best = np.inf
        for q in motion.joints.at(times):
            self._fk(motion.mount, q)
            for body, local, _ in self.strike:
                p = self.data.xpos[body] + self.data.xmat[body].reshape(3, 3) @ local
                best = min(best, float(np.linalg.norm(p - point)))
        return best

    def admissible(self, motion: obs.ArmMotion, times: np.ndarray, keepout, goal: np.ndarray,
                   goal_margin: float, pad: float) -> bool:
        """Joint ranges and the path checks of the module docstring over ``times`` (T,) [s]."""
        qs = motion.joints.at(times)
        if np.any(qs < self.q_min) or np.any(qs > self.q_max):
            return False
        n_t, n_g = len(times), self.geoms.size
        xpos, xmat = np.empty((n_t, n_g, 3)), np.empty((n_t, n_g, 9))
        for t, q in enumerate(qs):
            self._fk(motion.mount, q)
            xpos[t] = self.data.geom_xpos[self.geoms]
            xmat[t] = self.data.geom_xmat[self.geoms]
        return bool(path_clear(xpos, xmat, self._start, self._verts, self._balls, self._lifts,
                               np.asarray(keepout, dtype=np.float64),
                               np.asarray(goal, dtype=np.float64), float(goal_margin),
                               float(pad)))



    def _fair(self, arm: obs.ArmMotion, goal: np.ndarray, gen) -> bool:
        """The generator's checks (see :mod:`.generation`) for a UR5e candidate."""
        c, ix, d = gen.config, self.index, gen._home
        t_hit, bound = arm.strike_time, arm.speed_bound()
        if bound > c.speed or (t_hit is not None and t_hit > c.max_strike_time):
            return False
        self.model.body_pos[ix.arm_base] = arm.mount
        for t, need in ((t_hit, None), (0.0, c.start_clearance)):
            if t is None:
                continue
            d.qpos[ix.arm_qpos] = arm.joints.at(t)
            mujoco.mj_kinematics(self.model, d)
            dist = self.fr3_distance.min_distance(d)
            if (dist > 0.0) if need is None else (dist < need):  # hit at t_hit, clear at 0
                return False
        if not self.admissible(arm, gen._times, c.keepout_moving, goal, c.goal_margin,
                               bound * c.check_dt / 2):
            return False
        return t_hit is not None or self.closest_strike_point(arm, gen._times, SHOULDER) <= 0.8

    def place(self, rng: np.random.Generator, goal: np.ndarray, gen) -> obs.ArmMotion:
        """A fair UR5e motion for the scene being generated by ``gen`` (a SceneGenerator).

        Raises:
            SceneGenerationError: If none of ``2 * tries`` candidates is admissible.
        """
        from psf_gym.envs.generation import SceneGenerationError

        c = gen.config
        targets = gen._targets_clear_of(goal, STRIKE_RADIUS)
        for k in range(2 * c.tries):  # aimed first; unaimed if the goal leaves no target
            if k < c.tries and targets.points.shape[0]:
                j = int(rng.integers(targets.points.shape[0]))
                cand = self.sample(rng, c.speed, targets.points[j], targets.normals[j])
            else:
                cand = self.sample(rng, c.speed)
            if cand is not None and self._fair(cand, goal, gen):
                return cand
        raise SceneGenerationError(f"no admissible UR5e motion in {2 * c.tries} samples")
