"""The FR3 reaching environment (base class of the registered variants in :mod:`.fr3_reach`).

Action ``a`` in ``[-1, 1]^7`` (clipped) commands the joint velocity ``v = a * max_joint_velocity``
[rad/s] for ``control_dt`` [s]. ``control="kinematic"`` integrates ``q <- q + v dt`` exactly
(the paper's eq. (5); positions clamped to the joint range, where the velocity then becomes the
realised one) and evaluates the scene at ``n_substeps`` equally spaced instants of the step;
``control="dynamic"`` runs MuJoCo physics at 2 ms with gravity compensation and joint servos
tracking ``v`` (tracking error and contacts are real). In both modes ``info["min_distance"]``
is the smallest exact robot–obstacle distance over all substeps of the step (see
:mod:`.distance`), ``collision`` is ``min_distance <= 0`` and ``cost`` its float.
Observation: see :mod:`.observation`; reward: :class:`.task.ReachTask`; scenes:
:mod:`.generation`.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from psf_gym.envs import control as ctl
from psf_gym.envs import generation as gen
from psf_gym.envs import observation as ob
from psf_gym.envs import obstacle_sim as osim
from psf_gym.envs import obstacles as obs
from psf_gym.envs import scene
from psf_gym.envs.distance import make_distance_query
from psf_gym.envs.sensors import DepthSensor
from psf_gym.envs.task import ReachTask
from psf_gym.errors import (
    InvalidInputError,
    InvalidParameterError,
    UnknownOptionError,
    check_finite,
)

_KEY_GEOM_BODIES = ("fr3_link2", "fr3_link3", "fr3_link4", "fr3_link5", "fr3_link6",
                    "fr3_link7", "hand")


class FR3ReachEnv(gym.Env):
    """Reach a goal with the FR3's TCP (base class; use the two registered variants).

    Args:
        layout: Obstacle slots of the scene.
        generation: Scene randomization and fairness parameters.
        control: ``"kinematic"`` or ``"dynamic"``.
        control_dt: Control period [s]; a multiple of 2 ms in dynamic mode.
        n_substeps: Distance-check instants per step in kinematic mode.
        terminate_on_success: End the episode when the goal is reached.
        terminate_on_collision: End the episode on a collision.
        distance_cutoff: Saturation of ``min_distance`` [m].
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        width, height: Rendered image size [px].
        sensor_kwargs: Extra arguments of :class:`.sensors.DepthSensor`.
        **task_kwargs: Arguments of :class:`.task.ReachTask`.
    """

    metadata: ClassVar[dict] = {"render_modes": ["human", "rgb_array"], "render_fps": 100}

    def __init__(self, layout: scene.SceneLayout, generation: gen.GenerationConfig,
                 control: str = "kinematic", control_dt: float = 0.01, n_substeps: int = 5,
                 terminate_on_success: bool = True, terminate_on_collision: bool = False,
                 distance_cutoff: float = 0.5, render_mode: str | None = None,
                 width: int = 640, height: int = 480, sensor_kwargs: dict | None = None,
                 **task_kwargs):
        if control not in ("kinematic", "dynamic"):
            raise UnknownOptionError("control", control, ("kinematic", "dynamic"))
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UnknownOptionError("render_mode", render_mode, self.metadata["render_modes"])
        n_phys = control_dt / 0.002
        if control_dt <= 0 or (control == "dynamic" and abs(n_phys - round(n_phys)) > 1e-9):
            raise InvalidParameterError(
                f"control_dt must be > 0 (a multiple of 0.002 s in dynamic mode), got {control_dt}")
        if n_substeps < 1 or distance_cutoff <= 0:
            raise InvalidParameterError("need n_substeps >= 1 and distance_cutoff > 0")
        self._kwargs = dict(layout=layout, generation=generation, control=control,
                            control_dt=control_dt, n_substeps=n_substeps,
                            terminate_on_success=terminate_on_success,
                            terminate_on_collision=terminate_on_collision,
                            distance_cutoff=distance_cutoff, render_mode=render_mode, width=width,
                            height=height, sensor_kwargs=sensor_kwargs, **task_kwargs)
        self.control, self.control_dt, self.render_mode = control, float(control_dt), render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / control_dt)}
        self.n_substeps = round(n_phys) if control == "dynamic" else int(n_substeps)
        self.terminate_on_success = terminate_on_success
        self.terminate_on_collision = terminate_on_collision
        self.limits = scene.robot_limits()
        self.model = scene.build_model(layout)
        self.data = mujoco.MjData(self.model)
        self._probe = mujoco.MjData(self.model)
        self._geom_shapes: osim.GeomShapes | None = None  # (made for the active geoms)
        self.index = scene.index_scene(self.model)
        self.task = ReachTask(**task_kwargs)
        self.generator = gen.SceneGenerator(self.model, self.index, self.limits, generation,
                                            self.task)
        self.max_joint_velocity = self.limits.v_max.copy()
        self.workspace = (np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0]))
        self.robot_geom_ids = self.index.robot_geoms.copy()
        self._dist = make_distance_query(self.model, self.robot_geom_ids, [], distance_cutoff)
        self.sensor = DepthSensor(self.model, self.index.robot_bodies, **(sensor_kwargs or {}))
        self._key_geoms = np.array([g for g in self.robot_geom_ids if self.model.body(
            self.model.geom_bodyid[g]).name in _KEY_GEOM_BODIES], dtype=np.int64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        low, high = ob.observation_bounds(self.limits.q_min, self.limits.q_max,
                                          self.limits.v_max)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._obs_low, self._obs_high = low, high
        self._scene: gen.GeneratedScene | None = None
        self._motion = osim.MotionTable.from_set(obs.ObstacleSet())
        self._renderer = self._viewer = None
        self._width, self._height = width, height
        self._obs_buf = np.zeros(ob.OBS_SIZE, dtype=np.float32)
        assert np.array_equal(self.index.qpos, np.arange(7)) and np.array_equal(
            self.index.dof, np.arange(7))
        self._qs = slice(0, 7)
        stepper = ctl.KinematicStepper if control == "kinematic" else ctl.DynamicStepper
        self.stepper = stepper(self.model, self.data, self.index, self.limits, self._dist,
                               self.control_dt, self.n_substeps)

    # -- public interface used by wrappers and tests ------------------------------------------
    @functools.cached_property
    def robot(self):
        """The :class:`psf_gym.robot.RobotModel` of the FR3 (built on first access)."""
        from psf_gym.robot import fr3

        return fr3()

    @property
    def time(self) -> float:
        """Simulation time since reset [s]."""
        return float(self.data.time)

    @property
    def goal(self) -> np.ndarray:
        """Goal position (3,) [m]."""
        return self._require_scene().goal.copy()

    @property
    def goal_configuration(self) -> np.ndarray:
        """IK witness (7,) [rad]: a collision-free configuration whose TCP is at the goal."""
        return self._require_scene().q_goal.copy()

    @property
    def obstacles(self) -> obs.ObstacleSet:
        """The current scene's obstacles (static, moving spheres, arm)."""
        return self._require_scene().obstacles

    @property
    def obstacle_geom_ids(self) -> np.ndarray:
        """Active obstacle geom ids (table and occupied slots), shape (K,)."""
        return self._dist.obstacles.copy()

    @property
    def has_moving_obstacles(self) -> bool:
        """Whether scenes of this env contain moving obstacles (known before ``reset``)."""
        c = self.generator.config
        return c.n_moving > 0 or c.with_arm

    @property
    def obstacle_speed_bound(self) -> float:
        """Guaranteed bound on the speed of every obstacle point [m/s] (0 if all static).

        Known before ``reset``; the current scene's own bound is :meth:`scene_speed_bound`.
        """
        return float(self.generator.config.speed) if self.has_moving_obstacles else 0.0

    def scene_speed_bound(self) -> float:
        """Speed bound of the current scene's obstacles [m/s] (<= ``obstacle_speed_bound``)."""
        o = self.obstacles
        speeds = [s.path.speed_bound() for s in o.moving]
        speeds += [o.arm.speed_bound()] if o.arm is not None else []
        return max(speeds, default=0.0)

    def joint_positions(self) -> np.ndarray:
        """FR3 joint positions (7,) [rad]."""
        return self.data.qpos[self.index.qpos].copy()

    def joint_velocities(self) -> np.ndarray:
        """FR3 joint velocities (7,) [rad/s]."""
        return self.data.qvel[self.index.dof].copy()

    def ee_position(self) -> np.ndarray:
        """TCP position (3,) [m]."""
        return self.data.site_xpos[self.index.ee_site].copy()

    def min_distance(self) -> float:
        """Exact robot–obstacle distance [m] at the current state, at most the cutoff."""
        return self._dist.min_distance(self.data)

    def depth_point_cloud(self) -> np.ndarray:
        """Obstacle points (N, 3) [m] seen by the depth sensor, robot points removed."""
        return self.sensor.point_cloud(self.data)

    def obstacle_shapes(self, t: float | None = None) -> list:
        """Obstacles at time ``t`` [s] (default: now) as :mod:`psf_gym.geometry` shapes."""
        data = self.data
        if t is not None:
            if not np.isfinite(t):
                raise InvalidInputError(f"t must be a finite time [s], got {t}")
            data = self._probe
            osim.write_motion(data, self.index, self.obstacles, float(t))
            mujoco.mj_kinematics(self.model, data)
        ids = self._dist.obstacles
        if self._geom_shapes is None or not np.array_equal(self._geom_shapes.geoms, ids):
            self._geom_shapes = osim.GeomShapes(self.model, ids)
        return self._geom_shapes(data)

    def set_joint_positions(self, q) -> None:
        """Place the FR3 at ``q`` (7,) [rad] at rest (for tests and scripted starts).

        Raises:
            InvalidInputError: If ``q`` is malformed or outside the joint limits.
        """
        q = check_finite("q", q, shape=(7,))
        lo, hi = self.limits.q_min, self.limits.q_max
        if np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9):
            raise InvalidInputError(f"q must lie within the joint limits [{lo}, {hi}], got {q}")
        self.data.qpos[self.index.qpos] = q
        self.data.qvel[self.index.dof] = 0.0
        self.stepper.reset(q)
        self._refresh()

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._scene = self.generator.generate(self.np_random)
        self._dist.set_obstacles(osim.active_obstacle_geoms(self.index, self._scene.obstacles))
        self._motion = osim.MotionTable.from_set(self._scene.obstacles)
        self.model.site_pos[self.index.goal_site] = self._scene.goal
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.index.qpos] = self.limits.q_home
        self.stepper.reset(self.limits.q_home)
        self._refresh()
        d = self.min_distance()
        info = {"min_distance": d, "collision": d <= 0.0, "is_success": self._success()}
        return self._get_obs(), info

    def step(self, action):
        if not (isinstance(action, np.ndarray) and action.shape == (7,)
                and action.dtype.kind == "f" and np.isfinite(action).all()):
            action = check_finite("action", action, shape=(7,))  # raises with the reason
        a = np.minimum(np.maximum(action.astype(np.float64), -1.0), 1.0)
        v = a * self.max_joint_velocity
        d_min = self.stepper.advance(v, self._motion)
        collision = d_min <= 0.0
        ee = self.ee_position()
        reward, terms = self.task._get_rew(ee, self._scene.goal, a, collision)
        success = self.task.is_success(ee, self._scene.goal)
        terminated = (success and self.terminate_on_success) or (
            collision and self.terminate_on_collision)
        info = {"min_distance": d_min, "collision": collision, "cost": float(collision),
                "is_success": success, **terms._asdict()}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, terminated, False, info

    def render(self):
        if self.render_mode == "rgb_array":
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.model, self._height, self._width)
            mujoco.mj_camlight(self.model, self.data)  # kinematic mode skips it in stepping
            self._renderer.update_scene(self.data, camera="overview")
            return self._renderer.render()
        if self.render_mode == "human":
            if self._viewer is None:
                import mujoco.viewer as viewer

                self._viewer = viewer.launch_passive(self.model, self.data)
            self._viewer.sync()
        return None

    def close(self):
        for attr in ("_renderer", "_viewer"):
            handle = getattr(self, attr, None)
            if handle is not None:
                handle.close()
            setattr(self, attr, None)

    # -- internals ------------------------------------------------------------------------------
    def _require_scene(self) -> gen.GeneratedScene:
        if self._scene is None:
            raise gym.error.ResetNeeded("call reset() before using the scene")
        return self._scene

    def _success(self) -> bool:
        return self.task.is_success(self.ee_position(), self._scene.goal)

    def _refresh(self) -> None:
        if self._scene is not None:
            osim.write_motion(self.data, self.index, self._scene.obstacles, self.data.time)
        (mujoco.mj_kinematics if self.control == "kinematic" else mujoco.mj_forward)(
            self.model, self.data)

    def _get_obs(self) -> np.ndarray:
        m, d, ix = self.model, self.data, self.index
        ee = d.site_xpos[ix.ee_site]
        pts = np.concatenate([d.geom_xpos[self._key_geoms], ee[None]], axis=0)
        gids = self._dist.obstacles
        o = self._scene.obstacles
        vel = (osim.measured_velocities(m, d, self._probe, ix, self._motion, gids)
               if o.moving or o.arm is not None else np.zeros((gids.size, 3)))
        feats = ob.obstacle_features(pts, d.geom_xpos, d.geom_xmat, m.geom_size, m.geom_type,
                                     m.geom_aabb, gids, vel)
        out = self._obs_buf
        out[0:7], out[7:14], out[14:17] = d.qpos[self._qs], d.qvel[self._qs], ee
        out[17:20], out[20:23], out[23:] = self._scene.goal, self._scene.goal - ee, feats.ravel()
        return np.minimum(np.maximum(out, self._obs_low), self._obs_high)

    # -- pickling: rebuild from the constructor arguments (the compiled model with its meshes
    # is ~50 MB and is cached per process), then restore the scene, state and RNG. -------------
    def __getstate__(self) -> dict:
        d = self.data
        state = {k: getattr(d, k).copy() for k in ("qpos", "qvel", "act", "ctrl", "mocap_pos",
                                                  "mocap_quat", "qacc_warmstart")}
        return {"kwargs": self._kwargs, "scene": self._scene, "rng": self._np_random,
                "q_ref": getattr(self.stepper, "q_ref", None), "time": float(d.time), "data": state}

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state["kwargs"])
        self._np_random = state["rng"]
        self._scene = state["scene"]
        if self._scene is not None:
            osim.write_static(self.model, self.index, self._scene.obstacles)
            self._dist.set_obstacles(osim.active_obstacle_geoms(self.index, self._scene.obstacles))
            self._motion = osim.MotionTable.from_set(self._scene.obstacles)
            self.model.site_pos[self.index.goal_site] = self._scene.goal
            self.generator._set_probe(self.index.probe_goal, "sphere",
                                      (self.generator.config.goal_margin,), self._scene.goal)
        for k, value in state["data"].items():
            getattr(self.data, k)[:] = value
        self.data.time = state["time"]
        if state["q_ref"] is not None:
            self.stepper.reset(state["q_ref"])
        if self._scene is not None:
            self._refresh()
