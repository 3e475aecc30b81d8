"""Surface samples with a certified coverage radius (seed paper, section III.A).

The surface of each link is the union of the boundaries of its convex collision pieces
(what MuJoCo collides). It is covered by a dense cloud: every hull triangle T is split
into k² congruent copies of T/k on a barycentric grid, and every point of T lies within
``c(T)/k`` of a grid point, where ``c(T)`` (the largest distance from a point of T to its
nearest vertex) is the circumradius for a non-obtuse T and ``max(b²c/(b²+c²−a²),
a²c/(a²+c²−b²))`` for T obtuse with longest edge c (where the perpendicular bisectors of
the short edges cross c). ``delta`` is the largest ``c(T)/k`` actually used. The dense
cloud is then thinned by Poisson-disk sampling at ε (visit points in random order, keep
one if no kept point lies within ε), and the coverage radius is measured, not assumed:
``max over dense points of the distance to the nearest sample + delta (+ primitive
tessellation error)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from psf_gym.errors import RobotModelError


class SurfaceSamples(NamedTuple):
    """Points on the robot surface, fixed in their link frames.

    Attributes:
        link: (N,) int index into ``RobotModel.link_names``.
        points: (N, 3) sample coordinates in their link frame [m].
        coverage_radius: Certified bound [m]: every point of the collision surface lies
            within this distance of a sample of its own link, at every configuration.
        movable: (N,) bool, False for links fixed to the world (the base): those samples
            are not constraints.
        eps: Poisson-disk radius ε [m] that produced the samples.
        delta: Dense-cloud resolution δ [m]: every surface point is within δ of the cloud.
    """

    link: np.ndarray
    points: np.ndarray
    coverage_radius: float
    movable: np.ndarray
    eps: float
    delta: float


def hull_triangles(vertices: np.ndarray, name: str = "geometry") -> np.ndarray:
    """Triangles (F, 3, 3) of the convex hull of (V, 3) vertices.

    Raises:
        RobotModelError: If the vertices are flat or degenerate (no 3-D hull).
    """
    try:
        hull = ConvexHull(vertices)
    except QhullError as exc:
        raise RobotModelError(f"collision geometry {name!r} has no 3-D convex hull") from exc
    return vertices[hull.simplices]


def vertex_coverage(tri: np.ndarray) -> np.ndarray:
    """c(T) [m] for (F, 3, 3) triangles: max over T of the distance to T's nearest vertex."""
    e = np.stack(
        [
            np.linalg.norm(tri[:, 1] - tri[:, 2], axis=1),
            np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1),
            np.linalg.norm(tri[:, 0] - tri[:, 1], axis=1),
        ],
        axis=1,
    )
    l1, l2, l3 = np.sort(e, axis=1).T
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    obtuse = l1 * l1 + l2 * l2 < l3 * l3
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = l1 * l2 * l3 / (4.0 * area)
        d1 = l1 * l1 * l3 / (l1 * l1 + l3 * l3 - l2 * l2)
        d2 = l2 * l2 * l3 / (l2 * l2 + l3 * l3 - l1 * l1)
    out = np.where(obtuse, np.maximum(d1, d2), circum)
    # Two coincident vertices: T is a segment, covered from its ends up to half its length.
    out = np.where(l1 == 0.0, 0.5 * l3, out)
    # No point of T is farther than T's diameter l3 from a vertex: the bound where rounding
    # breaks the formulas on a near-degenerate triangle (an area that underflows, an obtuse
    # test that rounds the wrong way) and they come out inf or NaN.
    return np.where(np.isfinite(out), np.minimum(out, l3), l3)


def dense_cloud(triangles: np.ndarray, delta_target: float) -> tuple[np.ndarray, float]:
    """Barycentric-grid points on (F, 3, 3) triangles, every surface point within δ.

    Returns:
        points (M, 3) and the achieved δ [m] (≤ ``delta_target``).
    """
    cov = vertex_coverage(triangles)
    k = np.maximum(1, np.ceil(cov / delta_target)).astype(np.int64)
    delta = float(np.max(cov / k)) if cov.size else 0.0
    chunks = []
    for kk in np.unique(k):
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        keep = i + j <= kk
        w = np.column_stack([i[keep], j[keep], kk - i[keep] - j[keep]]) / kk
        chunks.append(np.einsum("kc,fcd->fkd", w, triangles[k == kk]).reshape(-1, 3))
    return np.concatenate(chunks), delta


@nb.njit(cache=True, fastmath=False)
def _poisson_disk(points, order, eps):
    """Accept points in ``order`` unless an accepted point is within ``eps``; returns mask."""
    n = points.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    if n == 0:
        return keep
    lo = points[0].copy()
    hi = points[0].copy()
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], points[i, a])
            hi[a] = max(hi[a], points[i, a])
    dims = np.empty(3, dtype=np.int64)
    for a in range(3):
        dims[a] = int((hi[a] - lo[a]) / eps) + 1
    head = np.full(dims[0] * dims[1] * dims[2], -1, dtype=np.int64)
    nxt = np.full(n, -1, dtype=np.int64)
    eps2 = eps * eps
    for idx in range(n):
        i = order[idx]
        c0 = int((points[i, 0] - lo[0]) / eps)
        c1 = int((points[i, 1] - lo[1]) / eps)
        c2 = int((points[i, 2] - lo[2]) / eps)
        ok = True
        for a in range(max(c0 - 1, 0), min(c0 + 2, dims[0])):
            for b in range(max(c1 - 1, 0), min(c1 + 2, dims[1])):
                for c in range(max(c2 - 1, 0), min(c2 + 2, dims[2])):
                    m = head[(a * dims[1] + b) * dims[2] + c]
                    while m >= 0 and ok:
                        d0 = points[m, 0] - points[i, 0]
                        d1 = points[m, 1] - points[i, 1]
                        d2 = points[m, 2] - points[i, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 < eps2:
                            ok = False
                        m = nxt[m]
        if ok:
            keep[i] = True
            cell = (c0 * dims[1] + c1) * dims[2] + c2
            nxt[i] = head[cell]
            head[cell] = i
    return keep


def poisson_disk(points: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of the points kept by Poisson-disk thinning at radius ``eps`` [m]."""
    order = rng.permutation(points.shape[0]).astype(np.int64)
    return np.flatnonzero(_poisson_disk(np.ascontiguousarray(points), order, float(eps)))


def sample_links(
    link_triangles: list[np.ndarray],
    movable_links: np.ndarray,
    eps: float,
    delta_target: float,
    surface_error: float = 0.0,
    seed: int = 0,
) -> tuple[SurfaceSamples, list[np.ndarray]]:
    """Poisson-disk samples of every link's surface with a measured coverage radius.

    Args:
        link_triangles: Per link, (F, 3, 3) hull triangles in the link frame [m].
        movable_links: (L,) bool, False for links fixed to the world.
        eps: Poisson-disk radius ε [m].
        delta_target: Requested dense resolution [m] (the achieved δ is ≤ it).
        surface_error: Extra bound [m] between true surface and hulls (curved primitives).
        seed: Seed of the random visiting order.

    Returns:
        The samples and, per link, its dense cloud (for tests and diagnostics).
    """
    rng = np.random.default_rng(seed)
    links, pts, dense, worst, delta = [], [], [], 0.0, 0.0
    for li, tri in enumerate(link_triangles):
        cloud, d = dense_cloud(tri, delta_target)
        keep = poisson_disk(cloud, eps, rng)
        dist, _ = cKDTree(cloud[keep]).query(cloud, k=1)
        worst, delta = max(worst, float(dist.max())), max(delta, d)
        links.append(np.full(keep.size, li, dtype=np.int64))
        pts.append(cloud[keep])
        dense.append(cloud)
    link = np.concatenate(links)
    samples = SurfaceSamples(
        link=link,
        points=np.concatenate(pts),
        coverage_radius=worst + delta + float(surface_error),
        movable=np.asarray(movable_links, dtype=bool)[link],
        eps=float(eps),
        delta=delta,
    )
    return samples, dense
