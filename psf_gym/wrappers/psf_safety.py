"""``PSFSafetyWrapper``: filter every action so the whole robot body stays collision-free.

The only place where a Gymnasium environment meets the psf-gym core. On ``reset`` it samples
the robot surface, builds the buffered occupancy and solves the PSF cold; on every ``step``
it rebuilds the PSF for moving obstacles (warm start, ∂h/∂t from successive solves), filters
the policy's joint velocity with :class:`~psf_gym.filter.SafetyFilter` and steps the
environment with the safe action.

Guarantee chain (see the README): samples' certified coverage radius ``r`` + obstacle motion
over one control period + the field's interpolation margin are added to every obstacle, so a
sample with ``h > 0`` keeps its ε-ball — hence the continuous body — out of every obstacle;
the filter's sampled-data condition keeps ``h > 0`` over the whole control period.
"""

from __future__ import annotations

import math
import time
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from psf_gym.errors import InvalidInputError, InvalidParameterError, UnknownOptionError
from psf_gym.filter import SafetyFilter
from psf_gym.grid import VoxelGrid
from psf_gym.interior import INTERIOR_LAYERS
from psf_gym.pipeline import PSFPipeline

OCCUPANCY_SOURCES = ("geometry", "depth")
INVALID_ACTION_POLICIES = ("raise", "brake")
#: Default ``level`` h₀ of the filter in scenes with moving obstacles (see ``filter_kwargs``).
MOVING_LEVEL = 0.015
#: Default warm Poisson tolerance among moving obstacles. 3e-3 takes 1 warm cycle per step
#: instead of 1e-4's 2 (the step 1.34x faster at 100³ in ``benchmarks/bench_wrapper.py``; h
#: within 3.5e-4 of max h of a tight solve); 48 paired 300-step episodes of the moving-scene
#: suite at the 2 cm default (``benchmarks/safety_suite.py --warm-tol``) gave the same
#: collisions (none), fallback steps (2509 against 2510) and smallest true distance (to
#: 0.1 mm) at both tolerances.
WARM_TOL = 3e-3


def _status_name(status: Any) -> str:
    return str(getattr(status, "value", status))


class PSFSafetyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Full-body PSF safety filter around a psf-gym (or adapted robosuite) environment.

    Args:
        env: Environment whose ``unwrapped`` exposes ``robot``, ``joint_positions()``,
            ``max_joint_velocity`` (n,) [rad/s], ``control_dt`` [s], ``workspace``,
            ``obstacle_shapes()`` and/or ``depth_point_cloud()``, and ``time`` [s].
        eps: Surface sampling resolution ε [m].
        resolution: Voxel size of the PSF grid [m].
        alpha: CBF class-K gain α [1/s].
        solver: QP backend, ``"daqp"`` or ``"osqp"``.
        occupancy: ``"geometry"`` (analytic shapes, exact inflation) or ``"depth"``
            (simulated depth point cloud, distance-transform buffer).
        enabled: If False the action passes through unchanged, but h is still computed and
            logged, so the same evaluation runs with the filter on and off.
        intervention_penalty: λ; the reward is reduced by λ‖a_safe − a_nom‖².
        on_invalid_action: ``"raise"`` (default) on a NaN/inf action, or ``"brake"``.
        robustness: ISSf coefficient ε₀ of the filter (0 = off).
        border: Which workspace faces are obstacles (bool or 6 bools -x,+x,-y,+y,-z,+z).
        poisson_method: Method of the cold solve.
        exclude_links: Links whose samples are not constraints besides the base. ``None``
            means ``("fr3_link1",)`` for the FR3: link 1 only turns about the vertical base
            axis, so it can neither change its height above the table nor leave the base
            keep-out cylinder that the scenes keep obstacles out of (the region no control
            can evade, paper §IV.C). Its samples would otherwise sit inside the table's
            buffer forever and freeze the arm.
        filter_kwargs: Further keyword arguments of :class:`~psf_gym.filter.SafetyFilter`.
            In scenes with moving obstacles ``level`` defaults to :data:`MOVING_LEVEL`: the
            filter keeps h ≥ h₀ instead of h ≥ 0, because near h = 0 the C¹ field flattens
            (|∇h| → 0) and no velocity can outrun an approaching obstacle with a certified
            sampled-data margin; at h₀ an escape still exists.
        warm_tol: Relative residual of the per-step warm Poisson update in scenes with
            moving obstacles, default :data:`WARM_TOL` (see
            :class:`~psf_gym.pipeline.PSFPipeline`: no certificate depends on it; looser is
            faster and changes the field slightly).
    """

    def __init__(
        self,
        env: gym.Env,
        eps: float = 0.1,
        resolution: float = 0.02,
        alpha: float = 50.0,
        solver: str = "daqp",
        occupancy: str = "geometry",
        enabled: bool = True,
        intervention_penalty: float = 0.0,
        on_invalid_action: str = "raise",
        robustness: float = 0.0,
        border: bool | tuple[bool, ...] = True,
        poisson_method: str = "multigrid",
        exclude_links: tuple[str, ...] | None = None,
        filter_kwargs: dict | None = None,
        warm_tol: float = WARM_TOL,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, eps=eps, resolution=resolution, alpha=alpha, solver=solver,
            occupancy=occupancy, enabled=enabled, intervention_penalty=intervention_penalty,
            on_invalid_action=on_invalid_action, robustness=robustness, border=border,
            poisson_method=poisson_method, exclude_links=exclude_links,
            filter_kwargs=filter_kwargs, warm_tol=warm_tol,
        )
        gym.Wrapper.__init__(self, env)
        if occupancy not in OCCUPANCY_SOURCES:
            raise UnknownOptionError("occupancy", occupancy, OCCUPANCY_SOURCES)
        if on_invalid_action not in INVALID_ACTION_POLICIES:
            raise UnknownOptionError(
                "on_invalid_action", on_invalid_action, INVALID_ACTION_POLICIES
            )
        for name, value in (("eps", eps), ("resolution", resolution)):
            if not np.isfinite(value) or value <= 0:
                raise InvalidParameterError(f"{name} must be a finite value > 0 [m], got {value}")
        if not np.isfinite(intervention_penalty) or intervention_penalty < 0:
            raise InvalidParameterError(
                f"intervention_penalty must be >= 0, got {intervention_penalty}"
            )
        base = env.unwrapped
        self.eps, self.resolution = float(eps), float(resolution)
        self.occupancy, self.enabled = occupancy, bool(enabled)
        self.intervention_penalty = float(intervention_penalty)
        self.on_invalid_action = on_invalid_action
        self.robot = base.robot
        self.samples = self._constrained_samples(self.robot.sample_surface(self.eps), exclude_links)
        lower, upper = (np.asarray(b, dtype=np.float64) for b in base.workspace)
        shape = tuple(round(x) for x in (upper - lower) / self.resolution)
        self.grid = VoxelGrid(lower, upper, shape)
        self.dt = float(base.control_dt)
        self.moving = bool(getattr(base, "has_moving_obstacles", False))
        speed = float(getattr(base, "obstacle_speed_bound", 0.0)) if self.moving else 0.0
        self.obstacle_speed = speed
        # Obstacles may move by speed·dt before the next rebuild: add it to the clearance.
        self.motion_allowance = speed * self.dt
        # Moving obstacles can push samples into the buffer: grade the interior so that
        # ∇h there points back out (see psf_gym.interior).
        self.pipeline = PSFPipeline(
            self.grid, self.samples.coverage_radius, border=border, method=poisson_method,
            interior_layers=INTERIOR_LAYERS if self.moving else 0, warm_tol=warm_tol,
        )
        self.v_max = np.minimum(
            np.asarray(base.max_joint_velocity, dtype=np.float64), np.asarray(self.robot.v_max)
        )
        fkw = dict(filter_kwargs or {})
        if self.moving:
            fkw.setdefault("level", MOVING_LEVEL)
        self.safety_filter = SafetyFilter(
            self.robot, self.samples, alpha=alpha, solver=solver, dt=self.dt,
            robustness=robustness, v_max=self.v_max, **fkw,
        )
        self._last_times = None
        self._action_scale = np.asarray(base.max_joint_velocity, dtype=np.float64).copy()
        self._base = base  # ``unwrapped`` walks the wrapper chain on every access

    def _constrained_samples(self, samples, exclude_links):
        names = list(self.robot.link_names)
        if exclude_links is None:
            exclude_links = ("fr3_link1",) if "fr3_link1" in names else ()
        unknown = [n for n in exclude_links if n not in names]
        if unknown:
            raise InvalidParameterError(
                f"exclude_links {unknown} are not links of the robot; valid: {names}"
            )
        excluded = np.isin(samples.link, [names.index(n) for n in exclude_links])
        return samples._replace(movable=samples.movable & ~excluded)

    @property
    def psf(self):
        """The current :class:`~psf_gym.field.SafetyFunction`."""
        return self.pipeline.psf

    def _obstacle_data(self):
        base = self._base
        if self.occupancy == "geometry":
            return base.obstacle_shapes()
        return base.depth_point_cloud()

    def _rebuild(self) -> None:
        base = self._base
        self._last_times = self.pipeline.build(
            self.occupancy, self._obstacle_data(), t=float(base.time), extra=self.motion_allowance
        )
        # Moving obstacles: the filter expects h to fall as fast as a boundary closing in
        # at the scene's speed bound can make it, not only as fast as the last solve showed.
        self.pipeline.psf.boundary_speed = self.obstacle_speed

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.pipeline.reset()
        self._rebuild()
        info = dict(info)
        q = self.env.unwrapped.joint_positions()
        h = self.psf.evaluate(self.robot.positions(q, self.samples))[0]
        info["psf"] = {"h_min": float(np.min(h[self.samples.movable])), "h": h}
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        t_start = time.perf_counter()
        base = self._base
        a_nom = np.array(action, dtype=np.float64, copy=True).reshape(-1)
        if a_nom.shape != self.v_max.shape:
            raise InvalidInputError(
                f"action must have shape {self.v_max.shape}, got {np.shape(action)}"
            )
        invalid = not math.isfinite(float(a_nom.sum()))  # one NaN/inf makes the sum non-finite
        if invalid and self.on_invalid_action == "raise":
            raise InvalidInputError(
                "action contains NaN or inf (a diverged policy?); pass "
                "on_invalid_action='brake' to brake instead"
            )
        now = float(base.time)
        psf = self.pipeline.psf
        rebuilt = self.moving and now > psf.t
        if rebuilt:
            self._rebuild()
            psf = self.pipeline.psf
        times = self._last_times
        poisson_ms = times.poisson + times.field if rebuilt else 0.0
        occ_ms = times.occupancy if rebuilt else 0.0
        buf_ms = times.buffer if rebuilt else 0.0
        scale = self._action_scale
        # nan_to_num maps ±inf to ±max float, which the clip then saturates
        a_clip = np.minimum(np.maximum(np.nan_to_num(a_nom, nan=0.0) if invalid else a_nom,
                                       -1.0), 1.0)
        v_nom = a_clip * scale
        q = np.asarray(base.joint_positions(), dtype=np.float64)
        result = self.safety_filter.filter(q, v_nom, psf, t=now)
        status = _status_name(result.status)
        if invalid:
            v_safe, status = np.zeros_like(v_nom), "invalid_action_brake"
        elif self.enabled:
            v_safe = result.v
        else:
            v_safe = v_nom
        a_safe = np.minimum(np.maximum(v_safe / scale, -1.0), 1.0)
        total_ms = (time.perf_counter() - t_start) * 1e3
        obs, reward, terminated, truncated, info = self.env.step(a_safe.astype(np.float32))
        info = dict(info)
        diff = a_safe - a_clip
        dv = v_safe - v_nom
        intervention = math.sqrt(float(dv @ dv))
        info["reward_raw"] = float(reward)
        reward = float(reward) - self.intervention_penalty * float(diff @ diff)
        info["psf"] = {
            "h_min": float(result.h_min),
            "h": np.asarray(result.h),
            "intervened": bool(intervention > 1e-9),
            "intervention": intervention,
            "qp_status": status,
            "enabled": self.enabled,
            "action_nominal": a_nom.astype(np.float32),
            "action_safe": a_safe.astype(np.float32),
            "time_ms": {
                "occupancy": occ_ms,
                "buffer": buf_ms,
                "poisson": poisson_ms,
                "qp": float(result.solve_time) * 1e3,
                "total": total_ms,
            },
        }
        return obs, reward, terminated, truncated, info
