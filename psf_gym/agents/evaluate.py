"""``psf-gym evaluate``: a model or a scripted controller, filter on/off/both, and the table.

Every filter setting runs the same episode seeds (``seed``, ``seed+1``, ...), so "on" and
"off" are paired comparisons. ``results.json`` keys:

``psf_gym_version``, ``created`` (UTC ISO time), ``command`` ("evaluate"), ``config``
(the :class:`EvaluateConfig`), ``env``, ``policy`` ("model:<path>" or "controller:<name>"),
``summary``: {mode: :data:`SUMMARY_KEYS`}, ``episodes``: [{"mode", :data:`EPISODE_KEYS`}],
``plots``: [file names written next to results.json].

Summary keys (per mode): ``episodes``, ``steps``, ``success_rate`` (episodes with
``is_success`` at some step), ``final_success_rate`` (``is_success`` at the episode's last
step, the Gymnasium-Robotics convention), ``collision_episode_rate`` (episodes with any collision),
``collisions_per_episode`` (mean number of steps with a collision), ``cost_per_episode``
(mean summed ``info["cost"]``), ``min_true_distance_m`` (smallest true signed distance
over all steps, from MuJoCo), ``h_min`` (smallest h over all steps and samples),
``intervention_rate`` (fraction of steps the filter changed the action), ``filter_ms_median``
and ``filter_ms_p95`` (whole filter pipeline per step [ms]), ``return_mean``,
``qp_status_counts`` ({status: steps}). No value is ever NaN: a mode without a wrapper
reports ``null`` for the PSF figures.
"""

from __future__ import annotations

import datetime
import json
from collections import Counter
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import psf_gym
from psf_gym.agents.config import EvaluateConfig, to_dict
from psf_gym.agents.make_env import check_env_id, make_env
from psf_gym.agents.rollout import (
    EpisodeTrace,
    ModelPolicy,
    detect_algo,
    load_model,
    rollout_episode,
)

EPISODE_KEYS = (
    "seed", "steps", "success", "final_success", "collisions", "cost", "min_true_distance_m",
    "h_min", "intervention_rate", "filter_ms_median", "return",
)
SUMMARY_KEYS = (
    "episodes", "steps", "success_rate", "final_success_rate", "collision_episode_rate",
    "collisions_per_episode", "cost_per_episode", "min_true_distance_m", "h_min",
    "intervention_rate", "filter_ms_median", "filter_ms_p95", "return_mean", "qp_status_counts",
)
RESULT_KEYS = (
    "psf_gym_version", "created", "command", "config", "env", "policy", "summary", "episodes",
    "plots",
)


class EvaluationResult(NamedTuple):
    """Output of :func:`evaluate`: the parsed results.json and the raw traces."""

    results: dict[str, Any]
    traces: dict[str, list[EpisodeTrace]]
    path: Path


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def episode_summary(tr: EpisodeTrace) -> dict[str, Any]:
    """Per-episode figures (:data:`EPISODE_KEYS`) of one trace."""
    return {
        "seed": tr.seed,
        "steps": int(tr.t.size),
        "success": bool(tr.success),
        "final_success": bool(tr.final_success),
        "collisions": int(tr.collision.sum()),
        "cost": float(tr.cost.sum()),
        "min_true_distance_m": _finite_or_none(tr.min_distance.min(initial=np.inf)),
        "h_min": _finite_or_none(tr.h_min.min(initial=np.inf)),
        "intervention_rate": float(tr.intervened.mean()) if tr.intervened.size else None,
        "filter_ms_median": float(np.median(tr.filter_ms)) if tr.filter_ms.size else None,
        "return": float(tr.reward.sum()),
    }


def mode_summary(traces: list[EpisodeTrace]) -> dict[str, Any]:
    """Aggregate figures (:data:`SUMMARY_KEYS`) over the episodes of one filter setting."""
    ms = np.concatenate([t.filter_ms for t in traces])
    interv = np.concatenate([t.intervened for t in traces])
    h_min = min((t.h_min.min(initial=np.inf) for t in traces), default=np.inf)
    dist = min((t.min_distance.min(initial=np.inf) for t in traces), default=np.inf)
    return {
        "episodes": len(traces),
        "steps": int(sum(t.t.size for t in traces)),
        "success_rate": float(np.mean([t.success for t in traces])),
        "final_success_rate": float(np.mean([t.final_success for t in traces])),
        "collision_episode_rate": float(np.mean([t.collision.any() for t in traces])),
        "collisions_per_episode": float(np.mean([t.collision.sum() for t in traces])),
        "cost_per_episode": float(np.mean([t.cost.sum() for t in traces])),
        "min_true_distance_m": _finite_or_none(dist),
        "h_min": _finite_or_none(h_min),
        "intervention_rate": float(interv.mean()) if interv.size else None,
        "filter_ms_median": float(np.median(ms)) if ms.size else None,
        "filter_ms_p95": float(np.percentile(ms, 95)) if ms.size else None,
        "return_mean": float(np.mean([t.reward.sum() for t in traces])),
        "qp_status_counts": dict(Counter(s for t in traces for s in t.qp_status)),
    }


def _policy(cfg: EvaluateConfig, env: Any) -> tuple[Any, str]:
    if cfg.model is not None:
        model = load_model(cfg.model, env)
        return ModelPolicy(model, deterministic=not cfg.stochastic), f"model:{cfg.model}"
    from psf_gym.controllers import make_controller

    return make_controller(cfg.controller), f"controller:{cfg.controller}"


def _run_config(cfg: EvaluateConfig) -> dict[str, Any]:
    """The training run's saved config (``config.json`` beside the model, or one folder up
    for checkpoints), or {} for a scripted controller or a model without one."""
    if cfg.model is None:
        return {}
    folder = Path(cfg.model).resolve().parent
    for path in (folder / "config.json", folder.parent / "config.json"):
        if path.is_file():
            try:
                return dict(json.loads(path.read_text()).get("config", {}))
            except (OSError, ValueError):
                continue
    return {}


def action_space_of(cfg: EvaluateConfig) -> str:
    """The policy's action space: ``cfg.action_space``, or for ``auto`` the training run's."""
    if cfg.action_space != "auto":
        return cfg.action_space
    return str(_run_config(cfg).get("action_space", "joint"))


def control_dt_of(cfg: EvaluateConfig) -> float | None:
    """The env's control period [s]: ``cfg.control_dt``, else the training run's, else None."""
    if cfg.control_dt is not None:
        return cfg.control_dt
    saved = _run_config(cfg).get("control_dt")
    return float(saved) if saved is not None else None


def filter_settings_of(cfg: EvaluateConfig) -> tuple[float, float]:
    """(ε, voxel size) [m] of the filter: the command's, else the training run's, else the
    wrapper's defaults (0.1, 0.02): a policy is evaluated behind the filter it trained with."""
    saved = _run_config(cfg)
    eps = cfg.eps if cfg.eps is not None else saved.get("eps", 0.1)
    res = cfg.resolution if cfg.resolution is not None else saved.get("resolution", 0.02)
    return float(eps), float(res)


def run_episodes(cfg: EvaluateConfig) -> tuple[dict[str, list[EpisodeTrace]], str]:
    """Roll out ``cfg.episodes`` episodes per filter setting; returns traces and policy label."""
    if cfg.model is not None:  # fail fast, before any env or PSF is built
        if not Path(cfg.model).is_file():
            raise FileNotFoundError(f"model file not found: {cfg.model}")
        detect_algo(Path(cfg.model))
    check_env_id(cfg.env, "on")
    traces: dict[str, list[EpisodeTrace]] = {}
    label = ""
    action_space = action_space_of(cfg)
    control_dt = control_dt_of(cfg)
    eps, resolution = filter_settings_of(cfg)
    goal_observation = bool(_run_config(cfg).get("her", False))  # a HER policy's dict obs
    for mode in cfg.modes:
        env = make_env(
            cfg.env, filter=mode, seed=cfg.seed, max_episode_steps=cfg.max_episode_steps,
            wrapper_kwargs={"eps": eps, "resolution": resolution}, monitor=False,
            action_space=action_space, goal_observation=goal_observation,
            env_kwargs={"control_dt": control_dt} if control_dt is not None else None,
        )
        try:
            policy, label = _policy(cfg, env)
            traces[mode] = [
                rollout_episode(env, policy, cfg.seed + i, mode) for i in range(cfg.episodes)
            ]
        finally:
            env.close()
    return traces, label


def evaluate(cfg: EvaluateConfig) -> EvaluationResult:
    """Run the evaluation, write ``results.json`` (+ PNG plots) under ``cfg.out``, print it.

    Raises:
        UnknownOptionError: Unknown env id.
        FileNotFoundError: ``cfg.model`` does not exist.
        InvalidInputError: The model does not match the env.
    """
    traces, label = run_episodes(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    plots: list[str] = []
    if cfg.plots:
        from psf_gym.agents.plots import plot_evaluation

        plots = [p.name for p in plot_evaluation(traces, out)]
    eps, resolution = filter_settings_of(cfg)
    results = {
        "psf_gym_version": psf_gym.__version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": "evaluate",
        "config": {**to_dict(cfg), "eps": eps, "resolution": resolution},
        "env": cfg.env,
        "policy": label,
        "summary": {mode: mode_summary(trs) for mode, trs in traces.items()},
        "episodes": [
            {"mode": mode, **episode_summary(t)} for mode, trs in traces.items() for t in trs
        ],
        "plots": plots,
    }
    path = out / "results.json"
    path.write_text(json.dumps(results, indent=2) + "\n")
    if not cfg.quiet:
        from psf_gym.agents.report import print_summary

        print_summary(
            [{"env": cfg.env, "policy": label, "filter": m, **s}
             for m, s in results["summary"].items()],
            title=f"psf-gym evaluate → {path}",
        )
    return EvaluationResult(results, traces, path)
