"""Surface sampling: δ certificate, Poisson-disk rule, coverage radius vs MuJoCo's hulls."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, cKDTree

from psf_gym.robot import FINGER_OPENING, fr3, fr3_mjcf_string
from psf_gym.robot.sampling import dense_cloud, poisson_disk, vertex_coverage


def uniform_in_triangles(tri: np.ndarray, count: int, rng) -> np.ndarray:
    """Area-weighted uniform points on (F, 3, 3) triangles."""
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(tri), size=count, p=area / area.sum())
    u, v = rng.random((2, count))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def brute_vertex_coverage(tri: np.ndarray, rng, count=20000) -> float:
    """Max over random points of one (1, 3, 3) triangle of the distance to its nearest vertex."""
    pts = uniform_in_triangles(tri, count, rng)
    return float(np.linalg.norm(pts[:, None, :] - tri[0][None], axis=2).min(axis=1).max())


def test_vertex_coverage_closed_forms():
    eq = np.array([[[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]]], dtype=float)
    right = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=float)
    obtuse = np.array([[[0, 0, 0], [1, 0, 0], [0.5, 0.1, 0]]], dtype=float)
    np.testing.assert_allclose(vertex_coverage(eq), [1 / np.sqrt(3)])
    np.testing.assert_allclose(vertex_coverage(right), [np.sqrt(2) / 2])
    # point on the long edge equidistant from (0,0,0) and (0.5,0.1,0): x = 0.26
    np.testing.assert_allclose(vertex_coverage(obtuse), [0.26])
    sliver = np.array([[[0, 0, 0], [1, 0, 0], [0.3, 0, 0]]], dtype=float)
    np.testing.assert_allclose(vertex_coverage(sliver), [0.35])


triangles = st.lists(st.floats(-1, 1), min_size=9, max_size=9).map(
    lambda v: np.array(v, dtype=float).reshape(1, 3, 3)
)


@settings(max_examples=40, deadline=None)
@given(triangles)
def test_vertex_coverage_is_the_exact_max(tri):
    area = np.linalg.norm(np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0]))
    if area < 1e-3:
        return
    rng = np.random.default_rng(0)
    c = vertex_coverage(tri)[0]
    brute = brute_vertex_coverage(tri, rng)
    assert brute <= c + 1e-12  # a bound ...
    assert brute >= 0.9 * c  # ... that is attained (up to the sampling of the brute force)


@settings(max_examples=20, deadline=None)
@given(triangles, st.floats(0.02, 0.3))
def test_dense_cloud_covers_within_delta(tri, target):
    cloud, delta = dense_cloud(tri, target)
    assert 0 <= delta <= target
    if np.linalg.norm(np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0])) < 1e-9:
        return
    probe = uniform_in_triangles(tri, 5000, np.random.default_rng(1))
    assert cKDTree(cloud).query(probe)[0].max() <= delta + 1e-12


@pytest.mark.parametrize("y", [2.220446049250313e-16, 0.0])
def test_near_degenerate_triangles_get_a_finite_bound(y):
    # Hypothesis found these: a subnormal edge (its square underflows) broke both formulas.
    tri = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 1.175494351e-38], [0.0, y, 1.0]]])
    c = vertex_coverage(tri)
    assert np.isfinite(c).all() and 0.0 <= c[0] <= 1.0 + 1e-12
    cloud, delta = dense_cloud(tri, 0.25)
    assert 0.0 <= delta <= 0.25 and np.isfinite(cloud).all()
    probe = tri[0, 0] + np.linspace(0.0, 1.0, 101)[:, None] * (tri[0, 2] - tri[0, 0])
    assert cKDTree(cloud).query(probe)[0].max() <= delta + 1e-12


def naive_poisson(points, order, eps):
    kept = []
    for i in order:
        if all(np.linalg.norm(points[i] - points[j]) >= eps for j in kept):
            kept.append(i)
    return np.sort(kept)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.1, 0.5))
def test_poisson_disk_equals_the_sequential_definition(seed, eps):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (300, 3))
    kept = poisson_disk(pts, eps, np.random.default_rng(seed))
    order = np.random.default_rng(seed).permutation(len(pts))
    np.testing.assert_array_equal(kept, naive_poisson(pts, order, eps))
    d = np.linalg.norm(pts[kept][:, None] - pts[kept][None], axis=2)
    assert np.all(d[~np.eye(len(kept), dtype=bool)] >= eps)
    assert cKDTree(pts[kept]).query(pts)[0].max() < eps


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_string(fr3_mjcf_string())
    return model, mujoco.MjData(model)


def mujoco_link_hulls(robot, mj, q):
    """Per link, MuJoCo's world-frame hull triangles and facet equations of its geoms."""
    model, data = mj
    for name, value in zip(robot.joint_names, q, strict=True):
        data.qpos[model.joint(name).qposadr[0]] = value
    for name in ("finger_joint1", "finger_joint2"):
        data.qpos[model.joint(name).qposadr[0]] = FINGER_OPENING
    mujoco.mj_kinematics(model, data)
    out = []
    for link in robot.link_names:
        tris, eqs = [], []
        for name in robot.mujoco_collision_geoms[link]:
            g = model.geom(name)
            if g.type[0] == mujoco.mjtGeom.mjGEOM_MESH:
                adr, num = model.mesh_vertadr[g.dataid[0]], model.mesh_vertnum[g.dataid[0]]
                local = model.mesh_vert[adr : adr + num].astype(np.float64)
            else:
                local = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * g.size
            world = local @ data.geom_xmat[g.id].reshape(3, 3).T + data.geom_xpos[g.id]
            hull = ConvexHull(world)
            tris.append(world[hull.simplices])
            eqs.append(hull.equations)
        out.append((np.concatenate(tris), eqs))
    return out


@pytest.mark.parametrize("eps", [0.2, 0.1, 0.05])
def test_coverage_certificate_against_independent_dense_sampling(eps, mj):
    robot = fr3()
    samples = robot.sample_surface(eps)
    assert samples.delta <= eps / 10 and samples.eps == eps
    assert eps <= samples.coverage_radius <= eps + 2 * samples.delta
    rng = np.random.default_rng(7)
    worst = 0.0
    for q in (robot.q_home, rng.uniform(robot.q_min, robot.q_max)):
        world = robot.positions(q, samples)
        for li, (tris, _) in enumerate(mujoco_link_hulls(robot, mj, q)):
            probe = uniform_in_triangles(tris, 20_000, rng)
            d = cKDTree(world[samples.link == li]).query(probe)[0]
            worst = max(worst, d.max())
            assert d.max() <= samples.coverage_radius, robot.link_names[li]
    # The certificate is tight, not vacuous: probes get close to it.
    assert worst > 0.7 * samples.coverage_radius


def test_every_sample_lies_on_a_hull_surface(mj):
    robot = fr3()
    samples = robot.sample_surface(0.05)
    q = np.random.default_rng(8).uniform(robot.q_min, robot.q_max)
    world = robot.positions(q, samples)
    for li, (_, eqs) in enumerate(mujoco_link_hulls(robot, mj, q)):
        pts = world[samples.link == li]
        # signed distance to a convex hull's boundary is max over facets for points inside
        gap = np.min([np.abs((pts @ e[:, :3].T + e[:, 3]).max(axis=1)) for e in eqs], axis=0)
        assert gap.max() < 1e-6, robot.link_names[li]


def test_counts_grow_as_eps_shrinks():
    robot = fr3()
    counts = [len(robot.sample_surface(e).link) for e in (0.2, 0.1, 0.05)]
    assert counts[0] >= len(robot.link_names)  # at least one sample per link
    assert counts[0] < counts[1] < counts[2]
    s = robot.sample_surface(0.05)
    per_link = np.bincount(s.link, minlength=len(robot.link_names))
    assert np.all(per_link > 0)
