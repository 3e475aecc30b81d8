"""Roll out one episode of a policy and record every step (h per sample, actions, timings).

A policy is anything with ``reset(env_unwrapped, rng)`` and ``__call__(obs, env_unwrapped)
-> action``: the scripted controllers of :mod:`psf_gym.controllers` as they are, and a
trained stable-baselines3 model through :class:`ModelPolicy` (load it with
:func:`load_model`, which checks it against the env's spaces).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from psf_gym.agents.make_env import find_safety_wrapper
from psf_gym.errors import InvalidInputError


class PSFSlice(NamedTuple):
    """A horizontal slice of the PSF at the episode's most critical step.

    Attributes:
        h: (nx, ny) values of h on the plane z = ``z``.
        extent: (x_min, x_max, y_min, y_max) [m] of the slice.
        z: Height of the plane [m] (that of the sample with the smallest h).
        points: (N, 3) world positions of the robot's samples at that step [m].
        values: (N,) h at those samples.
        movable: (N,) bool, False for base samples (never constraints).
        t: Time of the step [s].
    """

    h: np.ndarray
    extent: tuple[float, float, float, float]
    z: float
    points: np.ndarray
    values: np.ndarray
    movable: np.ndarray
    t: float


class EpisodeTrace(NamedTuple):
    """Everything recorded in one episode of ``T`` steps over ``N`` surface samples.

    ``h``, ``sample_link`` and ``psf_slice`` are None without a safety wrapper. End-effector
    velocities are ``J_ee(q) v`` [m/s] with v the nominal and the applied joint velocity.
    """

    mode: str
    seed: int
    t: np.ndarray  # (T,) [s]
    h: np.ndarray | None  # (T, N)
    h_min: np.ndarray  # (T,) smallest h over the movable samples (empty without a wrapper)
    intervened: np.ndarray  # (T,) bool
    intervention: np.ndarray  # (T,) ‖v_safe − v_nom‖
    qp_status: list[str]
    ee_vel_nominal: np.ndarray  # (T, 3) [m/s]
    ee_vel_safe: np.ndarray  # (T, 3) [m/s]
    min_distance: np.ndarray  # (T,) true signed distance [m]
    collision: np.ndarray  # (T,) bool
    cost: np.ndarray  # (T,)
    reward: np.ndarray  # (T,)
    filter_ms: np.ndarray  # (T,) total filter pipeline time [ms]
    success: bool  # is_success at some step
    final_success: bool  # is_success at the last step
    sample_link: np.ndarray | None  # (N,) link index per sample
    sample_movable: np.ndarray | None  # (N,) bool
    link_names: tuple[str, ...]
    psf_slice: PSFSlice | None


class ModelPolicy:
    """Adapts a stable-baselines3 model to the controller interface."""

    name = "model"

    def __init__(self, model: Any, deterministic: bool = True) -> None:
        self.model, self.deterministic = model, deterministic

    def reset(self, env: Any, rng: np.random.Generator) -> None:
        del env, rng  # the policy is Markov in the observation

    def __call__(self, obs: Any, env: Any) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float32)


def detect_algo(path: Path) -> str:
    """``ppo``/``sac``/``td3`` of a saved SB3 model, from the policy class stored in its zip."""
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{path} is not a stable-baselines3 model file") from exc
    module = str(data.get("policy_class", {}).get("__module__", ""))
    for algo in ("ppo", "sac", "td3"):
        if f".{algo}." in module:
            return algo
    # PPO's ActorCriticPolicy lives in common.policies: tell the algorithms by their fields.
    for algo, key in (("ppo", "clip_range"), ("td3", "target_policy_noise"),
                      ("sac", "target_entropy")):
        if key in data:
            return algo
    raise InvalidInputError(f"{path}: not a PPO, SAC or TD3 model (policy module {module!r})")


def _describe(space: Any) -> str:
    """One-line description of a Gymnasium space (its repr lists every bound)."""
    shape = getattr(space, "shape", None)
    return f"{type(space).__name__}(shape={shape}, dtype={getattr(space, 'dtype', None)})"


def _signature(space: Any) -> Any:
    """Type and shape of a space; for a ``Dict``, those of each named subspace."""
    sub = getattr(space, "spaces", None)
    if isinstance(sub, dict):
        return type(space), tuple((k, _signature(v)) for k, v in sorted(sub.items()))
    return type(space), getattr(space, "shape", None)


def load_model(path: str | Path, env: Any) -> Any:
    """Load a model saved by ``psf-gym train`` and check it fits ``env``.

    Raises:
        FileNotFoundError: No file at ``path``.
        InvalidInputError: Not an SB3 model, or its spaces differ from the env's.
    """
    from psf_gym.agents.train import algo_class

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    algo = detect_algo(path)
    # Evaluation needs the policy only: a replay buffer of one slot instead of the trained
    # one, and no HerReplayBuffer (which would insist on a training env at load time).
    custom = ({"replay_buffer_class": None, "replay_buffer_kwargs": {}, "buffer_size": 1}
              if algo != "ppo" else None)
    model = algo_class(algo).load(path, device="cpu", custom_objects=custom)
    for what in ("observation_space", "action_space"):
        want, have = getattr(model, what), getattr(env, what)
        if _signature(want) != _signature(have):
            raise InvalidInputError(
                f"model {path} does not match the env: its {what} is {_describe(want)}, "
                f"the env's is {_describe(have)}"
            )
    return model


def _critical_slice(wrapper: Any, unwrapped: Any, h: np.ndarray, t: float) -> PSFSlice:
    grid, samples = wrapper.grid, wrapper.samples
    points = np.asarray(unwrapped.robot.positions(unwrapped.joint_positions(), samples))
    movable = np.asarray(samples.movable, dtype=bool)
    masked = np.where(movable, h, np.inf)
    z = float(points[int(np.argmin(masked)), 2])
    k = int(np.clip(np.rint(grid.world_to_index(np.array([[0.0, 0.0, z]]))[0, 2]), 0,
                    grid.shape[2] - 1))
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    return PSFSlice(
        np.array(wrapper.psf.h[:, :, k], dtype=np.float64),
        (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])),
        z, points, np.asarray(h, dtype=np.float64), movable, t,
    )


def rollout_episode(env: Any, policy: Any, seed: int, mode: str = "on") -> EpisodeTrace:
    """Run one episode of ``policy`` in ``env`` (built by :func:`make_env`) and record it.

    Args:
        env: The wrapped env.
        policy: Controller-interface policy.
        seed: Reset seed; the policy's generator is seeded with it too.
        mode: Label stored in the trace (``"on"``/``"off"``).

    Returns:
        The :class:`EpisodeTrace`.
    """
    unwrapped = env.unwrapped
    wrapper = find_safety_wrapper(env)
    obs, _ = env.reset(seed=int(seed))
    policy.reset(unwrapped, np.random.default_rng(int(seed)))
    vmax = np.asarray(unwrapped.max_joint_velocity, dtype=np.float64)
    dt = float(unwrapped.control_dt)
    rows: dict[str, list] = {k: [] for k in (
        "h", "h_min", "intervened", "intervention", "qp_status", "ee_nom", "ee_safe",
        "min_distance", "collision", "cost", "reward", "filter_ms")}
    success, final, best, psf_slice = False, False, np.inf, None
    done = False
    while not done:
        q = np.asarray(unwrapped.joint_positions(), dtype=np.float64)
        action = policy(obs, unwrapped)
        obs, reward, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        psf = info.get("psf")
        a_nom = np.clip(np.asarray(psf["action_nominal"] if psf else action, np.float64), -1, 1)
        a_safe = np.asarray(psf["action_safe"] if psf else np.clip(action, -1, 1), np.float64)
        jac = unwrapped.robot.ee_jacobian(q)
        rows["ee_nom"].append(jac @ (a_nom * vmax))
        rows["ee_safe"].append(jac @ (a_safe * vmax))
        rows["min_distance"].append(float(info.get("min_distance", np.inf)))
        rows["collision"].append(bool(info.get("collision", False)))
        rows["cost"].append(float(info.get("cost", 0.0)))
        rows["reward"].append(float(reward))
        final = bool(info.get("is_success", False))
        success = success or final
        if psf is not None:
            h_min = float(psf["h_min"])
            rows["h"].append(np.asarray(psf["h"], dtype=np.float64))
            rows["h_min"].append(h_min)
            rows["intervened"].append(bool(psf["intervened"]))
            rows["intervention"].append(float(psf.get("intervention", 0.0)))
            rows["qp_status"].append(str(psf.get("qp_status", "")))
            rows["filter_ms"].append(float(psf["time_ms"]["total"]))
            if h_min < best and wrapper is not None:
                best = h_min
                psf_slice = _critical_slice(
                    wrapper, unwrapped, rows["h"][-1], len(rows["cost"]) * dt
                )
    steps = len(rows["cost"])
    have_psf = bool(rows["h"])
    samples = wrapper.samples if (wrapper is not None and have_psf) else None
    robot = unwrapped.robot
    return EpisodeTrace(
        mode=mode,
        seed=int(seed),
        t=dt * np.arange(1, steps + 1),
        h=np.stack(rows["h"]) if have_psf else None,
        h_min=np.asarray(rows["h_min"], dtype=np.float64),
        intervened=np.asarray(rows["intervened"], dtype=bool),
        intervention=np.asarray(rows["intervention"], dtype=np.float64),
        qp_status=rows["qp_status"],
        ee_vel_nominal=np.asarray(rows["ee_nom"]).reshape(steps, 3),
        ee_vel_safe=np.asarray(rows["ee_safe"]).reshape(steps, 3),
        min_distance=np.asarray(rows["min_distance"], dtype=np.float64),
        collision=np.asarray(rows["collision"], dtype=bool),
        cost=np.asarray(rows["cost"], dtype=np.float64),
        reward=np.asarray(rows["reward"], dtype=np.float64),
        filter_ms=np.asarray(rows["filter_ms"], dtype=np.float64),
        success=success,
        final_success=final,
        sample_link=None if samples is None else np.asarray(samples.link, dtype=int),
        sample_movable=None if samples is None else np.asarray(samples.movable, dtype=bool),
        link_names=tuple(getattr(robot, "link_names", ())),
        psf_slice=psf_slice,
    )
