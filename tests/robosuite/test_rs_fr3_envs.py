"""The FR3 environments on the robosuite extra's MuJoCo (<= 3.9): true distances stay true.

MuJoCo 3.9's ``mj_geomDistance`` returns 0.0 for separated mesh/box pairs, so there the
environments must measure with the GJK query (:func:`psf_gym.envs.distance.make_distance_query`).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import psf_gym.envs  # noqa: F401
from psf_gym.envs import ENV_IDS
from psf_gym.envs.distance import DistanceQuery, mj_distance_reliable
from psf_gym.envs.hull_distance import HullDistanceQuery

pytestmark = pytest.mark.robosuite


def test_version_rule():
    assert not mj_distance_reliable("3.9.0") and not mj_distance_reliable("3.3.7")
    assert mj_distance_reliable("3.10.0") and mj_distance_reliable("4.0.1")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_min_distance_matches_brute_force_gjk(env_id):
    env = gym.make(env_id)
    base = env.unwrapped
    want = HullDistanceQuery if not mj_distance_reliable() else DistanceQuery
    assert type(base._dist) is want
    rng = np.random.default_rng(0)
    for seed in range(2):
        env.reset(seed=seed)
        # Link 1 sits 0.141 m above the table, every obstacle starts >= 0.25 m away: what
        # MuJoCo 3.9's own call reads as 0.0.
        assert base.min_distance() > 0.1
        for _ in range(15):
            *_, info = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        # An independent brute-force GJK over every pair must give the same minimum.
        ref = HullDistanceQuery(base.model, base.robot_geom_ids, base.obstacle_geom_ids,
                                base._dist.cutoff)
        brute = float(ref.pairwise(base.data).min())
        assert base.min_distance() == pytest.approx(min(brute, ref.cutoff), abs=1e-9)
        assert info["min_distance"] > 0.0
    env.close()
