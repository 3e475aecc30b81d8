"""Fixed-size observation of the reaching environments.

Layout (float32, 71 entries), lengths [m], angles [rad], times [s]:

====================  =====  ===============================================================
slice                 size   content
====================  =====  ===============================================================
``[0:7]``             7      joint positions ``q``
``[7:14]``            7      joint velocities ``dq/dt`` [rad/s]
``[14:17]``           3      end-effector (TCP) position
``[17:20]``           3      goal position
``[20:23]``           3      ``goal - ee``
``[23:71]``           8 x 6  for each key point (the centres of the collision geoms of links
                             2–7 and the hand, then the TCP): vector to the closest point of the
                             nearest obstacle (3), its length capped at ``OBS_RANGE``, and that
                             obstacle's velocity (3) [m/s] (zero for static ones)
====================  =====  ===============================================================

Why: the key points cover the links that can be steered around obstacles (link 1 cannot, and
the base region is kept free), the closest-point vectors give a policy the direction and
distance to avoid, and obstacle velocities let it anticipate motion from the current state
only (nothing about future paths is observed). Closest points are exact for the sphere, box
and capsule obstacles used here (any other geom type falls back to its bounding box).
"""

from __future__ import annotations

import numba as nb
import numpy as np

OBS_RANGE = 0.5  # [m] obstacle vectors longer than this are scaled down to this length
N_KEYPOINTS = 8
OBS_SIZE = 23 + 6 * N_KEYPOINTS

_SPHERE, _CAPSULE, _BOX = 2, 3, 6  # mujoco.mjtGeom values


def observation_bounds(q_min: np.ndarray, q_max: np.ndarray, v_max: np.ndarray):
    """``(low, high)`` float32 (OBS_SIZE,) bounds; observations are clipped to them.

    Joint positions to the joint range, velocities to twice ``v_max`` (only dynamic mode can
    exceed ``v_max``, e.g. on impact), positions to ±2 m, ``goal - ee`` to ±4 m, obstacle
    vectors to ±OBS_RANGE and obstacle velocities to ±5 m/s.
    """
    high = np.concatenate([q_max, 2 * v_max, np.full(6, 2.0), np.full(3, 4.0),
                           np.tile(np.r_[np.full(3, OBS_RANGE), np.full(3, 5.0)], N_KEYPOINTS)])
    low = -high
    low[:7] = q_min
    return low.astype(np.float32), high.astype(np.float32)


@nb.njit(cache=True, fastmath=False)
def nearest_obstacle_points(points, xpos, xmat, size, gtype, aabb, obstacles):
    """Closest point on the nearest obstacle geom for each query point.

    Args:
        points: (P, 3) query points [m].
        xpos, xmat: ``data.geom_xpos`` (ngeom, 3), ``data.geom_xmat`` (ngeom, 9).
        size, gtype, aabb: ``model.geom_size``, ``model.geom_type``, ``model.geom_aabb``.
        obstacles: (K,) obstacle geom ids, K >= 1.

    Returns:
        ``(closest (P, 3) [m], signed distance (P,) [m], index into obstacles (P,))``.
    """
    n_p = points.shape[0]
    best_pt = np.zeros((n_p, 3))
    best_d = np.full(n_p, np.inf)
    best_j = np.zeros(n_p, dtype=np.int64)
    loc = np.empty(3)
    q = np.empty(3)
    for p in range(n_p):
        for j in range(obstacles.shape[0]):
            g = obstacles[j]
            t = gtype[g]
            for b in range(3):
                s = 0.0
                for a in range(3):
                    s += xmat[g, 3 * a + b] * (points[p, a] - xpos[g, a])
                loc[b] = s
            if t in (_SPHERE, _CAPSULE):
                r = size[g, 0]
                z = 0.0
                if t == _CAPSULE:
                    z = min(max(loc[2], -size[g, 1]), size[g, 1])
                q[0], q[1], q[2] = loc[0], loc[1], loc[2] - z
                n = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2)
                d = n - r
                for b in range(3):
                    q[b] = (q[b] / n * r if n > 1e-12 else (r if b == 2 else 0.0))
                q[2] += z
            else:
                c = np.empty(3)
                h = np.empty(3)
                for b in range(3):
                    c[b] = aabb[g, b] if t != _BOX else 0.0
                    h[b] = aabb[g, 3 + b] if t != _BOX else size[g, b]
                    loc[b] -= c[b]
                inside = True
                for b in range(3):
                    q[b] = min(max(loc[b], -h[b]), h[b])
                    if abs(loc[b]) > h[b]:
                        inside = False
                if inside:  # push to the nearest face
                    bb, gap = 0, np.inf
                    for b in range(3):
                        if h[b] - abs(loc[b]) < gap:
                            gap, bb = h[b] - abs(loc[b]), b
                    q[bb] = h[bb] if loc[bb] >= 0 else -h[bb]
                    d = -gap
                else:
                    d = np.sqrt((loc[0] - q[0]) ** 2 + (loc[1] - q[1]) ** 2 + (loc[2] - q[2]) ** 2)
                for b in range(3):
                    q[b] += c[b]
            if d < best_d[p]:
                best_d[p] = d
                best_j[p] = j
                for a in range(3):
                    best_pt[p, a] = xpos[g, a] + (xmat[g, 3 * a] * q[0] + xmat[g, 3 * a + 1] * q[1]
                                                  + xmat[g, 3 * a + 2] * q[2])
    return best_pt, best_d, best_j


@nb.njit(cache=True, fastmath=False)
def obstacle_features(points, xpos, xmat, size, gtype, aabb, obstacles, velocities):
    """(P, 6) rows ``[closest point - point (capped at OBS_RANGE), obstacle velocity]``.

    Args:
        points: (P, 3) key points [m].
        xpos, xmat, size, gtype, aabb, obstacles: As in :func:`nearest_obstacle_points`.
        velocities: (K, 3) velocity of each obstacle geom [m/s].
    """
    closest, _, j = nearest_obstacle_points(points, xpos, xmat, size, gtype, aabb, obstacles)
    out = np.empty((points.shape[0], 6))
    for p in range(points.shape[0]):
        n = 0.0
        for a in range(3):
            out[p, a] = closest[p, a] - points[p, a]
            n += out[p, a] ** 2
        n = np.sqrt(n)
        scale = OBS_RANGE / n if n > OBS_RANGE else 1.0
        for a in range(3):
            out[p, a] *= scale
            out[p, 3 + a] = velocities[j[p], a]
    return out
