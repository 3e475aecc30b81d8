"""robosuite integration: the same full-body PSF filter on robosuite's manipulation tasks.

Needs the ``robosuite`` extra (robosuite 1.5.2, MuJoCo <= 3.9.0). Importing this package
does not import robosuite; :func:`register` adds the Gymnasium ids of
:data:`ROBOSUITE_ENV_IDS` with string entry points, so robosuite is only imported when one
is made. Modules: :mod:`.adapter` (the env), :mod:`.robot` (the Panda model),
:mod:`.contact` (the contact policy), :mod:`.shapes` (scene geoms as shapes),
:mod:`.controller` (the joint velocity controller), :mod:`.make` (construction).
"""

from __future__ import annotations

import gymnasium as gym

ROBOSUITE_ENV_IDS = ("psf_gym/RobosuiteLift-Panda-v0", "psf_gym/RobosuiteStack-Panda-v0",
                     "psf_gym/FR3ReachDynamicUR5e-v0")
_ENTRY_POINTS = {
    "psf_gym/RobosuiteLift-Panda-v0": "psf_gym.integrations.robosuite.make:lift_panda",
    "psf_gym/RobosuiteStack-Panda-v0": "psf_gym.integrations.robosuite.make:stack_panda",
    # FR3ReachDynamic with robosuite's UR5e as the obstacle arm (its assets, no import).
    "psf_gym/FR3ReachDynamicUR5e-v0": "psf_gym.envs.fr3_reach:FR3ReachDynamicEnv",
}
_EXTRA = {"psf_gym/FR3ReachDynamicUR5e-v0": {"kwargs": {"obstacle_arm": "ur5e"},
                                             "max_episode_steps": 500}}
_LAZY = {
    "RobosuiteAdapter": "psf_gym.integrations.robosuite.adapter",
    "make_robosuite_env": "psf_gym.integrations.robosuite.make",
    "ContactPolicy": "psf_gym.integrations.robosuite.contact",
    "contact_policy": "psf_gym.integrations.robosuite.contact",
    "panda_robot": "psf_gym.integrations.robosuite.robot",
    "RobosuiteUnavailableError": "psf_gym.integrations.robosuite._compat",
}


def register() -> None:
    """Register every id of :data:`ROBOSUITE_ENV_IDS` (idempotent; imports no robosuite)."""
    for env_id, entry in _ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, **_EXTRA.get(env_id, {}))


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ROBOSUITE_ENV_IDS", *_LAZY, "register"]
