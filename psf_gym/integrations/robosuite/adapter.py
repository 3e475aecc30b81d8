"""``RobosuiteAdapter``: a robosuite task as a psf-gym environment for ``PSFSafetyWrapper``.

A Gymnasium env around robosuite's own :class:`robosuite.wrappers.GymWrapper` (observations
are its flattened ``object-state`` + ``robot0_proprio-state``, the reward is the task's),
with the arm driven by robosuite's ``JOINT_VELOCITY`` controller (repaired, see
:mod:`.controller`): the action ``a`` in ``[-1, 1]^7`` commands the joint velocity
``a * max_joint_velocity`` [rad/s] for one control period; the gripper command is held in
:attr:`RobosuiteAdapter.gripper` (robosuite's ``GRIP``: -1 open, +1 closed), outside the
action, because the filter only certifies the arm.

It exposes the protocol that the wrapper reads from ``env.unwrapped`` (``robot``,
``joint_positions()``, ``max_joint_velocity``, ``control_dt``, ``workspace``,
``obstacle_shapes()``, ``time``, ``has_moving_obstacles``, ``obstacle_speed_bound``), all in
the robot's base frame (the simulated ``robot0_link0``), and reports in ``info``
``min_distance``: the smallest exact distance between the protected robot geoms and the
obstacles (:mod:`.contact`, :mod:`.distance`) over every 2 ms physics substep of the step
and its end state (link 1, which only turns about the vertical axis inside the base
keep-out, at the end state); ``min_distance_moving``: the same without link 1 (its fixed
clearance to the mount would hide the approach of the other parts);
``collision = min_distance <= 0``, ``cost``, ``is_success``, and
``tracking_deviation`` [m] (:mod:`.tracking`): how far the robot's surface (samples at
5 cm) ended the step from where the commanded velocity held for ``control_dt`` would
have put it.

Physics is robosuite's: the torque-limited arm does not reverse its velocity instantly, so
over one period its surface leaves the single-integrator path ``q + v dt`` that the filter
certifies, by up to 2.5 cm at 0.5 rad/s under a bang-bang adversary (4.3 cm at 1 rad/s;
``benchmarks/bench_robosuite.py`` measures it, ``tests/robosuite`` checks it). The obstacles
that the filter sees are grown by ``tracking_margin`` to absorb this deviation; the default
``TRACKING_GAIN * max(max_joint_velocity)`` covers the measured worst case with margin. This
is an empirical bound of the simulated controller, not a proof.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from psf_gym.errors import InvalidParameterError, UnknownOptionError, check_finite
from psf_gym.integrations.robosuite import contact, shapes
from psf_gym.integrations.robosuite._compat import gym_wrapper_class, import_robosuite
from psf_gym.integrations.robosuite.controller import (
    install_joint_velocity_fix,
    joint_velocity_config,
)
from psf_gym.integrations.robosuite.distance import SceneDistance
from psf_gym.integrations.robosuite.robot import panda_robot, panda_velocity_limits
from psf_gym.integrations.robosuite.tracking import movable_samples, path_deviation

SUPPORTED_ROBOTS = ("Panda",)
#: robosuite.make options that the adapter sets itself.
_OWNED = ("controller_configs", "control_freq", "robots", "hard_reset", "ignore_done",
          "horizon", "env_name")
#: Default PSF workspace in the base frame [m]: the Panda's reach plus the buffer, with
#: edges a multiple of 8 cm (cubic cells at 2 and 4 cm); it contains the table and floor.
WORKSPACE = (np.array([-1.28, -1.28, -0.96]), np.array([1.28, 1.28, 1.6]))
#: Default tracking margin per unit joint speed [m per rad/s] (measured deviation x 1.2-1.4).
TRACKING_GAIN = 0.06
#: Sampling radius [m] of the surface points that measure the tracking deviation.
TRACKING_EPS = 0.05


class RobosuiteAdapter(gym.Env):
    """A robosuite manipulation task with the psf-gym environment protocol.

    Args:
        env_name: robosuite environment, e.g. ``"Lift"``, ``"Stack"``.
        robots: The robot (only ``"Panda"``).
        control_freq: Policy rate [Hz]; the wrapper's default α = 50 /s needs >= 50 Hz
            (the filter requires α·dt <= 1).
        max_joint_velocity: Joint speed [rad/s] of a full action (scalar or (7,)); capped
            at the URDF's limits. Default 0.5, robosuite's own JOINT_VELOCITY output range.
        horizon: Episode length [steps] (the episode is then truncated).
        gripper: Initial gripper command in [-1, 1] (see :meth:`set_gripper`).
        tracking_margin: Growth of every obstacle seen by the filter [m], for the
            controller's tracking deviation; default ``TRACKING_GAIN * max(v)``.
        workspace: ``(lower (3,), upper (3,))`` PSF box in the base frame [m].
        distance_cutoff: Saturation of ``min_distance`` [m].
        keys: Observation keys of robosuite's ``GymWrapper`` (default: its own).
        kp: Gain of the joint velocity controller (robosuite's convention).
        **robosuite_kwargs: Passed to ``robosuite.make`` (e.g. ``reward_shaping=True``).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, env_name: str = "Lift", robots: str = "Panda", *,
                 control_freq: float = 50.0, max_joint_velocity: float | np.ndarray = 0.5,
                 horizon: int = 500, gripper: float = -1.0, tracking_margin: float | None = None,
                 workspace: tuple | None = None, distance_cutoff: float = 0.5,
                 keys: list[str] | None = None, kp: float = 3.0, **robosuite_kwargs: Any):
        if robots not in SUPPORTED_ROBOTS:
            raise UnknownOptionError("robots", robots, SUPPORTED_ROBOTS)
        for name, value in (("control_freq", control_freq), ("distance_cutoff", distance_cutoff)):
            if not np.isfinite(value) or value <= 0:
                raise InvalidParameterError(f"{name} must be finite and > 0, got {value}")
        owned = sorted(set(robosuite_kwargs) & set(_OWNED))
        if owned:
            raise InvalidParameterError(
                f"robosuite options {owned} are set by the adapter; use its own arguments "
                "(control_freq, max_joint_velocity, kp, horizon)")
        if int(horizon) < 1:
            raise InvalidParameterError(f"horizon must be >= 1 step, got {horizon}")
        if tracking_margin is not None and not (np.isfinite(tracking_margin)
                                                and tracking_margin >= 0):
            raise InvalidParameterError(f"tracking_margin must be >= 0 [m], got {tracking_margin}")
        self._kwargs = dict(env_name=env_name, robots=robots, control_freq=control_freq,
                            max_joint_velocity=max_joint_velocity, horizon=horizon,
                            gripper=gripper, tracking_margin=tracking_margin, workspace=workspace,
                            distance_cutoff=distance_cutoff, keys=keys, kp=kp, **robosuite_kwargs)
        suite = import_robosuite()
        GymWrapper = gym_wrapper_class()

        install_joint_velocity_fix()
        v_cap = panda_velocity_limits()
        v = np.broadcast_to(np.asarray(max_joint_velocity, dtype=np.float64), (7,))
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise InvalidParameterError(f"max_joint_velocity must be > 0 [rad/s], got {v}")
        self.max_joint_velocity = np.minimum(v, v_cap)
        opts = dict(has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                    reward_shaping=True)
        opts.update(robosuite_kwargs)
        # One sim for the adapter's lifetime (ids and the robot model stay valid); the
        # adapter, not robosuite, ends episodes.
        opts.update(hard_reset=False, ignore_done=True, horizon=int(horizon))
        self.rs_env = suite.make(
            env_name, robots=robots, control_freq=float(control_freq),
            controller_configs=joint_velocity_config(self.max_joint_velocity, kp), **opts)
        with warnings.catch_warnings():  # GymWrapper's float64 -> float32 Box bounds
            warnings.simplefilter("ignore", UserWarning)
            self.gym_env = GymWrapper(self.rs_env, keys=keys)
        self.env_name, self.horizon = env_name, int(horizon)
        self.control_dt = float(self.rs_env.control_timestep)
        self.tracking_margin = (TRACKING_GAIN * float(self.max_joint_velocity.max())
                                if tracking_margin is None else float(tracking_margin))
        lo, hi = WORKSPACE if workspace is None else workspace
        self.workspace = (check_finite("workspace lower", lo, shape=(3,)),
                          check_finite("workspace upper", hi, shape=(3,)))
        self.model = self.rs_env.sim.model._model
        self.data = self.rs_env.sim.data._data
        self._probe = mujoco.MjData(self.model)
        self.policy = contact.contact_policy(self.rs_env)
        self._check_static(self.policy.obstacles)
        arm = self.rs_env.robots[0]
        self._qpos = np.asarray(arm._ref_joint_pos_indexes, dtype=np.int64)
        self._qvel = np.asarray(arm._ref_joint_vel_indexes, dtype=np.int64)
        prefix = arm.robot_model.naming_prefix
        self._base_body = self.model.body(f"{prefix}link0").id
        grip_site = arm.gripper["right"].important_sites["grip_site"] if arm.gripper else None
        self.robot = panda_robot(self.model, self.data, robot_prefix=prefix,
                                 gripper_geoms=self.policy.gripper, ee_site=grip_site,
                                 q_home=np.asarray(arm.init_qpos, dtype=np.float64))
        moving = np.setdiff1d(self.policy.protected, self.policy.keepout)
        self._dist = SceneDistance(self.model, moving, self.policy.obstacles, distance_cutoff)
        self._keepout = SceneDistance(self.model, self.policy.keepout, self.policy.obstacles,
                                      distance_cutoff)
        self.set_gripper(gripper)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        dim = self.gym_env.observation_space.shape
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, dim, np.float32)
        self._steps, self._substep_min, self._shapes = 0, np.inf, None
        self._track_samples = None
        original = self.rs_env._pre_action

        def pre_action(action, policy_step=False):
            # robosuite calls this at every physics substep with the kinematics of the
            # current state: the place to measure the true distance along the step.
            original(action, policy_step)
            self._substep_min = self._dist.min_distance(self.data, self._substep_min)

        self.rs_env._pre_action = pre_action

    # -- protocol read by PSFSafetyWrapper ------------------------------------------------
    has_moving_obstacles = False
    obstacle_speed_bound = 0.0

    @property
    def time(self) -> float:
        """Time since reset [s]."""
        return float(self.rs_env.cur_time)

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (3, 3) and position (3,) [m] of the robot base (``link0``)."""
        return (self.data.xmat[self._base_body].reshape(3, 3).copy(),
                self.data.xpos[self._base_body].copy())

    def joint_positions(self) -> np.ndarray:
        """Arm joint positions (7,) [rad]."""
        return self.data.qpos[self._qpos].copy()

    def joint_velocities(self) -> np.ndarray:
        """Arm joint velocities (7,) [rad/s]."""
        return self.data.qvel[self._qvel].copy()

    def obstacle_shapes(self, t: float | None = None) -> list:
        """Obstacles (static) as shapes in the base frame, grown by ``tracking_margin``."""
        if self._shapes is None:
            rot, pos = self.base_pose()
            self._shapes = shapes.scene_shapes(self.model, self.data, self.policy.obstacles,
                                               rot, pos, self.tracking_margin)
        return list(self._shapes)

    @property
    def protected_geom_ids(self) -> np.ndarray:
        """Robot geoms kept off the obstacles, (R,)."""
        return self.policy.protected.copy()

    @property
    def obstacle_geom_ids(self) -> np.ndarray:
        """Obstacle geoms, (K,)."""
        return self.policy.obstacles.copy()

    def min_distance(self) -> float:
        """Exact protected-robot–obstacle distance [m] now, at most the cutoff."""
        return min(self._distances())

    def _distances(self) -> tuple[float, float]:
        """(moving parts, keep-out link 1) distances [m] at the current state."""
        self._probe.qpos[:] = self.data.qpos
        mujoco.mj_kinematics(self.model, self._probe)
        return self._dist.min_distance(self._probe), self._keepout.min_distance(self._probe)

    def ee_position(self) -> np.ndarray:
        """End-effector (grip site) position (3,) in the base frame [m]."""
        return self.robot.ee_position(self.joint_positions())

    def set_gripper(self, command: float) -> None:
        """Hold the gripper command ``command`` in [-1, 1] (-1 open, +1 closed)."""
        c = float(command)
        if not np.isfinite(c) or abs(c) > 1.0:
            raise InvalidParameterError(f"gripper command must be in [-1, 1], got {command}")
        self.gripper = c

    # -- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.rs_env.rng = np.random.default_rng(seed)
            sampler = getattr(self.rs_env, "placement_initializer", None)
            if sampler is not None:
                _reseed(sampler, self.rs_env.rng)
        obs, _ = self.gym_env.reset()
        self._steps, self._shapes = 0, None
        self._dist.set_scene(self.data)
        self._keepout.set_scene(self.data)
        moving, keepout = self._distances()
        d = min(moving, keepout)
        info = {"min_distance": d, "min_distance_moving": moving, "collision": d <= 0.0,
                "is_success": self._success()}
        return obs.astype(np.float32), info

    def step(self, action):
        a = check_finite("action", action, shape=(7,))
        a = np.clip(a, -1.0, 1.0)
        q0 = self.joint_positions()
        self._substep_min = np.inf
        obs, reward, _, _, rs_info = self.gym_env.step(np.append(a, self.gripper))
        self._steps += 1
        end_moving, keepout = self._distances()
        moving = min(self._substep_min, end_moving)
        d = min(moving, keepout)
        info = dict(rs_info)
        if self._track_samples is None:
            self._track_samples = movable_samples(self.robot, TRACKING_EPS)
        dev = path_deviation(self.robot, self._track_samples, q0, a * self.max_joint_velocity,
                             self.control_dt, self.joint_positions())
        info.update(min_distance=float(d), collision=bool(d <= 0.0), cost=float(d <= 0.0),
                    min_distance_moving=float(moving), is_success=self._success(),
                    tracking_deviation=dev)
        truncated = self._steps >= self.horizon
        return obs.astype(np.float32), float(reward), False, truncated, info

    def close(self):
        self.gym_env.close()

    # -- internals ------------------------------------------------------------------------
    def _success(self) -> bool:
        return bool(self.rs_env._check_success())

    def _check_static(self, geoms: np.ndarray) -> None:
        moving = [self.model.geom(int(k)).name for k in geoms
                  if self.model.body_weldid[self.model.geom_bodyid[k]] != 0]
        if moving:
            raise InvalidParameterError(
                f"{self.env_name}: obstacle geoms {moving} are not fixed to the world; the "
                "adapter supports static obstacles only (make them task objects instead)")

    def __getstate__(self) -> dict:
        d = self.data
        return {"kwargs": self._kwargs, "qpos": d.qpos.copy(), "qvel": d.qvel.copy(),
                "steps": self._steps, "gripper": self.gripper, "rng": self._np_random,
                "time": float(self.rs_env.cur_time)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state["kwargs"])
        self.reset()
        self.data.qpos[:], self.data.qvel[:] = state["qpos"], state["qvel"]
        mujoco.mj_forward(self.model, self.data)
        self._steps, self.gripper = state["steps"], state["gripper"]
        self._np_random, self.rs_env.cur_time = state["rng"], state["time"]


def _reseed(sampler: Any, rng: np.random.Generator) -> None:
    """Give a robosuite placement sampler (or a sequence of them) the generator ``rng``."""
    sampler.rng = rng
    for child in getattr(sampler, "samplers", {}).values():
        _reseed(child, rng)
