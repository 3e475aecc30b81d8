"""Numba kernels for the signed distance of the geometry primitives and their rasterization.

Every shape is packed into a flat float64 parameter vector and a kind code so that one
compiled kernel serves all shapes, both for point batches and for rasterizing a block of
grid cells. Layouts (rotation matrices row-major):

* ``SPHERE``:   ``[cx, cy, cz, r]``
* ``BOX``:      ``[cx, cy, cz, R(9), hx, hy, hz]``
* ``CAPSULE``:  ``[p0(3), p1(3), r]``
* ``CYLINDER``: ``[cx, cy, cz, R(9), r, half_height]``
* ``MESH``:     ``[F, planes(F*4: nx, ny, nz, d), triangles(F*9), V, vertices(V*3)]`` with
  ``n.x + d <= 0`` inside (the hull's triangles and their planes, then its V vertices; its
  distance kernels are in :mod:`psf_gym._mesh_kernels`).

``fastmath`` stays off: rasterization decides ``sd <= inflate`` and must be reproducible.
"""

from __future__ import annotations

import math

import numba as nb

from psf_gym._mesh_kernels import (
    _GUARD,
    _mesh_near,
    _mesh_plane_face,
    _mesh_plane_max,
    _sd_mesh,
    _tri_dist2_of,
)

SPHERE, BOX, CAPSULE, CYLINDER, MESH = 0, 1, 2, 3, 4


@nb.njit(cache=True)
def _local(prm, x, y, z):
    dx, dy, dz = x - prm[0], y - prm[1], z - prm[2]
    # q = R^T d with R stored row-major at prm[3:12].
    qx = prm[3] * dx + prm[6] * dy + prm[9] * dz
    qy = prm[4] * dx + prm[7] * dy + prm[10] * dz
    qz = prm[5] * dx + prm[8] * dy + prm[11] * dz
    return qx, qy, qz


@nb.njit(cache=True)
def _sd_sphere(prm, x, y, z):
    dx, dy, dz = x - prm[0], y - prm[1], z - prm[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz) - prm[3]


@nb.njit(cache=True)
def _sd_box(prm, x, y, z):
    qx, qy, qz = _local(prm, x, y, z)
    ex = abs(qx) - prm[12]
    ey = abs(qy) - prm[13]
    ez = abs(qz) - prm[14]
    ox, oy, oz = max(ex, 0.0), max(ey, 0.0), max(ez, 0.0)
    return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(ex, max(ey, ez)), 0.0)


@nb.njit(cache=True)
def _sd_capsule(prm, x, y, z):
    ux, uy, uz = prm[3] - prm[0], prm[4] - prm[1], prm[5] - prm[2]
    wx, wy, wz = x - prm[0], y - prm[1], z - prm[2]
    uu = ux * ux + uy * uy + uz * uz
    lam = 0.0
    if uu > 0.0:
        lam = min(max((ux * wx + uy * wy + uz * wz) / uu, 0.0), 1.0)
    dx, dy, dz = wx - lam * ux, wy - lam * uy, wz - lam * uz
    return math.sqrt(dx * dx + dy * dy + dz * dz) - prm[6]


@nb.njit(cache=True)
def _sd_cylinder(prm, x, y, z):
    qx, qy, qz = _local(prm, x, y, z)
    er = math.sqrt(qx * qx + qy * qy) - prm[12]
    ez = abs(qz) - prm[13]
    orr, oz = max(er, 0.0), max(ez, 0.0)
    return math.sqrt(orr * orr + oz * oz) + min(max(er, ez), 0.0)


@nb.njit(cache=True)
def sd_point(kind, prm, x, y, z):
    """Signed distance [m] from (x, y, z) to the packed shape (negative inside).

    Hot loops dispatch with this if-chain on a loop-invariant ``kind``; each branch is a
    small function that LLVM inlines (numba IR inlining of the whole chain compiles slowly).
    """
    if kind == SPHERE:
        return _sd_sphere(prm, x, y, z)
    if kind == BOX:
        return _sd_box(prm, x, y, z)
    if kind == CAPSULE:
        return _sd_capsule(prm, x, y, z)
    if kind == CYLINDER:
        return _sd_cylinder(prm, x, y, z)
    return _sd_mesh(prm, x, y, z)


@nb.njit(cache=True)
def sd_points(kind, prm, pts, out):
    """Fill ``out[n]`` with the signed distance of ``pts[n]`` (N, 3)."""
    for n in range(pts.shape[0]):
        x, y, z = pts[n, 0], pts[n, 1], pts[n, 2]
        if kind == SPHERE:
            out[n] = _sd_sphere(prm, x, y, z)
        elif kind == BOX:
            out[n] = _sd_box(prm, x, y, z)
        elif kind == CAPSULE:
            out[n] = _sd_capsule(prm, x, y, z)
        elif kind == CYLINDER:
            out[n] = _sd_cylinder(prm, x, y, z)
        else:
            out[n] = _sd_mesh(prm, x, y, z)


@nb.njit(inline="always")  # (inlined with the secant steps: 1.2x faster rows)
def _trace(kind, p, x, y, zlow, dz, k, k_end, direction, inflate, inv_spacing, hint):
    """First k from ``k`` towards ``k_end`` (exclusive) with sd <= inflate, or ``k_end``;
    and the mesh face to try first next time.

    Sphere tracing: the signed distance is 1-Lipschitz, so a cell at ``d > 0`` above
    ``inflate`` rules out every cell closer than ``d`` along the row (for a mesh, ``d`` may be
    the plane lower bound of :func:`_mesh_plane_max`, which is 1-Lipschitz as well).
    ``_GUARD`` [m] keeps the skipped cells strictly on the same side despite rounding.

    The primitives' signed distances are those of convex sets, hence convex along the row:
    beyond the last two samples the row's distance lies above their secant. The trace steps
    to the secant's zero when that is further than the Lipschitz step, and stops at ``k_end``
    when the distance did not decrease (it cannot come down again). The secant of two
    samples of rounding error ~1e-16 m errs by far less than ``_GUARD`` over a row. A mesh's
    plane bound (a maximum of affine functions) is convex too, so two successive plane-bound
    samples give the same steps; a sample of the exact distance near the surface starts a
    new pair (the two functions differ).

    ``hint`` (meshes; -1 for none) is the face of the last near-surface test, usually the
    face of the next cell's too: a triangle within the inflation decides a cell, so where
    ``hint``'s is, the plane scans are skipped (the same test and margin as
    :func:`_mesh_near`'s).
    """
    enough2 = inflate * inflate * (1.0 - 1e-12)
    t0 = 1 + 4 * int(p[0]) if kind == MESH else 0
    kp, dp = -1, 0.0  # the previous sample of the same convex function (none yet)
    while k != k_end:
        convex = True  # (False: the exact distance near a mesh, not its plane bound)
        z = zlow + (k + 0.5) * dz  # (as VoxelGrid.points: the same centre to the bit)
        if kind == SPHERE:
            d = _sd_sphere(p, x, y, z)
        elif kind == BOX:
            d = _sd_box(p, x, y, z)
        elif kind == CAPSULE:
            d = _sd_capsule(p, x, y, z)
        elif kind == CYLINDER:
            d = _sd_cylinder(p, x, y, z)
        else:
            # The plane bound first: where it is above ``inflate`` the cell is outside and
            # the bound (<= sd, 1-Lipschitz too) sets the skip; the exact distance, whose
            # triangle tests are most of a mesh's cost, is only taken near the surface.
            if hint >= 0 and _tri_dist2_of(p, t0, hint, x, y, z) <= enough2:
                return k, hint
            d = _mesh_plane_max(p, x, y, z)
            if 0.0 < d <= inflate + _GUARD:  # (the guard: rounding cannot flip a decision)
                hint = _mesh_plane_face(p, x, y, z)
                d = _mesh_near(p, x, y, z, hint, inflate)
                convex = False
        d -= inflate
        if d <= 0.0:
            return k, hint
        span = (d - _GUARD) * inv_spacing
        if convex and kp >= 0:
            drop = dp - d
            if drop <= 0.0:
                return k_end, hint
            # (capped: a near-flat row would overflow the cell count)
            span = min(max(span, (d - _GUARD) * abs(k - kp) / drop), 1e9)
        step = 1
        if span > 1.0:
            step = math.ceil(span)
        kp, dp = (k, d) if convex else (-1, 0.0)
        k = min(k + step, k_end) if direction > 0 else max(k - step, k_end)
    return k_end, hint


@nb.njit(cache=True)
def _slab(occ, i, lower, spacing, kinds, offsets, prm, blocks, balls, inflate):
    """Rasterize every shape on the slab ``occ[i]`` (see :func:`rasterize_shapes`)."""
    inv = 1.0 / spacing
    z0 = lower[2] + 0.5 * spacing
    x = lower[0] + (i + 0.5) * spacing
    for s in range(kinds.shape[0]):
        if i < blocks[s, 0] or i >= blocks[s, 3]:
            continue
        kind = kinds[s]
        p = prm[offsets[s]:offsets[s + 1]]
        cx, cy, cz = balls[s, 0], balls[s, 1], balls[s, 2]
        big = balls[s, 3] + inflate + _GUARD  # (a centre on the ball survives rounding)
        front = back = -1  # the faces of the rows' last near tests at either end (meshes)
        for j in range(blocks[s, 1], blocks[s, 4]):
            y = lower[1] + (j + 0.5) * spacing
            rho2 = (x - cx) * (x - cx) + (y - cy) * (y - cy)
            if rho2 > big * big:
                continue
            half = math.sqrt(big * big - rho2)
            # One spare cell each side absorbs rounding; the trace decides exactly.
            k0 = max(blocks[s, 2], math.floor((cz - half - z0) * inv) - 1)
            k1 = min(blocks[s, 5], math.ceil((cz + half - z0) * inv) + 2)
            if k1 <= k0:
                continue
            first, front = _trace(kind, p, x, y, lower[2], spacing, k0, k1, 1, inflate, inv,
                                  front)
            if first == k1:
                continue
            last, back = _trace(kind, p, x, y, lower[2], spacing, k1 - 1, first, -1, inflate,
                                inv, back)
            for k in range(first, last + 1):
                occ[i, j, k] = True


@nb.njit(cache=True)
def rasterize_shapes(occ, lower, spacing, kinds, offsets, prm, blocks, balls, inflate):
    """Set ``occ[i,j,k] = True`` where a cell centre is within ``inflate`` [m] of a shape.

    Shape ``s`` has kind ``kinds[s]``, parameters ``prm[offsets[s]:offsets[s+1]]`` and is
    evaluated only on the index block ``blocks[s, :3] <= (i, j, k) < blocks[s, 3:]``.
    ``balls[s] = (cx, cy, cz, R)`` contains the shape, so a row is only traced where it
    crosses the ball grown by ``inflate`` (elsewhere sd >= |p - c| - R > inflate). Every
    shape is convex, so its inflated sublevel set meets a row in one interval: the row is
    traced from both ends and the cells between are filled without evaluation.
    """
    for i in range(blocks[:, 0].min(), blocks[:, 3].max()):
        _slab(occ, i, lower, spacing, kinds, offsets, prm, blocks, balls, inflate)


@nb.njit(cache=True)
def sphere_data(c, r, prm, box):
    """A sphere's kernel parameters ``prm`` (4,) = (c, r) and AABB ``box`` (6,) = (c - r,
    c + r) (:attr:`psf_gym.geometry.Shape._kernel_data`)."""
    for a in range(3):
        prm[a] = c[a]
        box[a], box[a + 3] = c[a] - r, c[a] + r
    prm[3] = r


@nb.njit(cache=True)
def capsule_data(p0, p1, r, half, prm, box, ball):
    """A capsule's kernel parameters ``prm`` (7,) = (p0, p1, r), AABB ``box`` (6,) and
    bounding ball ``ball`` (4,) = ((p0 + p1) / 2, half + r), ``half`` = |p1 - p0| / 2."""
    for a in range(3):
        prm[a], prm[a + 3] = p0[a], p1[a]
        box[a] = min(p0[a], p1[a]) - r
        box[a + 3] = max(p0[a], p1[a]) + r
        ball[a] = 0.5 * (p0[a] + p1[a])
    prm[6] = r
    ball[3] = half + r


@nb.njit(cache=True)
def index_blocks(boxes, lower, spacing, inflate, nx, ny, nz, blocks):
    """Index blocks ``[lo, hi)`` (n, 6) int64 of the shapes' AABBs ``boxes`` (n, 6) [m] grown
    by ``inflate`` [m], one extra cell each side, clipped to the grid ``(nx, ny, nz)``;
    returns the product of the block sides summed over the shapes, each product clipped at 0
    (the work estimate that picks the parallel kernel)."""
    total = 0
    for s in range(boxes.shape[0]):
        prod = 1
        for a in range(3):
            n = nx if a == 0 else (ny if a == 1 else nz)
            lo = math.ceil((boxes[s, a] - inflate - lower[a]) / spacing - 0.5) - 1
            hi = math.floor((boxes[s, a + 3] + inflate - lower[a]) / spacing - 0.5) + 2
            lo, hi = min(max(lo, 0), n), min(max(hi, 0), n)
            blocks[s, a], blocks[s, a + 3] = lo, hi
            prod *= hi - lo
        total += max(prod, 0)
    return total


@nb.njit(cache=True, parallel=True)
def rasterize_shapes_parallel(occ, lower, spacing, kinds, offsets, prm, blocks, balls, inflate):
    """:func:`rasterize_shapes` on all threads; each owns whole i-slabs (no shared writes)."""
    for i in nb.prange(blocks[:, 0].min(), blocks[:, 3].max()):
        _slab(occ, i, lower, spacing, kinds, offsets, prm, blocks, balls, inflate)


@nb.njit(cache=True)
def rasterize_cloud(occ, lower, spacing, pts, inflate):
    """Mark cells whose centre lies within ``inflate`` [m] of some point of ``pts`` (N, 3)."""
    nx, ny, nz = occ.shape
    r2 = inflate * inflate
    for n in range(pts.shape[0]):
        px, py, pz = pts[n, 0], pts[n, 1], pts[n, 2]
        i0 = max(math.ceil((px - inflate - lower[0]) / spacing - 0.5) - 1, 0)
        i1 = min(math.floor((px + inflate - lower[0]) / spacing - 0.5) + 2, nx)
        j0 = max(math.ceil((py - inflate - lower[1]) / spacing - 0.5) - 1, 0)
        j1 = min(math.floor((py + inflate - lower[1]) / spacing - 0.5) + 2, ny)
        k0 = max(math.ceil((pz - inflate - lower[2]) / spacing - 0.5) - 1, 0)
        k1 = min(math.floor((pz + inflate - lower[2]) / spacing - 0.5) + 2, nz)
        for i in range(i0, i1):
            dx = lower[0] + (i + 0.5) * spacing - px
            for j in range(j0, j1):
                dy = lower[1] + (j + 0.5) * spacing - py
                for k in range(k0, k1):
                    dz = lower[2] + (k + 0.5) * spacing - pz
                    if dx * dx + dy * dy + dz * dz <= r2:
                        occ[i, j, k] = True
