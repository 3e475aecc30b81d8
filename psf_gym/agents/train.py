"""``psf-gym train``: stable-baselines3 PPO/SAC/TD3 with the PSF filter on or off.

Writes, under ``cfg.out``: ``config.json`` (the exact :class:`TrainConfig`, the resolved
hyperparameters, the spaces and, once done, the wall time and throughput), ``tb/``
(TensorBoard + CSV logs, including the ``safety/*`` metrics of
:class:`~psf_gym.agents.callbacks.SafetyMetricsCallback`), ``checkpoints/`` and ``model.zip``.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import psf_gym
from psf_gym.agents.config import TrainConfig, to_dict
from psf_gym.agents.make_env import check_env_id, make_vec_env


class TrainResult(NamedTuple):
    """What :func:`train` produced."""

    model_path: Path
    config_path: Path
    wall_time: float  # [s]
    steps_per_second: float


def algo_class(name: str) -> type:
    """The stable-baselines3 class of ``ppo``, ``sac`` or ``td3``."""
    from stable_baselines3 import PPO, SAC, TD3

    return {"ppo": PPO, "sac": SAC, "td3": TD3}[name]


def hyperparameters(cfg: TrainConfig) -> dict[str, Any]:
    """Resolved constructor arguments for the algorithm (CLI overrides win).

    SAC/TD3 use the usual continuous-control settings with a shorter horizon (γ = 0.98: an
    episode is a few seconds at 100 Hz); ``learning_starts`` shrinks for tiny budgets so
    smoke tests learn at all. PPO's rollout is clamped to the budget for the same reason.
    """
    ts, n = cfg.timesteps, cfg.n_envs
    hp: dict[str, Any] = {"policy_kwargs": {"net_arch": list(cfg.net_arch)}}
    if cfg.algo == "ppo":
        # Multiples of the minibatch (128) avoid SB3's truncated-minibatch warning.
        n_steps = cfg.n_steps or int(min(1024, max(ts // n // 128, 1) * 128))
        hp.update(
            learning_rate=cfg.learning_rate or 3e-4,
            n_steps=n_steps,
            batch_size=cfg.batch_size or int(min(128, n_steps * n)),
            n_epochs=10,
            gamma=cfg.gamma or 0.99,
            gae_lambda=0.95,
            clip_range=0.2,
            ent_coef=0.0,
        )
        hp["policy_kwargs"]["log_std_init"] = -0.5
    else:
        hp.update(
            learning_rate=cfg.learning_rate or (3e-4 if cfg.algo == "sac" else 1e-3),
            buffer_size=cfg.buffer_size or int(min(300_000, max(ts, 1_000))),
            batch_size=cfg.batch_size or 256,
            learning_starts=(
                cfg.learning_starts if cfg.learning_starts is not None else min(5_000, ts // 10)
            ),
            gamma=cfg.gamma or 0.98,
            tau=0.005,
            train_freq=cfg.train_freq or 1,
            gradient_steps=cfg.gradient_steps or 1,
        )
        if cfg.target_entropy is not None:
            hp["target_entropy"] = float(cfg.target_entropy)
        if cfg.her:
            hp["replay_buffer_kwargs"] = {"n_sampled_goal": cfg.her_goals,
                                          "goal_selection_strategy": "future"}
    return hp


def train_env_kwargs(cfg: TrainConfig) -> dict[str, Any] | None:
    """``gym.make`` keyword arguments of the training envs (None: the registered defaults)."""
    kwargs: dict[str, Any] = {}
    if cfg.control_dt is not None:
        kwargs["control_dt"] = cfg.control_dt
    if not cfg.terminate_on_success:
        kwargs["terminate_on_success"] = False
    if cfg.success_bonus is not None:
        kwargs["success_bonus"] = cfg.success_bonus
    if cfg.her:  # relabeled rewards must be a function of the goals alone
        kwargs["action_penalty"] = 0.0
    return kwargs or None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")


def train(cfg: TrainConfig) -> TrainResult:
    """Train a policy as configured and save it; see the module docstring for the files.

    Raises:
        UnknownOptionError: Unknown env id (checked before anything is built).
    """
    check_env_id(cfg.env, cfg.filter)  # before the slow torch/SB3 imports
    import torch
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.noise import NormalActionNoise

    from psf_gym.agents.callbacks import SafetyMetricsCallback, WallClockBudget

    torch.set_num_threads(cfg.torch_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    wrapper_kwargs = None
    if cfg.filter != "none":
        wrapper_kwargs = {"eps": cfg.eps, "resolution": cfg.resolution}
        if cfg.intervention_penalty:
            wrapper_kwargs["intervention_penalty"] = cfg.intervention_penalty
    venv = make_vec_env(
        cfg.env, cfg.n_envs, filter=cfg.filter, seed=cfg.seed, vec_env=cfg.vec_env,
        max_episode_steps=cfg.max_episode_steps, wrapper_kwargs=wrapper_kwargs,
        action_space=cfg.action_space, goal_observation=cfg.her,
        env_kwargs=train_env_kwargs(cfg),
    )
    try:
        hp = hyperparameters(cfg)
        kwargs = copy.deepcopy(hp)  # SB3 adds keys to policy_kwargs in place
        if cfg.algo == "td3":
            dim = int(np.prod(venv.action_space.shape))
            kwargs["action_noise"] = NormalActionNoise(np.zeros(dim), 0.1 * np.ones(dim))
        if cfg.her:
            from stable_baselines3 import HerReplayBuffer

            kwargs["replay_buffer_class"] = HerReplayBuffer
        policy = "MultiInputPolicy" if cfg.her else "MlpPolicy"
        model = algo_class(cfg.algo)(
            policy, venv, seed=cfg.seed, device=cfg.device, verbose=cfg.verbose, **kwargs
        )
        formats = ["csv", "tensorboard"] + (["stdout"] if cfg.verbose else [])
        model.set_logger(configure(str(out / "tb"), formats))
        meta = {
            "command": "train",
            "psf_gym_version": psf_gym.__version__,
            "config": to_dict(cfg),
            "hyperparameters": hp,
            "observation_space": repr(venv.observation_space),
            "action_space": repr(venv.action_space),
        }
        config_path = out / "config.json"
        _write_json(config_path, meta)
        save_freq = max(cfg.checkpoint_freq // cfg.n_envs, 1)
        callbacks = CallbackList(
            [
                CheckpointCallback(save_freq, str(out / "checkpoints"), name_prefix="model"),
                SafetyMetricsCallback(),
            ]
            + ([WallClockBudget(cfg.max_minutes * 60.0)] if cfg.max_minutes else [])
        )
        start = time.perf_counter()
        try:
            model.learn(cfg.timesteps, callback=callbacks, progress_bar=cfg.progress_bar)
        except KeyboardInterrupt:
            model.save(out / "model_interrupted.zip")
            raise
        wall = time.perf_counter() - start
        model_path = out / "model.zip"
        model.save(model_path)
        meta["result"] = {
            "timesteps": int(model.num_timesteps),
            "wall_time_s": wall,
            "steps_per_second": model.num_timesteps / max(wall, 1e-9),
            "stopped_by_time_budget": bool(
                cfg.max_minutes and model.num_timesteps < cfg.timesteps
            ),
            "model": str(model_path),
        }
        _write_json(config_path, meta)
    finally:
        venv.close()
    return TrainResult(model_path, config_path, wall, meta["result"]["steps_per_second"])
