"""FR3 reaching environments: among static clutter and among moving obstacles.

``FR3ReachClutterEnv`` (``psf_gym/FR3ReachClutter-v0``) and ``FR3ReachDynamicEnv``
(``psf_gym/FR3ReachDynamic-v0``) configure the scene layout and randomization of
:class:`.base.FR3ReachEnv`, which documents the action, observation, reward and ``info``.
"""

from __future__ import annotations

from psf_gym.envs import generation as gen
from psf_gym.envs import scene
from psf_gym.envs.base import FR3ReachEnv
from psf_gym.errors import InvalidParameterError

__all__ = ["FR3ReachClutterEnv", "FR3ReachDynamicEnv", "FR3ReachEnv"]


class FR3ReachClutterEnv(FR3ReachEnv):
    """Reach among 4–8 static boxes and spheres on and above a table (see :mod:`.generation`).

    Args:
        n_obstacles: Inclusive range of static obstacles per scene (at most 14 slots).
        **kwargs: See :class:`FR3ReachEnv`.
    """

    def __init__(self, n_obstacles: tuple[int, int] = (4, 8), **kwargs):
        kwargs.pop("layout", None)
        generation = kwargs.pop("generation", None) or gen.GenerationConfig(
            n_static=tuple(n_obstacles))
        super().__init__(scene.SceneLayout(8, 6, 0, False), generation, **kwargs)


class FR3ReachDynamicEnv(FR3ReachEnv):
    """Reach while 3 spheres and a ball-carrying arm move (every point at <= ``speed`` m/s).

    The moving obstacles come at the arm: each one's path passes through a target point on the
    FR3's links 5–7 or hand at ``q_home`` (a robot that stays still is hit; at 0.3 m/s the
    spheres reach their targets 1.7–2.3 s into the episode, the arm's ball after ~2.5–7 s) and
    then keeps oscillating through that region (see :mod:`.generation`, :mod:`.obstacles`).
    They stay outside a cylinder of radius 0.4 m and height 0.75 m around the base axis, where
    only joints 1–2 act and no control can evade them (paper, end of §IV.C); 0–2 static
    obstacles are added as well.

    Args:
        speed: Bound on the speed of every moving obstacle point [m/s].
        n_moving: Number of moving spheres (at most 3).
        **kwargs: See :class:`FR3ReachEnv`.
    """

    def __init__(self, speed: float = 0.3, n_moving: int = 3, **kwargs):
        if speed <= 0 or not 0 <= n_moving <= 3:
            raise InvalidParameterError(f"need speed > 0 and 0 <= n_moving <= 3, got "
                                        f"{speed}, {n_moving}")
        kwargs.pop("layout", None)
        generation = kwargs.pop("generation", None) or gen.GenerationConfig(
            n_static=(0, 2), n_moving=n_moving, with_arm=True, speed=speed)
        super().__init__(scene.SceneLayout(2, 2, 3, True), generation, **kwargs)
        self._kwargs.update(speed=speed, n_moving=n_moving)
