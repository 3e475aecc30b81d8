"""Numba kernels of a convex mesh's distance: plane bound, triangle gaps, near-surface tests.

A mesh is packed (see :mod:`psf_gym._kernels`) as
``[F, planes(F*4: nx, ny, nz, d), triangles(F*9), V, vertices(V*3)]`` with ``n.x + d <= 0``
inside. The largest plane value is the signed distance inside and a 1-Lipschitz lower bound
outside; the exact distance outside is the nearest triangle in front of the point. The
rasterizer's trace (:func:`psf_gym._kernels._trace`) takes the plane bound far from the
surface and :func:`_mesh_near` near it.
"""

from __future__ import annotations

import math

import numba as nb

_GUARD = 1e-9
"""Absolute slack [m] on a bound before it decides a cell, so that rounding cannot flip it."""


@nb.njit(inline="always")
def _tri_gap(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    # p minus its closest point on triangle abc (Ericson, Real-Time Collision Detection,
    # 5.1.5: closest point by Voronoi region).
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx, apy, apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx, bpy, bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        qx, qy, qz = apx - v * abx, apy - v * aby, apz - v * abz
        return qx, qy, qz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx, cpy, cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        qx, qy, qz = apx - w * acx, apy - w * acy, apz - w * acz
        return qx, qy, qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx = bpx - w * (cx - bx)
        qy = bpy - w * (cy - by)
        qz = bpz - w * (cz - bz)
        return qx, qy, qz
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    qx = apx - abx * v - acx * w
    qy = apy - aby * v - acy * w
    qz = apz - abz * v - acz * w
    return qx, qy, qz


@nb.njit(cache=True)
def _mesh_plane_max(prm, x, y, z):
    # The largest plane value n.x + d: the signed distance inside, a lower bound on it outside
    # (the hull lies behind every face plane).
    nf = int(prm[0])
    best_plane = -1e300
    for f in range(nf):
        o = 1 + 4 * f
        val = prm[o] * x + prm[o + 1] * y + prm[o + 2] * z + prm[o + 3]
        best_plane = max(best_plane, val)
    return best_plane


@nb.njit(cache=True)
def _mesh_plane_face(prm, x, y, z):
    # The face of the largest plane value (a separate scan: tracking it costs the plane scan
    # ~1.7x, and the trace needs it only near the surface).
    nf = int(prm[0])
    best_plane, face = -1e300, 0
    for f in range(nf):
        o = 1 + 4 * f
        val = prm[o] * x + prm[o + 1] * y + prm[o + 2] * z + prm[o + 3]
        if val > best_plane:
            best_plane, face = val, f
    return face


@nb.njit(cache=True)
def _sd_mesh(prm, x, y, z):
    best_plane = _mesh_plane_max(prm, x, y, z)
    if best_plane <= 0.0:
        return best_plane
    return _mesh_outside(prm, x, y, z)


@nb.njit(inline="always")
def _tri_gap_of(prm, t0, f, x, y, z):
    # _tri_gap for packed triangle f (triangles from t0 on).
    t = t0 + 9 * f
    return _tri_gap(x, y, z, prm[t], prm[t + 1], prm[t + 2], prm[t + 3], prm[t + 4],
                    prm[t + 5], prm[t + 6], prm[t + 7], prm[t + 8])


@nb.njit(inline="always")
def _tri_dist2_of(prm, t0, f, x, y, z):
    # Squared distance to packed triangle f (the same sum of squares the scan always took).
    qx, qy, qz = _tri_gap_of(prm, t0, f, x, y, z)
    return qx * qx + qy * qy + qz * qz


@nb.njit(cache=True)
def _mesh_support_bound(prm, x, y, z, qx, qy, qz):
    # Lower bound on the distance from (x, y, z) to the hull along the direction q != 0: the
    # gap to the hull's supporting plane with normal q (exact when q points from the closest
    # hull point to the point).
    nf = int(prm[0])
    v0 = 1 + 13 * nf
    smax = -1e300
    for v in range(int(prm[v0])):
        o = v0 + 1 + 3 * v
        smax = max(smax, qx * prm[o] + qy * prm[o + 1] + qz * prm[o + 2])
    return (qx * x + qy * y + qz * z - smax) / math.sqrt(qx * qx + qy * qy + qz * qz)


@nb.njit(cache=True)
def _mesh_outside(prm, x, y, z, enough2=-1.0, first=-1):
    # Outside: the closest hull point lies on a face whose plane the point is in front of.
    # With ``enough2`` > 0 the scan stops at the first triangle within sqrt(enough2) and
    # returns that triangle's distance (an upper bound, below sqrt(enough2)); triangle
    # ``first`` (the face of the largest plane value: most often the one) is tried first.
    nf = int(prm[0])
    t0 = 1 + 4 * nf
    best = 1e300
    if first >= 0:
        best = _tri_dist2_of(prm, t0, first, x, y, z)
        if best <= enough2:
            return math.sqrt(best)
    for f in range(nf):
        o = 1 + 4 * f
        if f == first or prm[o] * x + prm[o + 1] * y + prm[o + 2] * z + prm[o + 3] <= 0.0:
            continue
        d2 = _tri_dist2_of(prm, t0, f, x, y, z)
        if d2 <= enough2:
            return math.sqrt(d2)
        best = min(best, d2)
    return math.sqrt(best)


@nb.njit(cache=True)
def _mesh_near(prm, x, y, z, face, inflate):
    """A value that is <= ``inflate`` iff the hull's distance at (x, y, z) is, and otherwise a
    lower bound on it (a point outside the hull whose largest plane value is ``face``'s).

    Any triangle within the inflation decides the cell (squared, with a relative 1e-12 to
    spare, so that its root is surely <= inflate); ``face``'s is tried first. Else the gap to
    the supporting plane normal to ``face``'s closest point, if above the inflation, proves
    the cell free with one pass over the vertices; only when neither does, all triangles in
    front of the point are scanned, as :func:`_sd_mesh` does.
    """
    enough2 = inflate * inflate * (1.0 - 1e-12)
    qx, qy, qz = _tri_gap_of(prm, 1 + 4 * int(prm[0]), face, x, y, z)
    d2 = qx * qx + qy * qy + qz * qz
    if d2 <= enough2:
        return math.sqrt(d2)
    bound = _mesh_support_bound(prm, x, y, z, qx, qy, qz)
    if bound > inflate + _GUARD:
        return bound
    return _mesh_outside(prm, x, y, z, enough2, face)
