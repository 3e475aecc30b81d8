"""Simulated depth sensing: obstacle point clouds by ray casting (``mujoco.mj_multiRay``).

Each fixed viewpoint is a pinhole camera casting one ray per pixel. Rays see obstacle geoms
(group ``scene.OBSTACLE_GROUP``, the table included) and, when ``robot_occludes`` is true, the
FR3's collision geoms (group 3) so that the arm shadows what lies behind it as on a real
sensor; hits on robot bodies are then removed ("robot filtering"), so the cloud holds obstacle
points only. Points farther than ``max_range`` are dropped.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from psf_gym.envs import scene
from psf_gym.errors import InvalidParameterError


class Viewpoint(NamedTuple):
    """A fixed camera: optical centre (3,) [m] looking at ``target`` (3,) [m], z up."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]


DEFAULT_VIEWPOINTS = (
    Viewpoint((1.5, -1.3, 1.4), (0.1, 0.0, 0.35)),
    Viewpoint((-0.8, 1.5, 1.4), (0.1, 0.0, 0.35)),
)


def ray_directions(view: Viewpoint, width: int, height: int, fovy_deg: float) -> np.ndarray:
    """Unit ray directions (height*width, 3) of a pinhole camera, row-major pixels."""
    pos, tgt = np.asarray(view.position, float), np.asarray(view.target, float)
    fwd = tgt - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise InvalidParameterError("viewpoint must not look straight up or down")
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    u = (np.arange(width) + 0.5 - width / 2) / f
    v = (np.arange(height) + 0.5 - height / 2) / f
    uu, vv = np.meshgrid(u, -v)
    d = fwd + uu[..., None] * right + vv[..., None] * up
    d = d.reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


class DepthSensor:
    """Depth point cloud of the obstacles from fixed viewpoints.

    Args:
        model: Scene model.
        robot_bodies: FR3 body ids whose hits are removed.
        viewpoints: One or more :class:`Viewpoint`.
        width, height: Rays per viewpoint along each image axis.
        fovy_deg: Vertical field of view [deg].
        max_range: Hits farther than this are dropped [m].
        robot_occludes: Cast rays against the robot too (then filter its hits).
    """

    def __init__(self, model: mujoco.MjModel, robot_bodies, viewpoints=DEFAULT_VIEWPOINTS,
                 width: int = 64, height: int = 48, fovy_deg: float = 70.0,
                 max_range: float = 4.0, robot_occludes: bool = True):
        if width < 1 or height < 1 or not 0 < fovy_deg < 180 or max_range <= 0:
            raise InvalidParameterError(
                "need width, height >= 1, 0 < fovy_deg < 180 and max_range > 0")
        if len(viewpoints) == 0:
            raise InvalidParameterError("at least one viewpoint is needed")
        self.model = model
        self.viewpoints = tuple(Viewpoint(*v) for v in viewpoints)
        self.max_range = float(max_range)
        self.directions = [ray_directions(v, width, height, fovy_deg) for v in self.viewpoints]
        groups = np.zeros(6, dtype=np.uint8)
        groups[scene.OBSTACLE_GROUP] = 1
        if robot_occludes:
            groups[3] = 1  # FR3 collision geoms
        self._groups = groups
        is_robot = np.zeros(model.nbody, dtype=bool)
        is_robot[np.asarray(robot_bodies, dtype=np.int64)] = True
        self._robot_geom = is_robot[model.geom_bodyid]
        n = width * height
        self._geomid = np.empty(n, dtype=np.int32)
        self._dist = np.empty(n, dtype=np.float64)

    def point_cloud(self, data: mujoco.MjData) -> np.ndarray:
        """Obstacle points (N, 3) [m] in the world frame for ``data``'s current kinematics."""
        clouds = []
        for view, dirs in zip(self.viewpoints, self.directions, strict=True):
            pnt = np.asarray(view.position, dtype=np.float64)
            mujoco.mj_multiRay(self.model, data, pnt, dirs.reshape(-1), self._groups, 1, -1,
                               self._geomid, self._dist, None, dirs.shape[0], self.max_range)
            hit = (self._dist >= 0) & (self._dist <= self.max_range)
            hit &= ~self._robot_geom[np.maximum(self._geomid, 0)]
            clouds.append(pnt + self._dist[hit, None] * dirs[hit])
        return np.concatenate(clouds, axis=0)
