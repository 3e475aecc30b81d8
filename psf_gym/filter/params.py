"""Validation of the :class:`~psf_gym.filter.SafetyFilter` constructor arguments."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from psf_gym.errors import FilterError, UnknownOptionError
from psf_gym.filter.solvers import SOLVERS

FALLBACKS = ("auto", "brake", "relax")
TIME_DERIVATIVES = ("approaching", "full", "ignore")


class FilterParams(NamedTuple):
    """Validated, normalised filter parameters (arrays float64; alpha per movable sample)."""

    n: int
    num_samples: int
    movable_index: np.ndarray
    alpha: np.ndarray
    solver: str
    dt: float | None
    robustness: float
    clf_gain: float | None
    clf_penalty: float
    joint_alpha: float
    v_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    fallback: str
    time_derivative: str
    hessian_bound: float | None
    gradient_bound: float | None
    dhdt_lipschitz: float | None
    d2hdt2_bound: float
    speed_floor: float
    level: float = 0.0


def _positive(name: str, value, unit: str, allow_zero: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise FilterError(f"{name} must be a number [{unit}], got {value!r}") from exc
    ok = math.isfinite(x) and (x >= 0.0 if allow_zero else x > 0.0)
    if not ok:
        rel = ">= 0" if allow_zero else "> 0"
        raise FilterError(f"{name} must be a finite value {rel} [{unit}], got {value!r}")
    return x


def _optional(name: str, value, unit: str) -> float | None:
    return None if value is None else _positive(name, value, unit, allow_zero=True)


def _robot_vectors(robot) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    for attr in ("nq", "q_min", "q_max", "v_max", "kinematics"):
        if not hasattr(robot, attr):
            raise FilterError(f"robot must provide {attr!r} (see psf_gym.robot.RobotModel)")
    n = int(robot.nq)
    vecs = []
    for attr in ("q_min", "q_max", "v_max"):
        a = np.asarray(getattr(robot, attr), dtype=np.float64)
        if a.shape != (n,):
            raise FilterError(f"robot.{attr} must have shape ({n},), got {a.shape}")
        vecs.append(a)
    q_min, q_max, v_max = vecs
    if np.any(np.isnan(q_min) | np.isnan(q_max)) or np.any(q_min >= q_max):
        raise FilterError("robot joint limits must satisfy q_min < q_max for every joint")
    return n, q_min, q_max, v_max


def _samples(samples) -> tuple[int, np.ndarray]:
    for attr in ("points", "link", "movable"):
        if not hasattr(samples, attr):
            raise FilterError(f"samples must provide {attr!r} (see psf_gym.robot.SurfaceSamples)")
    pts = np.asarray(samples.points)
    N = pts.shape[0] if pts.ndim == 2 else -1
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise FilterError(f"samples.points must be a finite (N, 3) array, got shape {pts.shape}")
    link, movable = np.asarray(samples.link), np.asarray(samples.movable)
    if link.shape != (N,) or movable.shape != (N,):
        raise FilterError(f"samples.link and samples.movable must have shape ({N},), got "
                          f"{link.shape} and {movable.shape}")
    if movable.dtype != np.bool_:
        raise FilterError(f"samples.movable must be a bool array, got dtype {movable.dtype}")
    index = np.flatnonzero(movable)
    if index.size == 0:
        raise FilterError("samples has no movable sample: there is nothing to filter")
    return N, index


def validate(robot, samples, alpha, solver, dt, robustness, clf_gain, clf_penalty,
             joint_limit_alpha, v_max, fallback, time_derivative, hessian_bound,
             gradient_bound, dhdt_lipschitz, d2hdt2_bound=0.0, speed_floor=1.0,
             level=0.0) -> FilterParams:
    """Check every constructor argument; raise a :class:`FilterError` naming the bad one."""
    if solver not in SOLVERS:
        raise UnknownOptionError("solver", solver, tuple(SOLVERS))
    if fallback not in FALLBACKS:
        raise UnknownOptionError("fallback", fallback, FALLBACKS)
    if time_derivative not in TIME_DERIVATIVES:
        raise UnknownOptionError("time_derivative", time_derivative, TIME_DERIVATIVES)
    n, q_min, q_max, robot_vmax = _robot_vectors(robot)
    N, index = _samples(samples)
    a = np.asarray(alpha, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(N, float(a))
    if a.shape != (N,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise FilterError(f"alpha must be a finite value > 0 [1/s] or ({N},) such values, "
                          f"got {alpha!r}")
    dt_ = None if dt is None else _positive("dt", dt, "s")
    if dt_ is not None and float(a.max()) * dt_ > 1.0 + 1e-12:
        raise FilterError(f"alpha·dt must be <= 1 for the sampled-data guarantee; got "
                          f"alpha = {float(a.max())} 1/s with dt = {dt_} s")
    if joint_limit_alpha is None:
        joint_alpha = 1.0 / dt_ if dt_ is not None else float(a.max())
    else:
        joint_alpha = _positive("joint_limit_alpha", joint_limit_alpha, "1/s")
        if dt_ is not None and joint_alpha * dt_ > 1.0 + 1e-12:
            raise FilterError(f"joint_limit_alpha·dt must be <= 1; got {joint_alpha} 1/s "
                              f"with dt = {dt_} s")
    vm = robot_vmax if v_max is None else np.asarray(v_max, dtype=np.float64)
    if vm.ndim == 0:
        vm = np.full(n, float(vm))
    if vm.shape != (n,) or not np.all(np.isfinite(vm)) or np.any(vm <= 0):
        raise FilterError(f"v_max must be a finite value > 0 [rad/s] or ({n},) such values, "
                          f"got {v_max!r}")
    floor = _positive("speed_floor", speed_floor, "fraction of v_max")
    if floor > 1.0:
        raise FilterError(f"speed_floor must be in (0, 1], got {speed_floor!r}")
    gain = None if clf_gain is None else _positive("clf_gain", clf_gain, "1/s")
    if gain is not None and not (hasattr(robot, "ee_position") and hasattr(robot, "ee_jacobian")):
        raise FilterError("clf_gain needs a robot with ee_position(q) and ee_jacobian(q)")
    return FilterParams(
        n, N, index, a[index].copy(), solver, dt_,
        _positive("robustness", robustness, "ε₀", allow_zero=True), gain,
        _positive("clf_penalty", clf_penalty, "-"), joint_alpha, vm, q_min, q_max,
        fallback, time_derivative, _optional("hessian_bound", hessian_bound, "h/m²"),
        _optional("gradient_bound", gradient_bound, "h/m"),
        _optional("dhdt_lipschitz", dhdt_lipschitz, "h/(m s)"),
        _positive("d2hdt2_bound", d2hdt2_bound, "h/s²", allow_zero=True), floor,
        _positive("level", level, "h units", allow_zero=True))
