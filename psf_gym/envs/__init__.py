"""Gymnasium environments of psf-gym: FR3 reaching among static and moving obstacles.

Importing this package registers::

    gym.make("psf_gym/FR3ReachClutter-v0")   # static boxes/spheres on a table
    gym.make("psf_gym/FR3ReachDynamic-v0")   # moving spheres and a ball-carrying arm

with string entry points (MuJoCo is only imported when an environment is made) and a
500-step time limit (5 s at the default 100 Hz control rate). It also registers the robosuite
ids of :data:`ROBOSUITE_ENV_IDS` (``psf_gym/RobosuiteLift-Panda-v0``, ...,
``psf_gym/FR3ReachDynamicUR5e-v0``: FR3ReachDynamic with robosuite's UR5e as the obstacle arm,
500 steps); robosuite is imported only when one of them is made, and they need the
``robosuite`` extra (the UR5e id only robosuite's asset files).
"""

from __future__ import annotations

import gymnasium as gym

ENV_IDS = ("psf_gym/FR3ReachClutter-v0", "psf_gym/FR3ReachDynamic-v0")
MAX_EPISODE_STEPS = 500

_ENTRY_POINTS = {
    "psf_gym/FR3ReachClutter-v0": "psf_gym.envs.fr3_reach:FR3ReachClutterEnv",
    "psf_gym/FR3ReachDynamic-v0": "psf_gym.envs.fr3_reach:FR3ReachDynamicEnv",
}


def register_envs() -> None:
    """Register every id of :data:`ENV_IDS` (idempotent)."""
    for env_id, entry in _ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=MAX_EPISODE_STEPS)


register_envs()

from psf_gym.integrations.robosuite import ROBOSUITE_ENV_IDS  # noqa: E402
from psf_gym.integrations.robosuite import register as _register_robosuite  # noqa: E402

_register_robosuite()  # string entry points: robosuite is imported only by gym.make


def __getattr__(name: str):
    if name in ("FR3ReachEnv", "FR3ReachClutterEnv", "FR3ReachDynamicEnv"):
        from psf_gym.envs import fr3_reach

        return getattr(fr3_reach, name)
    raise AttributeError(f"module 'psf_gym.envs' has no attribute {name!r}")


__all__ = ["ENV_IDS", "MAX_EPISODE_STEPS", "ROBOSUITE_ENV_IDS", "FR3ReachClutterEnv",
           "FR3ReachDynamicEnv", "FR3ReachEnv", "register_envs"]
