"""Certified convex distance (GJK) between a robot hull and a scene shape, in numba.

MuJoCo's ``mj_geomDistance`` (3.9 and earlier, nativeccd and libccd alike) returns exactly
0.0 for some clearly separated mesh/box pairs (google-deepmind/mujoco#3383; here e.g. the
Panda's right finger above the table). The adapter's true distance therefore comes from
this GJK: it returns a bracket ``lower <= d <= upper`` on the distance between the convex
hull of a vertex set and a box, sphere, capsule, cylinder, ellipsoid or convex mesh, with
``upper`` the distance between two actual points of the sets and ``lower`` the support
gap (a separating-plane certificate). ``lower <= 0`` means the sets may touch.
"""

from __future__ import annotations

import numba as nb
import numpy as np

BOX, SPHERE, CAPSULE, CYLINDER, ELLIPSOID, MESH = 0, 1, 2, 3, 4, 5


@nb.njit(cache=True, fastmath=False)
def _support_points(pts, d):
    best, k = -np.inf, 0
    for i in range(pts.shape[0]):
        s = pts[i, 0] * d[0] + pts[i, 1] * d[1] + pts[i, 2] * d[2]
        if s > best:
            best, k = s, i
    return pts[k].copy()


@nb.njit(cache=True, fastmath=False)
def _support_shape(kind, prm, mesh, d):
    """Point of the shape farthest along ``d``. ``prm``: centre (3), rotation (9), sizes."""
    c = prm[0:3]
    r = prm[3:12].reshape(3, 3)
    n = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    u = d / n if n > 0 else np.array([0.0, 0.0, 1.0])
    if kind == MESH:
        return _support_points(mesh, d)
    loc = r.T @ u
    out = np.zeros(3)
    if kind == BOX:
        for a in range(3):
            out[a] = prm[12 + a] if loc[a] >= 0 else -prm[12 + a]
    elif kind == SPHERE:
        out = prm[12] * loc
    elif kind == CAPSULE:
        out = prm[12] * loc
        out[2] += prm[13] if loc[2] >= 0 else -prm[13]
    elif kind == CYLINDER:
        rho = np.sqrt(loc[0] * loc[0] + loc[1] * loc[1])
        if rho > 0:
            out[0], out[1] = prm[12] * loc[0] / rho, prm[12] * loc[1] / rho
        out[2] = prm[13] if loc[2] >= 0 else -prm[13]
    else:  # ellipsoid: x = D² u / |D u|
        s = 0.0
        for a in range(3):
            s += (prm[12 + a] * loc[a]) ** 2
        s = np.sqrt(s)
        for a in range(3):
            out[a] = prm[12 + a] ** 2 * loc[a] / s if s > 0 else 0.0
    return c + r @ out


@nb.njit(cache=True, fastmath=False)
def _closest_segment(a, b):
    ab = b - a
    den = ab @ ab
    t = 0.0 if den <= 0 else min(1.0, max(0.0, -(a @ ab) / den))
    return a + t * ab, t


@nb.njit(cache=True, fastmath=False)
def _closest_triangle(a, b, c):
    """Closest point to the origin on triangle abc and its barycentric weights (Ericson)."""
    ab, ac, ap = b - a, c - a, -a
    w = np.zeros(3)
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        w[0] = 1.0
        return a.copy(), w
    bp = -b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        w[1] = 1.0
        return b.copy(), w
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0 and d1 - d3 > 0:
        t = d1 / (d1 - d3)
        w[0], w[1] = 1 - t, t
        return a + t * ab, w
    cp = -c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        w[2] = 1.0
        return c.copy(), w
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0 and d2 - d6 > 0:
        t = d2 / (d2 - d6)
        w[0], w[2] = 1 - t, t
        return a + t * ac, w
    va = d3 * d6 - d5 * d4
    if va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0 and (d4 - d3) + (d5 - d6) > 0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        w[1], w[2] = 1 - t, t
        return b + t * (c - b), w
    den = va + vb + vc
    if den <= 0:  # degenerate (collinear) triangle: best of its edges
        p1, t1 = _closest_segment(a, b)
        p2, t2 = _closest_segment(a, c)
        if p1 @ p1 <= p2 @ p2:
            w[0], w[1] = 1 - t1, t1
            return p1, w
        w[0], w[2] = 1 - t2, t2
        return p2, w
    v, ww = vb / den, vc / den
    w[0], w[1], w[2] = 1 - v - ww, v, ww
    return a + v * ab + ww * ac, w


@nb.njit(cache=True, fastmath=False)
def _outside(p, a, b, c, d):
    """Origin and ``d`` on opposite sides of plane abc (origin strictly outside the face)."""
    n = np.cross(b - a, c - a)
    so, sd = (p - a) @ n, (d - a) @ n
    return so * sd < 0


@nb.njit(cache=True, fastmath=False)
def _reduce(simplex, count):
    """Closest point on the simplex to the origin; keeps only the vertices it needs."""
    zero = np.zeros(3)
    if count == 1:
        return simplex[0].copy(), 1, False
    if count == 2:
        p, t = _closest_segment(simplex[0], simplex[1])
        if t <= 0:
            return p, 1, False
        if t >= 1:
            simplex[0] = simplex[1]
            return p, 1, False
        return p, 2, False
    if count == 3:
        p, w = _closest_triangle(simplex[0], simplex[1], simplex[2])
        k = 0
        keep = simplex[:3].copy()
        for i in range(3):
            if w[i] > 0:
                simplex[k] = keep[i]
                k += 1
        return p, k, False
    best, best_d2 = zero, np.inf
    best_set = np.zeros((3, 3))
    best_k = 0
    inside = True
    faces = ((0, 1, 2, 3), (0, 1, 3, 2), (0, 2, 3, 1), (1, 2, 3, 0))
    for f in faces:
        a, b, c, d = simplex[f[0]], simplex[f[1]], simplex[f[2]], simplex[f[3]]
        if _outside(zero, a, b, c, d):
            inside = False
            p, w = _closest_triangle(a, b, c)
            d2 = p @ p
            if d2 < best_d2:
                best, best_d2, best_k = p, d2, 0
                tri = (a, b, c)
                for i in range(3):
                    if w[i] > 0:
                        best_set[best_k] = tri[i]
                        best_k += 1
    if inside:
        return zero, 4, True
    for i in range(best_k):
        simplex[i] = best_set[i]
    return best, best_k, False


@nb.njit(cache=True, fastmath=False)
def bracket_distance(lower, upper):
    """The certified distance [m] of a :func:`gjk_bracket` result: the upper bound once the
    sets are separated, the lower bound when GJK has not converged near contact, 0 when
    they touch."""
    if lower > 0.0:
        return upper
    if upper > 0.0:
        return lower
    return 0.0


@nb.njit(cache=True, fastmath=False)
def gjk_bracket(points, kind, prm, mesh, tol=1e-9, max_iter=100):
    """Bracket ``(lower, upper)`` [m] on the distance from hull(points) to a shape.

    Args:
        points: (N, 3) vertices of the first (convex) set, world frame [m].
        kind: Shape code (:data:`BOX` ... :data:`MESH`).
        prm: Centre (3), rotation (9, row-major), sizes (box half extents, sphere radius,
            capsule radius and half length, cylinder radius and half height, ellipsoid radii).
        mesh: (M, 3) vertices for :data:`MESH` (world frame), else any (1, 3) array.
    """
    simplex = np.zeros((4, 3))
    d0 = np.array([1.0, 0.0, 0.0])
    v = _support_points(points, d0) - _support_shape(kind, prm, mesh, -d0)
    simplex[0] = v
    count = 1
    lower = -np.inf
    for _ in range(max_iter):
        vn = np.sqrt(v @ v)
        if vn <= 1e-12:
            return min(lower, 0.0), 0.0
        w = _support_points(points, -v) - _support_shape(kind, prm, mesh, v)
        lower = max(lower, (v @ w) / vn)
        if vn - lower <= tol:
            return lower, vn
        for i in range(count):  # a repeated support point: no progress is possible
            if np.abs(simplex[i] - w).max() <= 1e-15:
                return lower, vn
        simplex[count] = w
        v, count, inside = _reduce(simplex, count + 1)
        if inside:
            return min(lower, 0.0), 0.0
    return lower, np.sqrt(v @ v)


PLANE = 6


@nb.njit(cache=True, fastmath=False)
def scene_min_distance(xpos, xmat, cand, robot_start, robot_verts, obst_index, kinds, prms,
                       mesh_start, mesh_verts, best):
    """Branch and bound over candidate pairs, narrow phase by :func:`gjk_bracket`.

    Args:
        xpos, xmat: ``data.geom_xpos`` (ngeom, 3), ``data.geom_xmat`` (ngeom, 9).
        cand: (M, 3) rows ``(lower bound, robot geom id, obstacle geom id)`` sorted by bound.
        robot_start: (ngeom + 1,) offsets of each geom's local hull vertices in
            ``robot_verts`` (empty ranges for non-robot geoms).
        robot_verts: (V, 3) local hull vertices of the robot geoms [m].
        obst_index: (ngeom,) row of each obstacle geom in ``kinds``/``prms`` (-1 otherwise).
        kinds, prms: (K,) shape codes (:data:`PLANE`: prm = point (3), normal (3)) and
            (K, 15) parameters as in :func:`gjk_bracket`, world frame.
        mesh_start, mesh_verts: offsets (K + 1,) and world vertices of mesh obstacles.
        best: Upper bound to start from [m].

    Returns:
        ``(best, r, o)``: the smallest distance [m], and the pair that touches (``r, o`` >= 0)
        if the minimum is a contact (then ``best <= 0`` and its depth is left to MuJoCo).
    """
    touch_r, touch_o = -1, -1
    for c in range(cand.shape[0]):
        if cand[c, 0] >= best:
            break
        r, o = int(cand[c, 1]), int(cand[c, 2])
        local = robot_verts[robot_start[r]:robot_start[r + 1]]
        rot = xmat[r].reshape(3, 3)
        pts = local @ rot.T + xpos[r]
        k = obst_index[o]
        if kinds[k] == PLANE:
            n, p = prms[k, 3:6], prms[k, 0:3]
            d = np.inf
            for i in range(pts.shape[0]):
                d = min(d, (pts[i, 0] - p[0]) * n[0] + (pts[i, 1] - p[1]) * n[1]
                        + (pts[i, 2] - p[2]) * n[2])
            if d < best:
                best = d
                if d <= 0.0:
                    touch_r, touch_o = r, o
            continue
        lower, upper = gjk_bracket(pts, kinds[k], prms[k],
                                   mesh_verts[mesh_start[k]:max(mesh_start[k + 1],
                                                                mesh_start[k] + 1)])
        d = bracket_distance(lower, upper)
        if d < best:
            best = d
            if d <= 0.0:
                touch_r, touch_o = r, o
    return best, touch_r, touch_o
