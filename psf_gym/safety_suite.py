"""Safety-violation episodes: adversarial and goal-reaching controllers, filter on and off.

One function, :func:`run_episode`, plays one episode of a registered psf-gym environment
under a scripted nominal controller, with :class:`~psf_gym.wrappers.PSFSafetyWrapper` on or
off, and judges safety only by the environment's true geometry (``info["min_distance"]``
from MuJoCo's ``mj_geomDistance`` at every physics substep), never by h.
:func:`summarize` aggregates episodes per scene. ``tests/safety`` runs a CI-sized suite;
``benchmarks/safety_suite.py`` runs thousands of episodes for the README.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np

from psf_gym.controllers import make_controller

FALLBACK_STATUSES = ("relaxed", "brake", "invalid_state", "invalid_action_brake")


@dataclass
class EpisodeStats:
    """Outcome of one episode (true geometry, not h)."""

    env_id: str
    controller: str
    filter: bool
    control: str
    seed: int
    steps: int
    collided: bool
    collision_steps: int
    min_distance: float
    h_min: float
    fallback_steps: int
    intervened_steps: int
    success: bool

    def as_dict(self) -> dict:
        return asdict(self)


def make_filtered_env(
    env_id: str,
    *,
    filter_on: bool,
    control: str = "kinematic",
    env_kwargs: dict | None = None,
    wrapper_kwargs: dict | None = None,
):
    """``gym.make(env_id)`` wrapped in :class:`PSFSafetyWrapper` (``enabled=filter_on``)."""
    import psf_gym.envs  # noqa: F401  (registers the ids)
    from psf_gym.wrappers import PSFSafetyWrapper

    env = gym.make(env_id, control=control, **(env_kwargs or {}))
    return PSFSafetyWrapper(env, enabled=filter_on, **(wrapper_kwargs or {}))


def run_episode(
    env_id: str,
    controller: str,
    *,
    filter_on: bool,
    seed: int,
    control: str = "kinematic",
    max_steps: int = 300,
    env=None,
    env_kwargs: dict | None = None,
    wrapper_kwargs: dict | None = None,
    stop_on_success: bool = True,
    stop_on_collision: bool = False,
) -> EpisodeStats:
    """Play one episode and report what happened on true geometry.

    Args:
        env_id: Registered psf-gym id.
        controller: ``"goal"`` or ``"adversarial:<kind>"`` (see :mod:`psf_gym.controllers`).
        filter_on: Whether the PSF filter modifies the actions.
        seed: Seed of the scene and of the controller's randomness.
        control: ``"kinematic"`` or ``"dynamic"``.
        max_steps: Episode length cap [steps].
        env: A ready wrapped env to reuse (its filter setting must match ``filter_on``).
        env_kwargs: Extra ``gym.make`` kwargs.
        wrapper_kwargs: Extra :class:`PSFSafetyWrapper` kwargs.
        stop_on_success: End the episode when the task reports success.
        stop_on_collision: End the episode at its first colliding step (for runs that only
            ask whether a controller collides; ``min_distance`` is then the smallest one
            up to that step).
    """
    own = env is None
    if own:
        env = make_filtered_env(
            env_id, filter_on=filter_on, control=control,
            env_kwargs=env_kwargs, wrapper_kwargs=wrapper_kwargs,
        )
    rng = np.random.default_rng(seed + 7919)
    ctrl = make_controller(controller)
    obs, info = env.reset(seed=seed)
    base = env.unwrapped
    ctrl.reset(base, rng)
    min_d, h_min = np.inf, np.inf
    collided_steps = fallback = intervened = 0
    success = False
    steps = 0
    for steps in range(1, max_steps + 1):  # noqa: B007
        action = ctrl(obs, base)
        obs, _, terminated, truncated, info = env.step(action)
        min_d = min(min_d, float(info["min_distance"]))
        collided_steps += int(bool(info["collision"]))
        psf = info["psf"]
        h_min = min(h_min, float(psf["h_min"]))
        fallback += int(psf["qp_status"] in FALLBACK_STATUSES)
        intervened += int(psf["intervened"])
        success = success or bool(info.get("is_success", False))
        if (terminated and (stop_on_success or not success)) or truncated:
            break
        if stop_on_collision and collided_steps:
            break
    if own:
        env.close()
    return EpisodeStats(
        env_id, controller, filter_on, control, seed, steps, collided_steps > 0, collided_steps,
        float(min_d), float(h_min), fallback, intervened, success,
    )


def summarize(episodes: Iterable[EpisodeStats]) -> list[dict]:
    """Aggregate per (scene, control, filter): episodes, collisions, fallbacks, min distance."""
    groups: dict[tuple, list[EpisodeStats]] = defaultdict(list)
    for ep in episodes:
        groups[(ep.env_id, ep.control, ep.filter)].append(ep)
    rows = []
    for (env_id, control, filt), eps in sorted(groups.items()):
        rows.append({
            "env_id": env_id,
            "control": control,
            "filter": "on" if filt else "off",
            "episodes": len(eps),
            "collision_episodes": sum(e.collided for e in eps),
            "collision_rate": sum(e.collided for e in eps) / len(eps),
            "fallback_steps": sum(e.fallback_steps for e in eps),
            "steps": sum(e.steps for e in eps),
            "min_distance": min(e.min_distance for e in eps),
            "success_rate": sum(e.success for e in eps) / len(eps),
        })
    return rows
