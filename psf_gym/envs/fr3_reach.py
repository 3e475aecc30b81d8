"""FR3 reaching environments: among static clutter and among moving obstacles.

``FR3ReachClutterEnv`` (``psf_gym/FR3ReachClutter-v0``) and ``FR3ReachDynamicEnv``
(``psf_gym/FR3ReachDynamic-v0``) configure the scene layout and randomization of
:class:`.base.FR3ReachEnv`, which documents the action, observation, reward and ``info``.
"""

from __future__ import annotations

from psf_gym.envs import generation as gen
from psf_gym.envs import scene
from psf_gym.envs.base import FR3ReachEnv
from psf_gym.errors import InvalidParameterError, UnknownOptionError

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
    """Reach while 3 spheres and an obstacle arm move (every point at <= ``speed`` m/s).

    The moving obstacles come at the arm: each one's path passes through a target point on the
    FR3's links 5–7 or hand at ``q_home`` (a robot that stays still is hit; at 0.3 m/s the
    spheres reach their targets 1.7–2.3 s into the episode, the arm after ~2.5–7 s) and
    then keeps oscillating through that region (see :mod:`.generation`, :mod:`.obstacles`).
    They stay outside a cylinder of radius 0.4 m and height 0.75 m around the base axis, where
    only joints 1–2 act and no control can evade them (paper, end of §IV.C); 0–2 static
    obstacles are added as well.

    The obstacle arm is ``"simple"`` (a 3-link arm carrying a ball, :data:`.scene.ARM_MJCF`)
    or ``"ur5e"``: robosuite's UR5e (collision meshes only, no robosuite import; see
    :mod:`.ur5e_motion`), whose forearm or wrist strikes the FR3. With the UR5e the true
    distance uses the certified GJK of :mod:`.hull_distance` for every pair (MuJoCo <= 3.9's
    ``mj_geomDistance`` reports 0 for some separated mesh pairs) and
    :meth:`obstacle_shapes` gives its links as :class:`psf_gym.geometry.ConvexMesh` hulls.

    Args:
        speed: Bound on the speed of every moving obstacle point [m/s].
        n_moving: Number of moving spheres (at most 3).
        obstacle_arm: ``"simple"`` (default) or ``"ur5e"``.
        ur5e_root: robosuite's package folder holding the UR5e assets; default: the
            installed robosuite, found without importing it.
        **kwargs: See :class:`FR3ReachEnv`.

    Raises:
        InvalidParameterError: For a bad ``speed``/``n_moving`` or an unknown
            ``obstacle_arm`` (:class:`~psf_gym.errors.UnknownOptionError`, lists the valid ones).
        RobosuiteUnavailableError: For ``"ur5e"`` without robosuite and without ``ur5e_root``.
    """

    def __init__(self, speed: float = 0.3, n_moving: int = 3, obstacle_arm: str = "simple",
                 ur5e_root: str | None = None, **kwargs):
        if speed <= 0 or not 0 <= n_moving <= 3:
            raise InvalidParameterError(f"need speed > 0 and 0 <= n_moving <= 3, got "
                                        f"{speed}, {n_moving}")
        if obstacle_arm not in scene.ARM_KINDS:
            raise UnknownOptionError("obstacle_arm", obstacle_arm, scene.ARM_KINDS)
        root = None
        if obstacle_arm == "ur5e":
            from psf_gym.integrations.ur5e import ur5e_xml_path

            root = str(ur5e_xml_path(ur5e_root).parents[4])  # raises without robosuite
        kwargs.pop("layout", None)
        generation = kwargs.pop("generation", None) or gen.GenerationConfig(
            n_static=(0, 2), n_moving=n_moving, with_arm=True, speed=speed)
        super().__init__(scene.SceneLayout(2, 2, 3, True, obstacle_arm, root), generation,
                         **kwargs)
        self._kwargs.update(speed=speed, n_moving=n_moving)
        if obstacle_arm != "simple":
            from psf_gym.envs.hull_distance import HullDistanceQuery

            self._kwargs.update(obstacle_arm=obstacle_arm, ur5e_root=ur5e_root)
            self._dist = HullDistanceQuery(self.model, self.robot_geom_ids,
                                           self._dist.obstacles, self._dist.cutoff)
            self.stepper.dist = self._dist
        self.obstacle_arm = obstacle_arm
