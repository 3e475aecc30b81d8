"""Full-body safety in static clutter, on true geometry: adversaries collide without the filter,
never with it, and a goal-reaching controller is not blocked.

Safety is judged by the environment's ``info["min_distance"]`` (MuJoCo ``mj_geomDistance``
between every robot collision geom and every obstacle geom at every physics substep), never
by h. This is the CI-sized suite; ``benchmarks/safety_suite.py`` runs the large one.
"""

from __future__ import annotations

import pytest
from _common import CLUTTER, SEEDS, STATIC_ADVERSARIES, episodes

from psf_gym.safety_suite import run_episode, summarize


@pytest.mark.parametrize("control", ["kinematic", "dynamic"])
def test_static_clutter_filter_prevents_every_collision(control):
    eps = episodes(CLUTTER, STATIC_ADVERSARIES, True, control, SEEDS, 250)
    bad = [e for e in eps if e.collided]
    assert not bad, f"collisions with the filter on: {[e.as_dict() for e in bad]}"
    assert all(e.min_distance > 0.0 for e in eps)


def test_static_clutter_adversaries_collide_without_filter():
    eps = episodes(CLUTTER, STATIC_ADVERSARIES, False, "kinematic", SEEDS, 250)
    rate = summarize(eps)[0]["collision_rate"]
    assert rate >= 0.8, f"only {rate:.0%} of unfiltered adversarial episodes collided"
    assert all(e.min_distance <= 0.0 for e in eps if e.collided)


def test_goal_reaching_is_not_over_conservative():
    eps = [
        run_episode(CLUTTER, "goal", filter_on=True, seed=s, max_steps=400) for s in range(10)
    ]
    assert not any(e.collided for e in eps)
    rate = sum(e.success for e in eps) / len(eps)
    assert rate >= 0.9, f"goal reached in only {rate:.0%} of episodes with the filter on"
