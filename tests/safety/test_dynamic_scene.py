"""Full-body safety among moving obstacles, on true geometry: adversaries (one of which stays
still while the obstacles come at it) collide without the filter, never with it.

Safety is judged by the environment's ``info["min_distance"]`` at every physics substep, never
by h. This is the CI-sized suite; ``benchmarks/safety_suite.py`` runs the large one.
"""

from __future__ import annotations

import pytest
from _common import DYNAMIC, DYNAMIC_ADVERSARIES, RESOLUTION, SEEDS, episodes

from psf_gym.safety_suite import run_episode, summarize


@pytest.mark.parametrize("control", ["kinematic", "dynamic"])
def test_dynamic_scene_filter_prevents_every_collision(control):
    eps = episodes(DYNAMIC, DYNAMIC_ADVERSARIES, True, control, SEEDS[:2], 250)
    bad = [e for e in eps if e.collided]
    assert not bad, f"collisions with the filter on: {[e.as_dict() for e in bad]}"


def test_dynamic_scene_adversaries_collide_without_filter():
    eps = episodes(DYNAMIC, DYNAMIC_ADVERSARIES, False, "kinematic", SEEDS[:2], 250)
    rate = summarize(eps)[0]["collision_rate"]
    assert rate >= 0.8, f"only {rate:.0%} of unfiltered adversarial episodes collided"


@pytest.mark.slow  # covered by benchmarks/safety_suite.py --dynamic-resolution 0.02 (README)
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
