"""PSFSafetyWrapper: its interface, pass-through mode, bad input and SB3 compatibility."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest

from psf_gym.envs import ENV_IDS
from psf_gym.errors import InvalidInputError, InvalidParameterError, UnknownOptionError
from psf_gym.wrappers import PSFSafetyWrapper

CLUTTER, DYNAMIC = ENV_IDS

PSF_KEYS = {"h_min", "h", "intervened", "intervention", "qp_status", "action_nominal",
            "action_safe", "time_ms"}


@pytest.fixture(scope="module")
def env():
    e = PSFSafetyWrapper(gym.make(CLUTTER))
    yield e
    e.close()


def _toward_obstacle(env) -> np.ndarray:
    from psf_gym.controllers import AdversarialController

    ctrl = AdversarialController("ee_into_obstacle")
    ctrl.reset(env.unwrapped, np.random.default_rng(0))
    return ctrl


def test_info_has_documented_safety_fields(env):
    _, info = env.reset(seed=0)
    assert info["psf"]["h_min"] > 0.0
    _, _reward, _, _, info = env.step(env.action_space.sample())
    assert set(info["psf"]) >= PSF_KEYS
    assert set(info["psf"]["time_ms"]) == {"occupancy", "buffer", "poisson", "qp", "total"}
    assert {"cost", "min_distance", "collision", "reward_raw"} <= set(info)
    assert info["psf"]["h"].shape == (len(env.samples.link),)


def test_caller_action_is_never_modified_in_place(env):
    env.reset(seed=1)
    ctrl = _toward_obstacle(env)
    for _ in range(60):
        a = ctrl(None, env.unwrapped)
        before = a.copy()
        _, _, _, _, info = env.step(a)
        np.testing.assert_array_equal(a, before)
    assert info["psf"]["intervened"]


def test_filter_intervenes_and_keeps_samples_positive(env):
    env.reset(seed=2)
    ctrl = _toward_obstacle(env)
    intervened = 0
    for _ in range(150):
        _, _, _, _, info = env.step(ctrl(None, env.unwrapped))
        intervened += info["psf"]["intervened"]
        assert info["psf"]["h_min"] > 0.0
        assert not info["collision"]
        assert np.all(np.abs(info["psf"]["action_safe"]) <= 1.0)
    assert intervened > 0


def test_disabled_filter_passes_actions_through_but_logs_h():
    e = PSFSafetyWrapper(gym.make(CLUTTER), enabled=False)
    e.reset(seed=0)
    a = np.full(7, 0.9, dtype=np.float32)
    _, _, _, _, info = e.step(a)
    np.testing.assert_allclose(info["psf"]["action_safe"], a)
    assert np.isfinite(info["psf"]["h_min"])
    e.close()


def test_intervention_penalty_is_subtracted_from_reward():
    e = PSFSafetyWrapper(gym.make(CLUTTER), intervention_penalty=2.0)
    e.reset(seed=2)
    ctrl = _toward_obstacle(e)
    for _ in range(150):
        _, reward, _, _, info = e.step(ctrl(None, e.unwrapped))
        diff = info["psf"]["action_safe"].astype(np.float64) - np.clip(
            info["psf"]["action_nominal"], -1, 1)
        assert reward == pytest.approx(info["reward_raw"] - 2.0 * float(diff @ diff), abs=1e-5)
    e.close()


def test_nan_action_raises_by_default_and_brakes_on_request(env):
    env.reset(seed=0)
    bad = np.full(7, np.nan, dtype=np.float32)
    with pytest.raises(InvalidInputError, match="NaN"):
        env.step(bad)
    with pytest.raises(InvalidInputError, match="shape"):
        env.step(np.zeros(3, dtype=np.float32))
    braking = PSFSafetyWrapper(gym.make(CLUTTER), on_invalid_action="brake")
    braking.reset(seed=0)
    q0 = braking.unwrapped.joint_positions().copy()
    _, _, _, _, info = braking.step(bad)
    assert info["psf"]["qp_status"] == "invalid_action_brake"
    np.testing.assert_allclose(braking.unwrapped.joint_positions(), q0, atol=1e-12)
    braking.close()


def test_bad_constructor_arguments_are_clear_errors():
    with pytest.raises(UnknownOptionError, match="geometry"):
        PSFSafetyWrapper(gym.make(CLUTTER), occupancy="lidar")
    with pytest.raises(UnknownOptionError, match="brake"):
        PSFSafetyWrapper(gym.make(CLUTTER), on_invalid_action="ignore")
    with pytest.raises(InvalidParameterError, match="eps"):
        PSFSafetyWrapper(gym.make(CLUTTER), eps=-0.1)
    with pytest.raises(InvalidParameterError, match="exclude_links"):
        PSFSafetyWrapper(gym.make(CLUTTER), exclude_links=("no_such_link",))


def test_depth_occupancy_builds_a_psf_and_filters():
    e = PSFSafetyWrapper(gym.make(CLUTTER), occupancy="depth", resolution=0.04)
    _, info = e.reset(seed=0)
    assert e.psf.h.max() > 0.0
    ctrl = _toward_obstacle(e)
    for _ in range(80):
        _, _, _, _, info = e.step(ctrl(None, e.unwrapped))
        assert not info["collision"]
    e.close()


def test_dynamic_scene_rebuilds_psf_every_step():
    e = PSFSafetyWrapper(gym.make(DYNAMIC), resolution=0.04)
    e.reset(seed=0)
    e.step(np.zeros(7, dtype=np.float32))  # the first step still sees the reset-time PSF
    ts = []
    for _ in range(5):
        _, _, _, _, info = e.step(np.zeros(7, dtype=np.float32))
        ts.append(e.psf.t)
        assert info["psf"]["time_ms"]["poisson"] > 0.0
    assert np.all(np.diff(ts) > 0)
    e.close()


def test_pickles_and_records_constructor_args(env):
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env))
    clone.reset(seed=0)
    a = np.full(7, 0.3, dtype=np.float32)
    _, r1, *_ = env.step(a)
    _, r2, *_ = clone.step(a)
    assert r1 == pytest.approx(r2)
    spec_kwargs = env.spec.additional_wrappers[-1].kwargs if env.spec else {}
    assert spec_kwargs.get("eps") == 0.1
    clone.close()


@pytest.mark.parametrize("vec", ["dummy", "subproc"])
def test_stable_baselines3_trains_through_the_wrapper(vec):
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    def make():
        import psf_gym.envs  # noqa: F401  (subprocess workers start fresh: register the ids)

        return PSFSafetyWrapper(gym.make(CLUTTER, max_episode_steps=50), resolution=0.04)

    # PPO and SAC share one vectorized env: starting the worker processes is most of the cost
    venv = make_vec_env(make, n_envs=2 if vec == "subproc" else 1,
                        vec_env_cls=SubprocVecEnv if vec == "subproc" else DummyVecEnv)
    kwargs = {"policy_kwargs": {"net_arch": [16]}, "seed": 0, "device": "cpu"}
    models = [PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, **kwargs),
              SAC("MlpPolicy", venv, learning_starts=16, buffer_size=500, batch_size=16,
                  **kwargs)]
    for model in models:
        model.learn(64)
        assert model.num_timesteps >= 64
    venv.close()


def test_pipeline_skips_an_unchanged_free_set_and_never_reuses_a_held_field():
    from psf_gym.geometry import Sphere
    from psf_gym.grid import VoxelGrid
    from psf_gym.pipeline import PSFPipeline

    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (30, 30, 30))
    pipe = PSFPipeline(grid, 0.05, interior_layers=8, warm_tol=3e-3)
    pipe.build_from_shapes([Sphere([0.0, 0.0, 1.0], 0.2)], t=0.0)
    moved = pipe.build_from_shapes([Sphere([0.1, 0.0, 1.0], 0.2)], t=0.01)
    assert moved.iterations > 0 and moved.residual <= 3e-3
    held, held_copy = pipe.psf.h, pipe.psf.h.copy()
    same = pipe.build_from_shapes([Sphere([0.1, 0.0, 1.0], 0.2)], t=0.02)
    assert same.iterations == 0 and pipe.psf.h is held and pipe.psf.t == 0.02
    assert np.all(pipe.psf.dhdt_field == 0.0)
    for k in range(3):  # later builds must leave a caller's h untouched
        pipe.build_from_shapes([Sphere([0.1 + 0.05 * (k + 1), 0.0, 1.0], 0.2)], t=0.03 + k)
    np.testing.assert_array_equal(held, held_copy)
    fresh = PSFPipeline(grid, 0.05, interior_layers=8)
    fresh.build_from_shapes([Sphere([0.25, 0.0, 1.0], 0.2)], t=0.0)
    np.testing.assert_allclose(pipe.psf.h, fresh.psf.h, atol=3e-3 * np.abs(fresh.psf.h).max())
    with pytest.raises(InvalidParameterError, match="warm_tol"):
        PSFPipeline(grid, 0.05, warm_tol=0.0)


def test_warm_tol_reaches_the_pipeline():
    e = PSFSafetyWrapper(gym.make(DYNAMIC), resolution=0.04, warm_tol=3e-3)
    assert e.pipeline.warm_tol == 3e-3
    e.close()
