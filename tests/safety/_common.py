"""Shared settings of the CI-sized safety suite (split by scene so that xdist runs them side by
side)."""

from __future__ import annotations

from psf_gym.envs import ENV_IDS
from psf_gym.safety_suite import run_episode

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


def episodes(env_id, controllers, filter_on, control, seeds, max_steps):
    """One episode per (controller, seed). Unfiltered runs only ask whether the controller
    collides, so they end at the first collision."""
    wrapper_kwargs = {"resolution": RESOLUTION[env_id]}
    return [
        run_episode(env_id, c, filter_on=filter_on, seed=s, control=control,
                    max_steps=max_steps, wrapper_kwargs=wrapper_kwargs,
                    stop_on_collision=not filter_on)
        for c in controllers
        for s in seeds
    ]
