"""Shared fixtures of the robosuite integration tests (each module skips without the extra)."""

from __future__ import annotations

import warnings

import pytest


@pytest.fixture(scope="session")
def lift():
    """One Lift adapter for the session (a robosuite build takes seconds)."""
    from psf_gym.integrations.robosuite import make_robosuite_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_robosuite_env("Lift", horizon=200)
    yield env
    env.close()
