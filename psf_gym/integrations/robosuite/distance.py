"""True distance between the protected robot geoms and the static obstacles of a scene.

Broad phase: :func:`psf_gym.envs.distance.sorted_candidates` (bounding sphere of each robot
geom against each obstacle's box, visited in increasing bound: branch and bound, exact).
Narrow phase: the certified GJK of :mod:`._gjk` on the geoms as MuJoCo collides them (mesh
geoms are the hull of their vertices), not ``mj_geomDistance``, which returns spurious
zeros for separated mesh/box pairs in MuJoCo <= 3.9 (google-deepmind/mujoco#3383). A plane
is its half-space (exact). Where GJK finds the sets touching, the value is
``min(mj_geomDistance, 0)``: MuJoCo's penetration depth, never a positive number.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from psf_gym.envs.distance import sorted_candidates
from psf_gym.errors import InvalidParameterError
from psf_gym.integrations.robosuite import _gjk
from psf_gym.integrations.robosuite.robot import geom_vertices

_KINDS = {
    int(mujoco.mjtGeom.mjGEOM_BOX): _gjk.BOX,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): _gjk.SPHERE,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): _gjk.CAPSULE,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): _gjk.CYLINDER,
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): _gjk.ELLIPSOID,
    int(mujoco.mjtGeom.mjGEOM_MESH): _gjk.MESH,
}
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_NO_MESH = np.zeros((1, 3))


def hull_vertices(model: mujoco.MjModel, gid: int) -> np.ndarray:
    """Vertices (V, 3) of the convex hull of a robot geom, in its frame [m]."""
    verts, _ = geom_vertices(model, gid)
    if len(verts) > 16:
        verts = verts[ConvexHull(verts).vertices]
    return np.ascontiguousarray(verts)


class SceneDistance:
    """Exact minimum signed distance [m] between robot geoms and static obstacle geoms.

    Args:
        model: The robosuite ``MjModel``.
        robot_geoms: (R,) protected robot geom ids (mesh, box or rounded primitives).
        obstacle_geoms: (K,) obstacle geom ids (static: see :meth:`set_scene`).
        cutoff: Saturation [m]; results are ``min(cutoff, d)``.
    """

    def __init__(self, model: mujoco.MjModel, robot_geoms, obstacle_geoms,
                 cutoff: float = 0.5) -> None:
        if not np.isfinite(cutoff) or cutoff <= 0:
            raise InvalidParameterError(f"cutoff must be a finite distance > 0 [m], got {cutoff}")
        self.model, self.cutoff = model, float(cutoff)
        self.robot = np.ascontiguousarray(robot_geoms, dtype=np.int64)
        self.obstacles = np.ascontiguousarray(obstacle_geoms, dtype=np.int64)
        for o in self.obstacles.tolist():
            if int(model.geom_type[o]) not in _KINDS and model.geom_type[o] != _PLANE:
                raise InvalidParameterError(
                    f"obstacle geom {model.geom(o).name!r} has type {int(model.geom_type[o])}; "
                    "valid: plane, box, sphere, capsule, cylinder, ellipsoid, mesh")
        counts = np.zeros(model.ngeom + 1, dtype=np.int64)
        hulls = {int(g): hull_vertices(model, int(g)) for g in self.robot}
        for g, v in hulls.items():
            counts[g + 1] = len(v)
        self._robot_start = np.cumsum(counts)
        self._robot_verts = np.zeros((max(int(self._robot_start[-1]), 1), 3))
        for g, v in hulls.items():
            self._robot_verts[self._robot_start[g]:self._robot_start[g + 1]] = v
        self._obst_index = np.full(model.ngeom, -1, dtype=np.int64)
        self._obst_index[self.obstacles] = np.arange(self.obstacles.size)
        self._ready = False

    def set_scene(self, data: mujoco.MjData) -> None:
        """Store the obstacles' world poses from ``data`` (kinematics up to date)."""
        m, k = self.model, self.obstacles.size
        self._kinds = np.zeros(k, dtype=np.int64)
        self._prms = np.zeros((k, 15))
        meshes, starts = [], [0]
        for i, o in enumerate(self.obstacles.tolist()):
            pos, rot = data.geom_xpos[o].copy(), data.geom_xmat[o].reshape(3, 3).copy()
            kind = int(m.geom_type[o])
            if kind == _PLANE:
                self._kinds[i] = _gjk.PLANE
                self._prms[i, :6] = np.concatenate([pos, rot[:, 2]])
            else:
                self._kinds[i] = _KINDS[kind]
                self._prms[i] = np.concatenate([pos, rot.ravel(), m.geom_size[o]])
            if self._kinds[i] == _gjk.MESH:
                meshes.append(hull_vertices(m, o) @ rot.T + pos)
            starts.append(starts[-1] + (len(meshes[-1]) if self._kinds[i] == _gjk.MESH else 0))
        self._mesh_start = np.asarray(starts, dtype=np.int64)
        self._mesh_verts = np.ascontiguousarray(np.concatenate(meshes)) if meshes else _NO_MESH
        self._ready = True

    def _run(self, data, cand, best):
        d, r, o = _gjk.scene_min_distance(
            data.geom_xpos, data.geom_xmat, cand, self._robot_start, self._robot_verts,
            self._obst_index, self._kinds, self._prms, self._mesh_start, self._mesh_verts, best)
        if r >= 0 and self._kinds[self._obst_index[o]] != _gjk.PLANE:
            # In contact: the depth (a negative distance) from MuJoCo, never above 0.
            d = min(d, float(mujoco.mj_geomDistance(self.model, data, r, o, 0.0, None)))
        return d

    def pair_distance(self, data: mujoco.MjData, r: int, o: int) -> float:
        """Signed distance [m] of one (robot geom, obstacle) pair at ``data``."""
        if not self._ready:
            self.set_scene(data)
        return self._run(data, np.array([[-np.inf, r, o]], dtype=np.float64), np.inf)

    def min_distance(self, data: mujoco.MjData, best: float | None = None) -> float:
        """Smallest signed distance [m] at ``data``, at most ``best`` (default the cutoff)."""
        best = self.cutoff if best is None else min(float(best), self.cutoff)
        if not self._ready:
            self.set_scene(data)
        cand = sorted_candidates(data.geom_xpos, data.geom_xmat, self.model.geom_aabb,
                                 self.robot, self.obstacles, best)
        return self._run(data, cand, best) if cand.shape[0] else best

    def pairwise(self, data: mujoco.MjData) -> np.ndarray:
        """All pair distances (R, K) [m], each ``min(cutoff, d)`` (brute force, for tests)."""
        return np.array([[min(self.cutoff, self.pair_distance(data, int(r), int(o)))
                          for o in self.obstacles] for r in self.robot])
