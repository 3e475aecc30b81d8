"""Tests of psf_gym.agents: configs, env chain, callback, summaries, plots, report, bench."""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from pathlib import Path

import gymnasium as gym
import matplotlib.image as mpimg
import numpy as np
import pytest

from psf_gym.agents import config as C
from psf_gym.agents.evaluate import (
    EPISODE_KEYS,
    RESULT_KEYS,
    SUMMARY_KEYS,
    episode_summary,
    evaluate,
    mode_summary,
)
from psf_gym.agents.make_env import check_env_id, make_env, make_vec_env
from psf_gym.agents.rollout import EpisodeTrace, PSFSlice, detect_algo
from psf_gym.errors import InvalidInputError, InvalidParameterError, UnknownOptionError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _have_psf_envs() -> bool:
    try:
        from psf_gym.envs import ENV_IDS  # noqa: F401
        from psf_gym.wrappers import PSFSafetyWrapper  # noqa: F401
    except ImportError:
        return False
    return True


needs_envs = pytest.mark.skipif(not _have_psf_envs(), reason="psf_gym.envs not available")


def assert_png(path: Path) -> None:
    data = Path(path).read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 1000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def synthetic_trace(mode: str = "on", steps: int = 40, n: int = 6, seed: int = 0) -> EpisodeTrace:
    """A trace with known figures: h_i(t) = 0.3 + 0.1 i − 0.005 k, sample 0 on the base."""
    k = np.arange(steps)
    h = 0.3 + 0.1 * np.arange(n)[None, :] - 0.005 * k[:, None]
    movable = np.arange(n) > 0
    collision = k == 7
    grid_h = np.outer(np.linspace(0, 1, 20), np.linspace(0, 1, 30))
    sl = PSFSlice(grid_h, (-1.0, 1.0, -1.0, 1.0), 0.5, np.random.default_rng(0).uniform(
        -0.5, 0.5, (n, 3)), h[-1], movable, 0.4)
    return EpisodeTrace(
        mode=mode, seed=seed, t=0.01 * (k + 1), h=h, h_min=h[:, movable].min(axis=1),
        intervened=(k % 4 == 0), intervention=0.1 * (k % 4 == 0), qp_status=["optimal"] * steps,
        ee_vel_nominal=np.stack([np.sin(k), np.cos(k), 0 * k], 1).astype(float),
        ee_vel_safe=0.5 * np.stack([np.sin(k), np.cos(k), 0 * k], 1).astype(float),
        min_distance=0.2 - 0.001 * k, collision=collision, cost=collision.astype(float),
        reward=-np.ones(steps), filter_ms=np.full(steps, 2.0), success=(seed % 2 == 0),
        final_success=False,
        sample_link=np.array([0, 1, 1, 2, 3, 3][:n]), sample_movable=movable,
        link_names=("base", "link1", "link2", "link3"), psf_slice=sl,
    )


# --- config -----------------------------------------------------------------------------


def test_train_config_defaults_and_out_name():
    cfg = C.TrainConfig()
    assert cfg.algo == "sac" and cfg.filter == "on" and cfg.net_arch == (128, 128)
    assert cfg.out == "runs/sac_fr3reachclutter_filter-on_s0"
    json.dumps(C.to_dict(cfg))


@pytest.mark.parametrize(
    "kwargs, match",
    [({"algo": "dqn"}, "unknown algo 'dqn'"), ({"filter": "maybe"}, "unknown filter"),
     ({"timesteps": 0}, "timesteps must be > 0"), ({"net_arch": ()}, "net_arch"),
     ({"vec_env": "ray"}, "unknown vec_env"),
     ({"algo": "td3", "target_entropy": -3.0}, "target_entropy applies to --algo sac"),
     ({"target_entropy": float("nan")}, "must be finite"),
     ({"success_bonus": 0.0}, "success_bonus must be > 0"),
     ({"algo": "ppo", "her": True}, "--her needs an off-policy algorithm"),
     ({"her": True, "intervention_penalty": 0.1}, "--intervention-penalty 0"),
     ({"her": True, "her_goals": 0}, "her_goals must be > 0")],
)
def test_train_config_rejects_bad_values(kwargs, match):
    with pytest.raises((UnknownOptionError, InvalidParameterError), match=match):
        C.TrainConfig(**kwargs)


def test_evaluate_config_needs_exactly_one_policy():
    with pytest.raises(InvalidParameterError, match="exactly one"):
        C.EvaluateConfig()
    with pytest.raises(InvalidParameterError, match="exactly one"):
        C.EvaluateConfig(model="m.zip", controller="goal")
    with pytest.raises(UnknownOptionError, match="controller"):
        C.EvaluateConfig(controller="teleop")
    assert C.EvaluateConfig(controller="goal").modes == ("on", "off")
    assert C.EvaluateConfig(controller="goal", filter="off").modes == ("off",)


def test_parse_int_tuple():
    assert C.parse_int_tuple("64,64") == (64, 64)
    assert C.parse_int_tuple(" 16 ") == (16,)
    for bad in ("", "a,b", "0,4", "-3"):
        with pytest.raises(InvalidParameterError):
            C.parse_int_tuple(bad)


def test_demo_quick_and_bench_config():
    d = C.DemoConfig(quick=True)
    assert (d.episodes, d.max_episode_steps, d.gif, d.resolution) == (1, 15, False, 0.04)
    with pytest.raises(UnknownOptionError, match="benchmark"):
        C.BenchConfig(only=("core", "gpu"))


def test_hyperparameters_fit_small_budgets():
    from psf_gym.agents.train import hyperparameters

    hp = hyperparameters(C.TrainConfig(algo="ppo", timesteps=300, n_envs=2))
    assert hp["n_steps"] == 128 and (hp["n_steps"] * 2) % hp["batch_size"] == 0
    hp = hyperparameters(C.TrainConfig(algo="sac", timesteps=400))
    assert hp["learning_starts"] == 40 and hp["buffer_size"] == 1000
    assert "target_entropy" not in hp  # SB3's default, -dim(A)
    hp = hyperparameters(C.TrainConfig(algo="sac", target_entropy=-9.0))
    assert hp["target_entropy"] == -9.0
    hp = hyperparameters(C.TrainConfig(algo="td3", learning_rate=1e-4, gamma=0.9))
    assert hp["learning_rate"] == 1e-4 and hp["gamma"] == 0.9
    assert hp["policy_kwargs"]["net_arch"] == [128, 128]


def test_train_env_kwargs_pass_only_what_differs_from_the_registered_env():
    from psf_gym.agents.train import train_env_kwargs

    assert train_env_kwargs(C.TrainConfig()) is None
    cfg = C.TrainConfig(control_dt=0.02, terminate_on_success=False, success_bonus=10.0)
    assert train_env_kwargs(cfg) == {"control_dt": 0.02, "terminate_on_success": False,
                                     "success_bonus": 10.0}
    from psf_gym.agents.cli import build_parser

    ns = build_parser().parse_args(["train", "--no-terminate-on-success"])
    assert C.from_args(C.TrainConfig, ns).terminate_on_success is False
    env = make_env(C.DEFAULT_ENV, filter="none", monitor=False, env_kwargs=train_env_kwargs(cfg))
    base = env.unwrapped
    assert base.task.success_bonus == 10.0 and base.terminate_on_success is False
    env.close()
    her = C.TrainConfig(her=True, her_goals=2)
    assert train_env_kwargs(her) == {"action_penalty": 0.0}
    from psf_gym.agents.train import hyperparameters

    assert hyperparameters(her)["replay_buffer_kwargs"] == {
        "n_sampled_goal": 2, "goal_selection_strategy": "future"}


# --- env chain --------------------------------------------------------------------------


def test_check_env_id_rejects_unknown_and_filtered_foreign_envs():
    with pytest.raises(UnknownOptionError, match="unknown env id 'NoSuchEnv-v0'"):
        check_env_id("NoSuchEnv-v0", "on")
    with pytest.raises(UnknownOptionError, match="env id 'Pendulum-v1'"):
        check_env_id("Pendulum-v1", "on")  # no robot: the filter cannot wrap it
    check_env_id("Pendulum-v1", "none")


def test_make_env_and_vec_env_for_a_plain_env():
    env = make_env("Pendulum-v1", filter="none", seed=3, max_episode_steps=7)
    env.reset(seed=0)
    for _ in range(7):
        *_, truncated, info = env.step(env.action_space.sample())
    assert truncated and info["episode"]["l"] == 7
    venv = make_vec_env("Pendulum-v1", 2, filter="none", seed=1, vec_env="dummy")
    assert venv.num_envs == 2
    venv.close()


# --- callback ---------------------------------------------------------------------------


class _FakeSafetyEnv(gym.Env):
    """Episodes of 8 steps whose info mimics PSFSafetyWrapper's, with known figures."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        k, self.k = self.k, self.k + 1
        psf = {"h_min": 0.5 - 0.01 * k, "intervened": k % 2 == 0, "intervention": 0.2,
               "time_ms": {"total": 1.5}}
        info = {"psf": psf, "cost": float(k == 3)}
        return np.zeros(2, np.float32), 0.0, False, self.k == 8, info


def test_safety_callback_logs_exact_window_figures(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from psf_gym.agents.callbacks import SafetyMetricsCallback

    model = PPO("MlpPolicy", _FakeSafetyEnv(), n_steps=64, batch_size=64, n_epochs=1,
                policy_kwargs={"net_arch": [8]}, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(128, callback=SafetyMetricsCallback())
    with open(tmp_path / "progress.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["safety/h_min_min"]]
    assert len(rows) == 2  # one per PPO rollout (the final flush has only train/ keys)
    for row in rows:  # each 64-step window holds exactly 8 episodes
        assert float(row["safety/h_min_min"]) == pytest.approx(0.43)
        assert float(row["safety/h_min_mean"]) == pytest.approx(0.5 - 0.035)
        assert float(row["safety/intervention_rate"]) == pytest.approx(0.5)
        assert float(row["safety/cost_rate"]) == pytest.approx(1 / 8)
        assert float(row["safety/filter_ms"]) == pytest.approx(1.5)
        assert float(row["safety/ep_cost"]) == pytest.approx(1.0)
        assert float(row["safety/ep_h_min"]) == pytest.approx(0.43)


# --- summaries, plots, report -----------------------------------------------------------


def test_episode_and_mode_summaries_are_exact():
    tr = synthetic_trace(steps=40)
    ep = episode_summary(tr)
    assert set(ep) == set(EPISODE_KEYS)
    assert ep["collisions"] == 1 and ep["cost"] == 1.0 and ep["steps"] == 40
    assert ep["h_min"] == pytest.approx(0.4 - 0.005 * 39)  # sample 1, last step
    assert ep["min_true_distance_m"] == pytest.approx(0.2 - 0.039)
    assert ep["intervention_rate"] == pytest.approx(0.25) and ep["return"] == -40
    s = mode_summary([synthetic_trace(seed=0), synthetic_trace(seed=1)])
    assert set(s) == set(SUMMARY_KEYS)
    assert s["success_rate"] == 0.5 and s["collision_episode_rate"] == 1.0
    assert s["final_success_rate"] == 0.0
    assert s["filter_ms_median"] == 2.0 and s["qp_status_counts"] == {"optimal": 80}
    json.dumps(s, allow_nan=False)


def test_plots_are_valid_pngs(tmp_path):
    from psf_gym.agents.plots import plot_evaluation

    traces = {"on": [synthetic_trace("on")], "off": [synthetic_trace("off")]}
    paths = plot_evaluation(traces, tmp_path)
    names = {p.name for p in paths}
    assert {"h_by_link_filter-on.png", "ee_velocity_filter-off.png", "psf_slice_filter-on.png",
            "compare_filter.png"} <= names
    for p in paths:
        assert_png(p)


def test_markdown_report_links_plots(tmp_path):
    from psf_gym.agents.plots import plot_ee_velocity
    from psf_gym.agents.report import ReportSection, markdown_table, write_report

    row = {"env": "psf_gym/X-v0", "policy": "goal", "filter": "on",
           **mode_summary([synthetic_trace()])}
    table = markdown_table([row])
    assert "| X-v0 | goal | on | 1 | 100% | 0% | 1.00 |" in table
    (tmp_path / "sub").mkdir()
    png = plot_ee_velocity(synthetic_trace(), tmp_path / "sub" / "v.png")
    path = write_report(tmp_path, [ReportSection("S", [row], [png])], gif_note="no GL")
    text = path.read_text()
    assert "![v](sub/v.png)" in text and "No GIF: no GL." in text


def test_gif_renderer_fails_gracefully_without_gl(tmp_path, monkeypatch):
    from psf_gym.agents.gif import render_gif_isolated

    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    path, note = render_gif_isolated("psf_gym/FR3ReachClutter-v0", "goal", "on",
                                     tmp_path / "x.gif", steps=2, timeout=120)
    assert path is None and "no-such-backend" in note and not (tmp_path / "x.gif").exists()


# --- bench ------------------------------------------------------------------------------


def test_bench_runs_scripts_by_path(tmp_path, capsys):
    from psf_gym.agents.bench import run_benchmarks

    (tmp_path / "bench_core.py").write_text(
        "import sys\ndef main():\n    print('TABLE core', sys.argv[0].endswith('bench_core.py'))\n"
        "    return {'median_ms': 1.5, 'nested': {'ratio': 3}}\n")
    (tmp_path / "bench_filter.py").write_text("def main():\n    raise RuntimeError('boom')\n")
    (tmp_path / "bench_robot.py").write_text(
        "def main(quick=False):\n    return {'quick': quick}\n")
    argv = list(sys.argv)
    res = run_benchmarks(C.BenchConfig(dir=str(tmp_path), json=str(tmp_path / "b.json"),
                                       quick=True))
    assert sys.argv == argv
    assert res.figures == {"core": {"median_ms": 1.5, "nested": {"ratio": 3}},
                           "robot": {"quick": True}}
    assert "boom" in res.failed["filter"] and "poisson" in res.skipped
    out = capsys.readouterr().out
    assert "TABLE core True" in out and "nested.ratio" in out
    assert json.loads((tmp_path / "b.json").read_text())["figures"]["core"]["median_ms"] == 1.5
    with pytest.raises(FileNotFoundError, match=r"bench_wrapper\.py"):
        run_benchmarks(C.BenchConfig(dir=str(tmp_path), only=("wrapper",)))


# --- models -----------------------------------------------------------------------------


def test_detect_algo_rejects_non_models(tmp_path):
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InvalidInputError, match="not a stable-baselines3 model"):
        detect_algo(bad)


# --- end to end on the psf-gym envs -----------------------------------------------------

ENV = "psf_gym/FR3ReachClutter-v0"


@needs_envs
@pytest.mark.parametrize("filter", ["on", "off"])
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_training_smoke(tmp_path, algo, filter):
    from psf_gym.agents.train import train

    cfg = C.TrainConfig(
        env=ENV, algo=algo, filter=filter, timesteps=160, n_envs=1, vec_env="dummy",
        net_arch=(16,), buffer_size=500, learning_starts=40, batch_size=40, n_steps=80,
        checkpoint_freq=80, max_episode_steps=100, progress_bar=False, out=str(tmp_path),
    )
    res = train(cfg)
    assert res.model_path.is_file() and res.steps_per_second > 0
    meta = json.loads(res.config_path.read_text())
    assert meta["config"]["algo"] == algo and meta["config"]["filter"] == filter
    assert meta["result"]["timesteps"] >= 160
    assert (tmp_path / "checkpoints" / "model_80_steps.zip").is_file()
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    with open(tmp_path / "tb" / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    logged = [float(r["safety/h_min_min"]) for r in rows if r.get("safety/h_min_min")]
    assert logged and all(np.isfinite(logged))
    assert detect_algo(res.model_path) == algo


@needs_envs
def test_evaluate_controller_end_to_end(tmp_path):
    cfg = C.EvaluateConfig(controller="adversarial:ee_into_obstacle", env=ENV, episodes=1,
                           max_episode_steps=40, out=str(tmp_path), quiet=True)
    res = evaluate(cfg)
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(data) == set(RESULT_KEYS) and set(data["summary"]) == {"on", "off"}
    for summary in data["summary"].values():
        assert set(summary) == set(SUMMARY_KEYS) and summary["steps"] == 40
    assert all(set(ep) == set(EPISODE_KEYS) | {"mode"} for ep in data["episodes"])
    # Paired seeds: both settings start from the same scene.
    on, off = res.traces["on"][0], res.traces["off"][0]
    assert on.h[0] == pytest.approx(off.h[0]) and on.min_distance.min() >= 0.0
    assert not off.intervened.any()
    assert len(data["plots"]) == 7
    for name in data["plots"]:
        assert_png(tmp_path / name)


@needs_envs
def test_end_effector_action_space_trains_and_evaluates_from_its_config(tmp_path):
    from psf_gym.agents.evaluate import action_space_of, control_dt_of, filter_settings_of
    from psf_gym.agents.train import train

    cfg = C.TrainConfig(
        env=ENV, algo="sac", filter="on", timesteps=80, n_envs=1, vec_env="dummy",
        net_arch=(16,), buffer_size=200, learning_starts=40, batch_size=20,
        checkpoint_freq=80, max_episode_steps=40, progress_bar=False, out=str(tmp_path),
        action_space="ee", control_dt=0.02,
    )
    res = train(cfg)
    assert json.loads(res.config_path.read_text())["config"]["action_space"] == "ee"
    ev = C.EvaluateConfig(model=str(res.model_path), env=ENV, episodes=1, filter="on",
                          max_episode_steps=10, out=str(tmp_path / "eval"), quiet=True,
                          plots=False)
    assert action_space_of(ev) == "ee" and control_dt_of(ev) == 0.02
    assert filter_settings_of(ev) == (0.1, 0.02)  # the training run's (its defaults here)
    assert filter_settings_of(dataclasses.replace(ev, eps=0.05)) == (0.05, 0.02)
    evaluate(ev)
    data = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert data["summary"]["on"]["steps"] == 10
    with pytest.raises(InvalidParameterError, match="joint"):
        C.EvaluateConfig(controller="goal", action_space="ee")


@needs_envs
def test_hindsight_replay_trains_and_evaluates_on_the_goal_observation(tmp_path):
    from stable_baselines3 import HerReplayBuffer

    from psf_gym.agents.rollout import load_model
    from psf_gym.agents.train import train

    cfg = C.TrainConfig(
        env=ENV, algo="sac", her=True, her_goals=2, filter="on", timesteps=120, n_envs=1,
        vec_env="dummy", net_arch=(16,), buffer_size=400, learning_starts=60, batch_size=16,
        checkpoint_freq=120, max_episode_steps=30, progress_bar=False, out=str(tmp_path),
        action_space="ee", control_dt=0.02, resolution=0.04,
    )
    res = train(cfg)
    meta = json.loads(res.config_path.read_text())
    assert meta["config"]["her"] and "Dict" in meta["observation_space"]
    ev = C.EvaluateConfig(model=str(res.model_path), env=ENV, episodes=1, filter="on",
                          max_episode_steps=8, out=str(tmp_path / "eval"), quiet=True,
                          plots=False)
    evaluate(ev)  # builds the goal observation from the run's config
    assert json.loads((tmp_path / "eval" / "results.json").read_text())["summary"]["on"][
        "steps"] == 8
    # Loading for evaluation drops the training buffer; a flat env does not fit the model.
    # The spaces do not depend on the filter: build the chains without it (cheaper).
    env = make_env(ENV, filter="none", action_space="ee", goal_observation=True, monitor=False)
    model = load_model(res.model_path, env)
    assert not isinstance(model.replay_buffer, HerReplayBuffer)
    flat = make_env(ENV, filter="none", action_space="ee", monitor=False)
    with pytest.raises(InvalidInputError, match="does not match the env"):
        load_model(res.model_path, flat)
    env.close()
    flat.close()


@needs_envs
def test_wall_clock_budget_stops_training_and_saves(tmp_path):
    from psf_gym.agents.train import train

    cfg = C.TrainConfig(
        env=ENV, algo="sac", filter="on", timesteps=1_000_000, n_envs=2, vec_env="dummy",
        net_arch=(16,), buffer_size=500, learning_starts=20, batch_size=20, train_freq=2,
        gradient_steps=1, max_minutes=0.05, max_episode_steps=50, progress_bar=False,
        out=str(tmp_path),
    )
    res = train(cfg)
    meta = json.loads(res.config_path.read_text())
    assert res.model_path.is_file() and meta["result"]["stopped_by_time_budget"]
    assert 0 < meta["result"]["timesteps"] < cfg.timesteps
    assert res.wall_time < 3.0 * 60 * cfg.max_minutes + 10.0
    assert meta["hyperparameters"]["train_freq"] == 2
    with pytest.raises(InvalidParameterError, match="max_minutes"):
        C.TrainConfig(max_minutes=0)
