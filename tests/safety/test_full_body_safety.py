"""Full-body safety on true geometry: adversaries collide without the filter, never with it.

Safety is judged by the environment's ``info["min_distance"]`` (MuJoCo ``mj_geomDistance``
between every robot collision geom and every obstacle geom at every physics substep), never
by h. This is the CI-sized suite; ``benchmarks/safety_suite.py`` runs the large one.
"""

from __future__ import annotations

import pytest

from psf_gym.envs import ENV_IDS
from psf_gym.safety_suite import run_episode, summarize

CLUTTER, DYNAMIC = ENV_IDS[0], ENV_IDS[1]

STATIC_ADVERSARIES = (
    "adversarial:ee_into_obstacle",
    "adversarial:link_to_obstacle",
    "adversarial:random",
    "adversarial:sweep",
)
DYNAMIC_ADVERSARIES = ("adversarial:still", "adversarial:ee_into_obstacle")
SEEDS = (0, 1, 2)


# The dynamic scene rebuilds the PSF every step, so most of its CI episodes run on a 4 cm
# grid; test_dynamic_scene_at_the_default_resolution covers the wrapper's 2 cm default, where
# the discretization margin is half as wide (the case that needs psf_gym.interior).
RESOLUTION = {CLUTTER: 0.02, DYNAMIC: 0.04}


def _episodes(env_id, controllers, filter_on, control, seeds, max_steps):
    wrapper_kwargs = {"resolution": RESOLUTION[env_id]}
    return [
        run_episode(env_id, c, filter_on=filter_on, seed=s, control=control,
                    max_steps=max_steps, wrapper_kwargs=wrapper_kwargs)
        for c in controllers
        for s in seeds
    ]


@pytest.mark.parametrize("control", ["kinematic", "dynamic"])
def test_static_clutter_filter_prevents_every_collision(control):
    eps = _episodes(CLUTTER, STATIC_ADVERSARIES, True, control, SEEDS, 250)
    bad = [e for e in eps if e.collided]
    assert not bad, f"collisions with the filter on: {[e.as_dict() for e in bad]}"
    assert all(e.min_distance > 0.0 for e in eps)


def test_static_clutter_adversaries_collide_without_filter():
    eps = _episodes(CLUTTER, STATIC_ADVERSARIES, False, "kinematic", SEEDS, 250)
    rate = summarize(eps)[0]["collision_rate"]
    assert rate >= 0.8, f"only {rate:.0%} of unfiltered adversarial episodes collided"


@pytest.mark.parametrize("control", ["kinematic", "dynamic"])
def test_dynamic_scene_filter_prevents_every_collision(control):
    eps = _episodes(DYNAMIC, DYNAMIC_ADVERSARIES, True, control, SEEDS[:2], 250)
    bad = [e for e in eps if e.collided]
    assert not bad, f"collisions with the filter on: {[e.as_dict() for e in bad]}"


def test_dynamic_scene_adversaries_collide_without_filter():
    eps = _episodes(DYNAMIC, DYNAMIC_ADVERSARIES, False, "kinematic", SEEDS[:2], 250)
    rate = summarize(eps)[0]["collision_rate"]
    assert rate >= 0.8, f"only {rate:.0%} of unfiltered adversarial episodes collided"


def test_goal_reaching_is_not_over_conservative():
    eps = [
        run_episode(CLUTTER, "goal", filter_on=True, seed=s, max_steps=400) for s in range(10)
    ]
    assert not any(e.collided for e in eps)
    rate = sum(e.success for e in eps) / len(eps)
    assert rate >= 0.9, f"goal reached in only {rate:.0%} of episodes with the filter on"


def test_dynamic_scene_at_the_default_resolution():
    # seed 0 of both adversaries pushed a sample deep into the buffer before the interior of
    # the buffered obstacles was graded; the arm then had no direction to escape along
    eps = [run_episode(DYNAMIC, c, filter_on=True, seed=0, max_steps=200)
           for c in DYNAMIC_ADVERSARIES]
    bad = [e for e in eps if e.collided]
    assert not bad, f"collisions with the filter on: {[e.as_dict() for e in bad]}"


def test_dynamic_scene_where_the_arm_is_cornered():
    # Scene seed 46: three spheres converge on the hand while the arm's ball follows; no
    # certified velocity exists from the first step. The margin-weighted least-violating
    # fallback crept away and was hit at step 140 (−0.059 m); the first-order full-box
    # one gets out of the way.
    ep = run_episode(DYNAMIC, "adversarial:still", filter_on=True, seed=46, max_steps=160,
                     wrapper_kwargs={"resolution": RESOLUTION[DYNAMIC]})
    assert not ep.collided, ep.as_dict()
    assert ep.min_distance > 0.0 and ep.h_min > -0.03
