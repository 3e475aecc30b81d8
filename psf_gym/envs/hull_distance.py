"""True robot–obstacle distance with a certified GJK narrow phase (mesh obstacles included).

:class:`.distance.DistanceQuery` uses ``mujoco.mj_geomDistance`` for the narrow phase, which on
MuJoCo <= 3.9 returns exactly 0.0 for some clearly separated mesh pairs
(google-deepmind/mujoco#3383). Scenes with mesh obstacles (the UR5e obstacle arm) therefore use
:class:`HullDistanceQuery`: the same exact branch and bound
(:func:`.distance.sorted_candidates_multi`), but every candidate pair is measured by the
certified GJK of :mod:`psf_gym.integrations.robosuite._gjk` (reused, not rewritten) between the
convex hull of the robot geom's vertices and the obstacle geom as MuJoCo collides it (box,
sphere, capsule, cylinder, ellipsoid, or the hull of a mesh). Where GJK finds the sets
touching, the value is ``min(mj_geomDistance, 0)``: MuJoCo's penetration depth, never positive.
Importing this module does not import robosuite (only its numba GJK kernels and asset-free
helpers of this package).
"""

from __future__ import annotations

import mujoco
import numba as nb
import numpy as np

from psf_gym.envs.distance import DistanceQuery, sorted_candidates, sorted_candidates_multi
from psf_gym.errors import InvalidParameterError
from psf_gym.integrations.robosuite import _gjk
from psf_gym.integrations.robosuite.distance import hull_vertices

_CODES = {
    int(mujoco.mjtGeom.mjGEOM_BOX): _gjk.BOX,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): _gjk.SPHERE,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): _gjk.CAPSULE,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): _gjk.CYLINDER,
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): _gjk.ELLIPSOID,
    int(mujoco.mjtGeom.mjGEOM_MESH): _gjk.MESH,
}
_hull_cache: dict[tuple, np.ndarray] = {}


def geom_hull(model: mujoco.MjModel, gid: int) -> np.ndarray:
    """Vertices (V, 3) of the convex hull of a geom, in the geom's frame [m].

    Mesh hulls are cached; primitives (box, capsule, ...) give the vertex sets of
    :func:`psf_gym.integrations.robosuite.robot.geom_vertices` (exact for a box).
    """
    if int(model.geom_type[gid]) != int(mujoco.mjtGeom.mjGEOM_MESH):
        return hull_vertices(model, gid)
    mid = int(model.geom_dataid[gid])
    adr, num = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
    # Model copies share their meshes: key by the mesh's name and vertex data.
    key = (model.mesh(mid).name, num, hash(model.mesh_vert[adr:adr + num].tobytes()))
    hull = _hull_cache.get(key)
    if hull is None:
        hull = _hull_cache[key] = hull_vertices(model, gid)
    return hull


def enclosing_polytope(verts: np.ndarray, tol: float = 0.005) -> np.ndarray:
    """Vertices of a polytope with few faces that contains ``hull(verts)`` (V, 3) [m].

    The hull of ``n`` farthest-point samples gives the face normals; each face is then pushed
    out to the support value of all of ``verts`` along its normal, so the intersection of
    those half-spaces contains every vertex (conservative by construction). ``n`` grows until
    no polytope vertex lies more than ``tol`` [m] outside ``hull(verts)``; meshes with few hull
    vertices are returned as they are.
    """
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    from psf_gym.geometry import ConvexMesh

    verts = np.asarray(verts, dtype=np.float64)
    exact = ConvexMesh(verts)
    centre = verts.mean(axis=0)
    picked = [int(np.argmax(np.linalg.norm(verts - centre, axis=1)))]
    gap = np.linalg.norm(verts - verts[picked[0]], axis=1)
    for n in (24, 32, 48, 64, 96):
        if n >= len(verts):
            break
        while len(picked) < n:  # farthest-point sampling, continued across rounds
            picked.append(int(np.argmax(gap)))
            gap = np.minimum(gap, np.linalg.norm(verts - verts[picked[-1]], axis=1))
        normals = ConvexHull(verts[picked]).equations[:, :3]
        # The support of every vertex along each normal (+1 um against round-off of the
        # intersection, which must not cut a vertex off).
        offsets = (verts @ normals.T).max(axis=0) + 1e-6
        poly = HalfspaceIntersection(np.column_stack([normals, -offsets]), centre).intersections
        if len(poly) >= len(verts):
            break
        if float(exact.signed_distance(poly).max()) <= tol:
            return np.ascontiguousarray(poly)
    return verts


_shape_cache: dict[tuple, object] = {}


def posed_mesh(local, rotation: np.ndarray, position: np.ndarray):
    """``local.transformed(position, rotation)`` for a :class:`~psf_gym.geometry.ConvexMesh`,
    without re-running qhull (~2 ms per call): its packed planes ``n.x + d <= 0``, triangles
    and vertices (the documented ``MESH`` layout of :mod:`psf_gym._kernels`) are moved instead.

    Args:
        local: A ConvexMesh.
        rotation: (3, 3) rotation matrix.
        position: (3,) translation [m].
    """
    from psf_gym.geometry import ConvexMesh

    prm = local._prm
    n_f = int(prm[0])
    v0 = 1 + 13 * n_f
    planes = prm[1:1 + 4 * n_f].reshape(n_f, 4)
    normals = planes[:, :3] @ rotation.T
    # the triangles' corners and the hull's vertices: points, moved alike
    points = np.concatenate([prm[1 + 4 * n_f:v0], prm[v0 + 1:]]).reshape(-1, 3)
    points = (points @ rotation.T + position).ravel()
    packed = np.concatenate([[n_f], np.column_stack(
        [normals, planes[:, 3] - normals @ position]).ravel(), points[:9 * n_f], prm[v0:v0 + 1],
        points[9 * n_f:]])
    out = object.__new__(ConvexMesh)
    for name, value in (("vertices", local.vertices @ rotation.T + position), ("_prm", packed)):
        value.setflags(write=False)
        object.__setattr__(out, name, value)
    return out


def mesh_shape(model: mujoco.MjModel, data: mujoco.MjData, gid: int):
    """Geom ``gid`` at ``data``'s pose as a ConvexMesh of its :func:`enclosing_polytope`."""
    from psf_gym.geometry import ConvexMesh

    local = geom_hull(model, gid)
    key = (local.shape[0], hash(local.tobytes()))
    shape = _shape_cache.get(key)
    if shape is None:
        shape = _shape_cache[key] = ConvexMesh(enclosing_polytope(local))
    return posed_mesh(shape, data.geom_xmat[gid].reshape(3, 3), data.geom_xpos[gid])


def world_hull(model: mujoco.MjModel, data: mujoco.MjData, gid: int) -> np.ndarray:
    """Hull vertices (V, 3) of geom ``gid`` at ``data``'s pose, world frame [m]."""
    rot = data.geom_xmat[gid].reshape(3, 3)
    return geom_hull(model, gid) @ rot.T + data.geom_xpos[gid]


@nb.njit(cache=True, fastmath=False)
def _posed(verts, xpos, xmat):
    out = np.empty_like(verts)
    for i in range(verts.shape[0]):
        for a in range(3):
            out[i, a] = xpos[a] + (xmat[3 * a] * verts[i, 0] + xmat[3 * a + 1] * verts[i, 1]
                                   + xmat[3 * a + 2] * verts[i, 2])
    return out


@nb.njit(cache=True, fastmath=False)
def hull_min_distance(xpos, xmat, size, cand, start, verts, codes, best):
    """Branch and bound over sorted candidate pairs, narrow phase by ``gjk_bracket``.

    Args:
        xpos, xmat: (S, ngeom, 3) and (S, ngeom, 9) geom poses of S configurations [m].
        size: ``model.geom_size`` (ngeom, 3) [m].
        cand: (M, 4) rows ``(lower bound, configuration, robot geom, obstacle geom)`` sorted.
        start, verts: offsets (ngeom + 1,) of each geom's local hull vertices in ``verts``
            (V, 3) (robot geoms and mesh obstacles; empty ranges otherwise).
        codes: (ngeom,) :mod:`._gjk` shape code of each obstacle geom (-1 otherwise).
        best: Upper bound to start from [m].

    Returns:
        ``(best, s, r, o)``: the smallest distance [m] and, if it is a contact (``best <= 0``),
        the touching pair in configuration ``s`` (else ``-1, -1, -1``).
    """
    touch_s, touch_r, touch_o = -1, -1, -1
    prm = np.zeros(15)
    dummy = np.zeros((1, 3))
    for c in range(cand.shape[0]):
        if cand[c, 0] >= best:
            break
        s, r, o = int(cand[c, 1]), int(cand[c, 2]), int(cand[c, 3])
        pts = _posed(verts[start[r]:start[r + 1]], xpos[s, r], xmat[s, r])
        code = codes[o]
        prm[0:3] = xpos[s, o]
        prm[3:12] = xmat[s, o]
        prm[12:15] = size[o]
        mesh = _posed(verts[start[o]:start[o + 1]], xpos[s, o], xmat[s, o]) \
            if code == _gjk.MESH else dummy
        lower, upper = _gjk.gjk_bracket(pts, code, prm, mesh)
        d = _gjk.bracket_distance(lower, upper)
        if d < best:
            best = d
            if d <= 0.0:
                touch_s, touch_r, touch_o = s, r, o
    return best, touch_s, touch_r, touch_o


class HullDistanceQuery(DistanceQuery):
    """:class:`.distance.DistanceQuery` with the certified GJK narrow phase (same API).

    Args:
        model: The scene model.
        robot_geoms: (R,) robot collision geom ids (any type with a vertex set).
        obstacle_geoms: (K,) obstacle geom ids: box, sphere, capsule, cylinder, ellipsoid or
            mesh.
        cutoff: Saturation distance [m]; results are ``min(cutoff, d)``.

    Raises:
        InvalidParameterError: For an obstacle geom of another type (plane, height field).
    """

    def __init__(self, model: mujoco.MjModel, robot_geoms, obstacle_geoms, cutoff: float = 0.5):
        self._codes = np.full(model.ngeom, -1, dtype=np.int64)
        hulls = {int(g): hull_vertices(model, int(g)) for g in np.asarray(robot_geoms).tolist()}
        mesh = int(mujoco.mjtGeom.mjGEOM_MESH)
        hulls.update({g: geom_hull(model, g) for g in range(model.ngeom)
                      if int(model.geom_type[g]) == mesh and g not in hulls})
        counts = np.zeros(model.ngeom + 1, dtype=np.int64)
        for g, v in hulls.items():
            counts[g + 1] = len(v)
        self._start = np.cumsum(counts)
        self._verts = np.zeros((max(int(self._start[-1]), 1), 3))
        for g, v in hulls.items():
            self._verts[self._start[g]:self._start[g + 1]] = v
        super().__init__(model, robot_geoms, obstacle_geoms, cutoff)

    def set_obstacles(self, obstacle_geoms) -> None:
        """Replace the obstacle geom ids, shape (K,)."""
        ids = np.ascontiguousarray(obstacle_geoms, dtype=np.int64)
        for o in ids.tolist():
            if int(self.model.geom_type[o]) not in _CODES:
                raise InvalidParameterError(
                    f"obstacle geom {self.model.geom(o).name!r} has type "
                    f"{int(self.model.geom_type[o])}; valid: box, sphere, capsule, cylinder, "
                    "ellipsoid, mesh")
            self._codes[o] = _CODES[int(self.model.geom_type[o])]
        super().set_obstacles(ids)

    def _narrow(self, datas, xpos, xmat, cand, best) -> float:
        d, s, r, o = hull_min_distance(xpos, xmat, self.model.geom_size, cand, self._start,
                                       self._verts, self._codes, best)
        if s >= 0:  # in contact: the depth (a negative distance) from MuJoCo, never above 0
            d = min(d, float(mujoco.mj_geomDistance(self.model, datas[s], r, o, 0.0, None)))
        return d

    def min_distance(self, data: mujoco.MjData, best: float | None = None) -> float:
        """Smallest signed distance [m] at ``data``'s kinematics, at most ``best``."""
        best = self.cutoff if best is None else min(float(best), self.cutoff)
        if self._empty:
            return best
        m = self.model
        cand = sorted_candidates(data.geom_xpos, data.geom_xmat, m.geom_aabb, self.robot,
                                 self.obstacles, best)
        if not cand.shape[0]:
            return best
        rows = np.empty((cand.shape[0], 4))
        rows[:, 0], rows[:, 1], rows[:, 2:] = cand[:, 0], 0.0, cand[:, 1:]
        return self._narrow([data], data.geom_xpos[None], data.geom_xmat[None], rows, best)

    def min_distance_multi(self, datas, xpos: np.ndarray, xmat: np.ndarray) -> float:
        """Smallest distance over S configurations; see :meth:`DistanceQuery.min_distance_multi`."""
        best = self.cutoff
        if self._empty:
            return best
        cand = sorted_candidates_multi(xpos, xmat, self.model.geom_aabb, self.robot,
                                       self.obstacles, best)
        return self._narrow(datas, xpos, xmat, cand, best) if cand.shape[0] else best

    def pairwise(self, data: mujoco.MjData) -> np.ndarray:
        """Brute-force distances of all pairs, (R, K) [m], each ``min(cutoff, d)`` (for tests)."""
        out = np.empty((self.robot.size, self.obstacles.size))
        for i, r in enumerate(self.robot.tolist()):
            for j, o in enumerate(self.obstacles.tolist()):
                row = np.array([[-np.inf, 0.0, r, o]])
                out[i, j] = min(self.cutoff, self._narrow(
                    [data], data.geom_xpos[None], data.geom_xmat[None], row, np.inf))
        return out
