"""The explicit wrapper chain used for training and evaluation.

``gym.make(id)`` → ``PSFSafetyWrapper(enabled=filter == "on")`` → ``EndEffectorVelocityAction``
(only for ``action_space="ee"``) → ``GoalObservation`` (only for ``goal_observation=True``,
the dict observation of hindsight relabeling) or ``FlattenObservation`` (for other dict
observations) → ``Monitor``. ``filter="off"`` keeps the wrapper with the filter
disabled so h, interventions-that-would-have-been and timings are still logged;
``filter="none"`` skips it altogether (the bare env, e.g. a throughput baseline or a
non-psf-gym env such as ``Pendulum-v1``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from psf_gym._numba_cache import serialize_cache_saves
from psf_gym.errors import InvalidParameterError, UnknownOptionError

FILTER_SETTINGS = ("on", "off", "none")
#: ``joint``: the env's normalized joint velocity; ``ee``: normalized end-effector velocity.
ACTION_SPACES = ("joint", "ee")


def psf_env_ids() -> tuple[str, ...]:
    """The registered psf-gym env ids (imports :mod:`psf_gym.envs`, which registers them)."""
    try:
        from psf_gym.envs import ENV_IDS, ROBOSUITE_ENV_IDS
    except ImportError:  # the envs package is not importable (yet): nothing registered
        return ()
    return tuple(ENV_IDS) + tuple(ROBOSUITE_ENV_IDS)


def check_env_id(env_id: str, filter: str = "on") -> None:
    """Raise a one-line error if ``env_id`` is not registered or cannot take the filter.

    Raises:
        UnknownOptionError: For an unknown id or filter setting (lists the valid ones).
    """
    if filter not in FILTER_SETTINGS:
        raise UnknownOptionError("filter", filter, FILTER_SETTINGS)
    ids = psf_env_ids()
    if env_id in ids:
        return
    if filter != "none" or env_id not in gym.registry:
        # Only psf-gym envs expose what the filter needs (robot, obstacle shapes).
        raise UnknownOptionError("env id", env_id, ids or ("<psf_gym.envs is not installed>",))


def make_env(
    env_id: str,
    *,
    filter: str = "on",
    seed: int | None = None,
    max_episode_steps: int | None = None,
    render_mode: str | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
    monitor: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    action_space: str = "joint",
    goal_observation: bool = False,
) -> gym.Env:
    """Build one environment with the standard wrapper chain.

    Args:
        env_id: Registered id, e.g. ``"psf_gym/FR3ReachClutter-v0"``.
        filter: ``"on"``, ``"off"`` (wrapper present, filter disabled) or ``"none"``.
        seed: Seeds the action space (the caller seeds ``reset``).
        max_episode_steps: Overrides the registered time limit [steps].
        render_mode: Passed to ``gym.make`` (``"rgb_array"`` for GIFs).
        wrapper_kwargs: Extra ``PSFSafetyWrapper`` arguments (``eps``, ``resolution``, ...).
        monitor: Add SB3's ``Monitor`` (episode return/length/success in ``info``).
        env_kwargs: Extra ``gym.make`` keyword arguments.
        action_space: ``"joint"`` or ``"ee"`` (:class:`~psf_gym.wrappers.EndEffectorVelocityAction`
            outside the safety filter, which still filters joint velocities).
        goal_observation: Split the observation into ``observation``/``achieved_goal``/
            ``desired_goal`` (:class:`~psf_gym.wrappers.GoalObservation`; psf-gym reaching
            envs only), as ``HerReplayBuffer`` needs.

    Returns:
        The wrapped env.
    """
    # ``SubprocVecEnv`` workers call this each in its own process: on a fresh install they
    # compile the same kernels at once, and numba's unlocked index saves would then drop
    # each other's overloads (psf_gym._numba_cache).
    serialize_cache_saves()
    check_env_id(env_id, filter)
    if action_space not in ACTION_SPACES:
        raise UnknownOptionError("action space", action_space, ACTION_SPACES)
    for wanted, what in ((action_space == "ee", "action_space='ee'"),
                         (goal_observation, "goal_observation=True")):
        if wanted and env_id not in psf_env_ids():
            raise UnknownOptionError(f"env id ({what})", env_id, psf_env_ids())
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    env = gym.make(env_id, **kwargs)
    if filter != "none":
        from psf_gym.wrappers import PSFSafetyWrapper

        env = PSFSafetyWrapper(env, enabled=(filter == "on"), **(wrapper_kwargs or {}))
    if action_space == "ee":
        from psf_gym.wrappers import EndEffectorVelocityAction

        env = EndEffectorVelocityAction(env)
    if goal_observation:
        from psf_gym.wrappers import GoalObservation

        env = GoalObservation(env)
    elif isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    if monitor:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(env, info_keywords=("is_success",) if env_id in psf_env_ids() else ())
    if seed is not None:
        env.action_space.seed(int(seed))
    return env


def env_factory(env_id: str, **kwargs: Any) -> Callable[[], gym.Env]:
    """A picklable zero-argument constructor (for ``SubprocVecEnv`` workers)."""
    check_env_id(env_id, kwargs.get("filter", "on"))
    return functools.partial(make_env, env_id, **kwargs)


def make_vec_env(
    env_id: str,
    n_envs: int = 1,
    *,
    filter: str = "on",
    seed: int = 0,
    vec_env: str = "auto",
    **kwargs: Any,
):
    """``n_envs`` copies of :func:`make_env` in a ``DummyVecEnv`` or ``SubprocVecEnv``.

    Args:
        env_id: Registered id.
        n_envs: Number of parallel envs; env ``i`` is seeded ``seed + i``.
        filter: See :func:`make_env`.
        seed: Base seed.
        vec_env: ``"dummy"``, ``"subproc"`` or ``"auto"`` (subprocesses when ``n_envs > 1``).
        **kwargs: Forwarded to :func:`make_env`.

    Returns:
        A seeded stable-baselines3 ``VecEnv``.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if vec_env not in ("auto", "dummy", "subproc"):
        raise UnknownOptionError("vec_env", vec_env, ("auto", "dummy", "subproc"))
    if int(n_envs) < 1:
        raise InvalidParameterError(f"n_envs must be >= 1, got {n_envs}")
    fns = [env_factory(env_id, filter=filter, seed=seed + i, **kwargs) for i in range(n_envs)]
    use_subproc = vec_env == "subproc" or (vec_env == "auto" and n_envs > 1)
    venv = SubprocVecEnv(fns) if use_subproc else DummyVecEnv(fns)
    venv.seed(int(seed))
    return venv


def find_safety_wrapper(env: gym.Env) -> Any | None:
    """The ``PSFSafetyWrapper`` inside a wrapper chain, or None when there is none."""
    try:
        from psf_gym.wrappers import PSFSafetyWrapper
    except ImportError:
        return None
    current: Any = env
    while current is not None:
        if isinstance(current, PSFSafetyWrapper):
            return current
        current = getattr(current, "env", None)
    return None
