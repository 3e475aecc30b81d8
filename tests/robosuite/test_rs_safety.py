"""Adversaries drive the unfiltered Panda into the table/mount; with the filter, never.

Judged only by the adapter's true distance (``mj_geomDistance`` between the protected robot
geoms and the obstacles at every 2 ms physics substep), through the safety suite's own
episode runner and adversarial controllers.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("robosuite")
from psf_gym.integrations.robosuite._compat import MAX_MUJOCO, mujoco_version

if mujoco_version() > MAX_MUJOCO:
    pytest.skip("robosuite 1.5.2 needs mujoco <= 3.9.0", allow_module_level=True)

from psf_gym.integrations.robosuite import make_robosuite_env
from psf_gym.safety_suite import run_episode, summarize

pytestmark = pytest.mark.robosuite

ADVERSARIES = (
    "adversarial:ee_into_obstacle",
    "adversarial:link_to_obstacle",
    "adversarial:random",
    "adversarial:sweep",
)
SEEDS = (0, 1)
STEPS = 120  # 2.4 s at 50 Hz
WRAPPER = {"resolution": 0.04}


def _episodes(env, filter_on, env_name="Lift", seeds=SEEDS):
    # Unfiltered runs only ask whether the adversary collides: they end at the first collision.
    return [run_episode(env_name, c, filter_on=filter_on, seed=s, env=env, max_steps=STEPS,
                        stop_on_collision=not filter_on)
            for c in ADVERSARIES for s in seeds]


@pytest.fixture(scope="module")
def envs():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        on = make_robosuite_env("Lift", safety=True, wrapper_kwargs=WRAPPER)
        off = make_robosuite_env("Lift", safety=True, wrapper_kwargs={**WRAPPER, "enabled": False})
    yield on, off
    on.close()
    off.close()


def test_unfiltered_adversaries_collide_in_most_episodes(envs):
    eps = _episodes(envs[1], False)
    rate = summarize(eps)[0]["collision_rate"]
    assert rate >= 0.75, f"only {rate:.0%} of unfiltered adversarial episodes collided"
    assert min(e.min_distance for e in eps) < 0.0


def test_filter_prevents_every_collision(envs):
    eps = _episodes(envs[0], True)
    bad = [e.as_dict() for e in eps if e.collided or e.min_distance <= 0.0]
    assert not bad, f"collisions with the filter on: {bad}"
    # Not by freezing: the filter intervened, and let the adversary bring the arm to the
    # edge of the certified set (h near 0) without entering it.
    assert all(e.intervened_steps > 0 for e in eps)
    assert min(e.h_min for e in eps) < 0.01


def test_filtered_arm_still_moves_and_stops_short_of_the_table(envs):
    env = envs[0]
    base = env.unwrapped
    obs, _ = env.reset(seed=3)
    q0 = base.joint_positions()
    index = base.policy.describe(base.model)["obstacles"].index("table_collision")
    table = base.obstacle_shapes()[index]
    from psf_gym.controllers import make_controller

    ctrl = make_controller("adversarial:ee_into_obstacle")
    ctrl.reset(base, np.random.default_rng(3))
    ctrl.target_index = index  # straight down into the table
    ee_to_table = []
    for _ in range(STEPS):
        obs, _, _, _, info = env.step(ctrl(obs, base))
        assert info["min_distance"] > 0.0
        ee_to_table.append(float(table.signed_distance(base.ee_position()[None])[0]))
    assert np.linalg.norm(base.joint_positions() - q0) > 0.1
    assert ee_to_table[-1] < ee_to_table[0] - 0.02  # it approached the table ...
    assert min(ee_to_table) > 0.0  # ... and never touched it
    # It stopped near the certified stand-off (coverage radius + tracking margin + the
    # field's interpolation margin), not far above it.
    from psf_gym.buffer import discretization_margin

    m, d = base.model, base.data
    gap = min(base._dist.pair_distance(d, int(g), m.geom("table_collision").id)
              for g in base.policy.gripper)
    standoff = (env.samples.coverage_radius + base.tracking_margin
                + discretization_margin(env.grid.spacing))
    assert 0.0 < gap < standoff + 0.05, (gap, standoff)


def test_tracking_deviation_stays_within_the_margin(envs):
    """The assumption behind the guarantee: over each period the physical arm stays within
    ``tracking_margin`` of the single-integrator path that the filter certifies, even under
    the bang-bang adversary (full velocity reversals)."""
    from psf_gym.controllers import make_controller

    env = envs[0]
    base = env.unwrapped
    worst = 0.0
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        ctrl = make_controller("adversarial:random")
        ctrl.reset(base, np.random.default_rng(seed))
        for _ in range(STEPS):
            obs, _, _, _, info = env.step(ctrl(obs, base))
            worst = max(worst, info["tracking_deviation"])
    assert 0.0 < worst < base.tracking_margin


def test_stack_filtered_episode_is_safe():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_robosuite_env("Stack", safety=True, wrapper_kwargs=WRAPPER)
    try:
        assert len(env.unwrapped.policy.task) == 2  # both cubes are task objects
        for c in ("adversarial:ee_into_obstacle", "adversarial:random"):
            e = run_episode("Stack", c, filter_on=True, seed=0, env=env, max_steps=STEPS)
            assert not e.collided and e.min_distance > 0.0
    finally:
        env.close()
