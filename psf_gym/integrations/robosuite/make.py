"""Building psf-gym environments from robosuite tasks, and the registered entry points.

Wrap any robosuite task (the filter is optional)::

    from psf_gym.integrations.robosuite import make_robosuite_env
    env = make_robosuite_env("Lift", robots="Panda", safety=True,
                             wrapper_kwargs={"resolution": 0.02})

or, after :func:`psf_gym.integrations.robosuite.register`,
``gym.make("psf_gym/RobosuiteLift-Panda-v0")`` (unfiltered; wrap it in
:class:`~psf_gym.wrappers.PSFSafetyWrapper`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from psf_gym.integrations.robosuite.adapter import RobosuiteAdapter


def make_robosuite_env(
    env_name: str, robots: str = "Panda", *, safety: bool = False,
    wrapper_kwargs: dict | None = None, **adapter_kwargs: Any,
) -> gym.Env:
    """A robosuite task as a psf-gym env, optionally inside ``PSFSafetyWrapper``.

    Args:
        env_name: Any robosuite manipulation env with a single arm (``"Lift"``,
            ``"Stack"``, ``"PickPlaceCan"``, ``"NutAssemblySquare"``, ...).
        robots: The robot (``"Panda"``).
        safety: Wrap the adapter in :class:`~psf_gym.wrappers.PSFSafetyWrapper`.
        wrapper_kwargs: Keyword arguments of the wrapper.
        **adapter_kwargs: Keyword arguments of :class:`RobosuiteAdapter` (and, through it,
            of ``robosuite.make``).
    """
    env = RobosuiteAdapter(env_name, robots, **adapter_kwargs)
    if not safety:
        return env
    from psf_gym.wrappers import PSFSafetyWrapper

    return PSFSafetyWrapper(env, **(wrapper_kwargs or {}))


def lift_panda(**kwargs: Any) -> RobosuiteAdapter:
    """Entry point of ``psf_gym/RobosuiteLift-Panda-v0``."""
    return RobosuiteAdapter("Lift", "Panda", **kwargs)


def stack_panda(**kwargs: Any) -> RobosuiteAdapter:
    """Entry point of ``psf_gym/RobosuiteStack-Panda-v0``."""
    return RobosuiteAdapter("Stack", "Panda", **kwargs)
