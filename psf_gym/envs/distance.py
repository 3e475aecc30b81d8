"""True robot–obstacle distance: broad phase in numba, exact narrow phase by MuJoCo.

``min_distance`` is the smallest signed distance between any FR3 collision geom (every body but
the base link ``fr3_link0``, fingers and hand included) and any active obstacle geom, from
``mujoco.mj_geomDistance`` (negative = penetration depth), saturated at ``cutoff``.

Checking all ~20 x 12 pairs with ``mj_geomDistance`` costs ~0.5 ms, so the exact minimum is
found by branch and bound: a numba kernel computes, for every pair, a lower bound on its
distance (distance from the robot geom's bounding sphere — centred on its local AABB — to the
obstacle's oriented bounding box, minus the sphere radius); pairs are visited in increasing
bound and the search stops at the first bound that is not below the best exact distance so far.
The result is exact (not an approximation): every skipped pair is provably farther.
"""

from __future__ import annotations

import mujoco
import numba as nb
import numpy as np


@nb.njit(cache=True, fastmath=False)
def pair_lower_bounds(xpos, xmat, aabb, robot, obstacles):
    """Lower bounds on the signed distance of every (robot geom, obstacle geom) pair.

    Args:
        xpos: ``data.geom_xpos`` (ngeom, 3) [m].
        xmat: ``data.geom_xmat`` (ngeom, 9).
        aabb: ``model.geom_aabb`` (ngeom, 6): local box centre and half sizes [m].
        robot: (R,) robot geom ids.
        obstacles: (K,) obstacle geom ids.

    Returns:
        (R*K,) bounds [m], pair ``(i, j)`` at ``i*K + j``.
    """
    n_r, n_o = robot.shape[0], obstacles.shape[0]
    out = np.empty(n_r * n_o)
    cen = np.empty((n_r, 3))
    rho = np.empty(n_r)
    for i in range(n_r):
        g = robot[i]
        for a in range(3):
            cen[i, a] = xpos[g, a] + (xmat[g, 3 * a] * aabb[g, 0] + xmat[g, 3 * a + 1] * aabb[g, 1]
                                      + xmat[g, 3 * a + 2] * aabb[g, 2])
        rho[i] = np.sqrt(aabb[g, 3] ** 2 + aabb[g, 4] ** 2 + aabb[g, 5] ** 2)
    for j in range(n_o):
        o = obstacles[j]
        oc = np.empty(3)
        for a in range(3):
            oc[a] = xpos[o, a] + (xmat[o, 3 * a] * aabb[o, 0] + xmat[o, 3 * a + 1] * aabb[o, 1]
                                  + xmat[o, 3 * a + 2] * aabb[o, 2])
        for i in range(n_r):
            d2 = 0.0
            depth = np.inf  # distance to the nearest face when the centre is inside
            for b in range(3):  # local coordinate along the obstacle's axis b
                loc = 0.0
                for a in range(3):
                    loc += xmat[o, 3 * a + b] * (cen[i, a] - oc[a])
                ex = abs(loc) - aabb[o, 3 + b]
                if ex > 0.0:
                    d2 += ex * ex
                depth = min(depth, -ex)
            # Signed distance of the centre to the box minus the radius: separating the
            # bounding sphere from the bounding box separates the geoms, so this also bounds
            # the (negative) penetration distance that mj_geomDistance reports.
            sd = np.sqrt(d2) if d2 > 0.0 else -max(depth, 0.0)
            out[i * n_o + j] = sd - rho[i]
    return out


@nb.njit(cache=True, fastmath=False)
def sorted_candidates(xpos, xmat, aabb, robot, obstacles, best):
    """Pairs whose lower bound is below ``best``, sorted by bound.

    Returns:
        (M, 3) float array of rows ``(bound [m], robot geom id, obstacle geom id)``.
    """
    lb = pair_lower_bounds(xpos, xmat, aabb, robot, obstacles)
    n_o = obstacles.shape[0]
    order = np.argsort(lb)
    count = 0
    while count < order.shape[0] and lb[order[count]] < best:
        count += 1
    out = np.empty((count, 3))
    for c in range(count):
        k = order[c]
        out[c, 0] = lb[k]
        out[c, 1] = robot[k // n_o]
        out[c, 2] = obstacles[k % n_o]
    return out


@nb.njit(cache=True, fastmath=False)
def _unmoved(xpos, xmat, geoms, s):
    """Per geom: pose at configuration ``s`` bitwise equal to that at ``s - 1``."""
    out = np.zeros(geoms.shape[0], dtype=np.bool_)
    if s == 0:
        return out
    for i in range(geoms.shape[0]):
        g = geoms[i]
        same = True
        for a in range(3):
            if xpos[s, g, a] != xpos[s - 1, g, a]:
                same = False
        for a in range(9):
            if xmat[s, g, a] != xmat[s - 1, g, a]:
                same = False
        out[i] = same
    return out


@nb.njit(cache=True, fastmath=False)
def sorted_candidates_multi(xpos, xmat, aabb, robot, obstacles, best):
    """Like :func:`sorted_candidates` over several configurations at once.

    Args:
        xpos: (S, ngeom, 3) geom positions of S configurations [m].
        xmat: (S, ngeom, 9) geom orientations.

    Returns:
        (M, 4) rows ``(bound [m], configuration index, robot geom id, obstacle geom id)``.
    """
    n_s, n_o = xpos.shape[0], obstacles.shape[0]
    n_pair = robot.shape[0] * n_o
    keep_lb = np.empty(n_s * n_pair)
    keep_k = np.empty(n_s * n_pair, dtype=np.int64)
    count = 0
    for s in range(n_s):
        lb = pair_lower_bounds(xpos[s], xmat[s], aabb, robot, obstacles)
        same_r = _unmoved(xpos, xmat, robot, s)
        same_o = _unmoved(xpos, xmat, obstacles, s)
        for k in range(n_pair):  # only pairs that can beat best need sorting
            # A pair whose two geoms did not move since the previous configuration has
            # exactly the same distance there: skip the duplicate (joints at a limit, v = 0).
            if lb[k] < best and not (same_r[k // n_o] and same_o[k % n_o]):
                keep_lb[count] = lb[k]
                keep_k[count] = s * n_pair + k
                count += 1
    order = np.argsort(keep_lb[:count])
    out = np.empty((count, 4))
    for c in range(count):
        k = keep_k[order[c]]
        pair = k % n_pair
        out[c, 0] = keep_lb[order[c]]
        out[c, 1] = k // n_pair
        out[c, 2] = robot[pair // n_o]
        out[c, 3] = obstacles[pair % n_o]
    return out


class DistanceQuery:
    """Exact minimum signed distance between robot and obstacle geoms.

    Args:
        model: The scene model.
        robot_geoms: (R,) robot collision geom ids.
        obstacle_geoms: (K,) obstacle geom ids (may be replaced by :meth:`set_obstacles`).
        cutoff: Saturation distance [m] (``mj_geomDistance``'s ``distmax``); results are
            ``min(cutoff, d)``.
    """

    def __init__(self, model: mujoco.MjModel, robot_geoms, obstacle_geoms, cutoff: float = 0.5):
        self.model = model
        self.robot = np.ascontiguousarray(robot_geoms, dtype=np.int64)
        self.cutoff = float(cutoff)
        self.set_obstacles(obstacle_geoms)

    def set_obstacles(self, obstacle_geoms) -> None:
        """Replace the obstacle geom ids, shape (K,)."""
        self.obstacles = np.ascontiguousarray(obstacle_geoms, dtype=np.int64)
        self._robot_list = self.robot.tolist()
        self._obst_list = self.obstacles.tolist()
        self._empty = not self._obst_list

    def min_distance(self, data: mujoco.MjData, best: float | None = None) -> float:
        """Smallest signed distance [m] at ``data``'s current kinematics, at most ``best``.

        Args:
            data: Data with up-to-date ``geom_xpos``/``geom_xmat`` (after ``mj_kinematics``).
            best: An already known upper bound (e.g. the minimum of earlier substeps); pairs
                that cannot beat it are skipped. Defaults to ``cutoff``.
        """
        best = self.cutoff if best is None else min(float(best), self.cutoff)
        if self._empty:
            return best
        m = self.model
        cand = sorted_candidates(data.geom_xpos, data.geom_xmat, m.geom_aabb, self.robot,
                                 self.obstacles, best)
        geom_distance = mujoco.mj_geomDistance
        for bound, r, o in cand.tolist():
            if bound >= best:
                break
            d = geom_distance(m, data, int(r), int(o), max(best, 0.0), None)
            if d < best:
                best = d
        return best

    def min_distance_multi(self, datas, xpos: np.ndarray, xmat: np.ndarray) -> float:
        """Smallest distance over several configurations (e.g. the substeps of a step).

        Args:
            datas: S data objects with up-to-date kinematics.
            xpos: (S, ngeom, 3) buffer already holding their ``geom_xpos``.
            xmat: (S, ngeom, 9) buffer already holding their ``geom_xmat``.

        Returns:
            ``min(cutoff, min_s d_s)`` [m], one branch and bound over all S x R x K pairs.
        """
        best = self.cutoff
        if self._empty:
            return best
        m = self.model
        cand = sorted_candidates_multi(xpos, xmat, m.geom_aabb, self.robot, self.obstacles,
                                       best)
        geom_distance = mujoco.mj_geomDistance
        # Converting rows lazily, in chunks: the search usually stops within the first few.
        for start in range(0, cand.shape[0], 8):
            for bound, s, r, o in cand[start:start + 8].tolist():
                if bound >= best:
                    return best
                d = geom_distance(m, datas[int(s)], int(r), int(o), max(best, 0.0), None)
                if d < best:
                    best = d
        return best

    def pairwise(self, data: mujoco.MjData) -> np.ndarray:
        """Brute-force distances of all pairs, (R, K) [m], each ``min(cutoff, d)`` (for tests)."""
        out = np.empty((self.robot.size, self.obstacles.size))
        for i, r in enumerate(self._robot_list):
            for j, o in enumerate(self._obst_list):
                out[i, j] = mujoco.mj_geomDistance(self.model, data, r, o, self.cutoff, None)
        return out


def geom_set_distance(model: mujoco.MjModel, data: mujoco.MjData, geoms_a, geoms_b,
                      cutoff: float) -> float:
    """Brute-force ``min(cutoff, min_ab d(a, b))`` over two small geom sets [m]."""
    best = float(cutoff)
    for a in np.asarray(geoms_a).tolist():
        for b in np.asarray(geoms_b).tolist():
            best = min(best, mujoco.mj_geomDistance(model, data, a, b, best, None))
    return best


def mj_distance_reliable(version: str | None = None) -> bool:
    """Whether ``mj_geomDistance`` can be trusted for separated mesh pairs.

    MuJoCo <= 3.9 returns exactly 0.0 for some clearly separated mesh/box pairs
    (google-deepmind/mujoco#3383; the FR3's link 1 against the table reads 0.0 at every
    step, where GJK gives 0.141 m), so the environments measure with the certified GJK of
    :class:`~psf_gym.envs.hull_distance.HullDistanceQuery` there.

    Args:
        version: A MuJoCo version string; default: the installed one.
    """
    parts = (version or mujoco.__version__).split(".")
    major, minor = int(parts[0]), int("".join(ch for ch in parts[1] if ch.isdigit()) or 0)
    return (major, minor) >= (3, 10)


def make_distance_query(model: mujoco.MjModel, robot_geoms, obstacle_geoms,
                        cutoff: float = 0.5) -> DistanceQuery:
    """:class:`DistanceQuery`, or its GJK variant where MuJoCo's narrow phase is unreliable."""
    if mj_distance_reliable():
        return DistanceQuery(model, robot_geoms, obstacle_geoms, cutoff)
    from psf_gym.envs.hull_distance import HullDistanceQuery

    return HullDistanceQuery(model, robot_geoms, obstacle_geoms, cutoff)
