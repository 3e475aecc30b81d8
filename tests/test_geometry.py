"""Signed distances of the obstacle shapes against independent closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from psf_gym.errors import InvalidInputError, InvalidParameterError, PSFError
from psf_gym.geometry import Box, Capsule, ConvexMesh, Cylinder, PointCloud, Sphere

RNG = np.random.default_rng(7)


def _box_ref(p, c, h, rot):
    q = (p - c) @ rot
    clipped = np.clip(q, -h, h)
    outside = np.linalg.norm(q - clipped, axis=1)
    inside = -np.min(h - np.abs(q), axis=1)
    return np.where(np.all(np.abs(q) <= h, axis=1), inside, outside)


def _cyl_ref(p, c, r, hh, rot):
    q = (p - c) @ rot
    rad = np.linalg.norm(q[:, :2], axis=1)
    dr, dz = rad - r, np.abs(q[:, 2]) - hh
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    return np.where((dr <= 0) & (dz <= 0), np.maximum(dr, dz), outside)


def _shapes():
    rot = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_matrix()
    return [
        Sphere([0.1, -0.2, 0.3], 0.25),
        Box([0.0, 0.1, 0.2], [0.3, 0.1, 0.2], rot),
        Capsule([-0.2, 0.0, 0.1], [0.3, 0.2, -0.1], 0.12),
        Cylinder([0.05, 0.0, -0.1], 0.2, 0.15, rot),
        ConvexMesh(RNG.normal(size=(25, 3)) * 0.3),
    ]


def test_sphere_closed_form():
    s = Sphere([1.0, 2.0, 3.0], 0.5)
    p = np.array([[1.0, 2.0, 3.0], [2.0, 2.0, 3.0], [1.0, 2.0, 3.25]])
    np.testing.assert_allclose(s.signed_distance(p), [-0.5, 0.5, -0.25], atol=1e-15)


def test_box_matches_reference():
    rot = Rotation.random(random_state=3).as_matrix()
    b = Box([0.2, -0.1, 0.4], [0.3, 0.2, 0.1], rot)
    p = RNG.uniform(-1, 1, (4000, 3))
    np.testing.assert_allclose(b.signed_distance(p), _box_ref(p, b.center, b.half_extents, rot),
                               atol=1e-12)


def test_cylinder_matches_reference():
    rot = Rotation.random(random_state=4).as_matrix()
    c = Cylinder([0.0, 0.3, -0.2], 0.25, 0.4, rot)
    p = RNG.uniform(-1, 1, (4000, 3))
    np.testing.assert_allclose(c.signed_distance(p), _cyl_ref(p, c.center, 0.25, 0.4, rot),
                               atol=1e-12)


def test_capsule_matches_sampled_segment():
    cap = Capsule([0.0, 0.0, 0.0], [0.5, 0.2, -0.3], 0.1)
    p = RNG.uniform(-1, 1, (200, 3))
    lam = np.linspace(0, 1, 4001)
    seg = cap.p0 + lam[:, None] * (cap.p1 - cap.p0)
    ref = np.min(np.linalg.norm(p[:, None, :] - seg[None], axis=2), axis=1) - 0.1
    # Sampling step 1.5e-4 m: the sampled distance overestimates by at most half of it.
    np.testing.assert_allclose(cap.signed_distance(p), ref, atol=1e-4)
    point = Capsule([0.1, 0.1, 0.1], [0.1, 0.1, 0.1], 0.2)  # degenerate: a sphere
    np.testing.assert_allclose(point.signed_distance(p),
                               Sphere([0.1, 0.1, 0.1], 0.2).signed_distance(p), atol=1e-14)


def test_convex_mesh_of_box_corners_equals_box():
    rot = Rotation.random(random_state=5).as_matrix()
    box = Box([0.1, 0.2, -0.1], [0.3, 0.2, 0.1], rot)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    mesh = ConvexMesh(box.center + (corners * box.half_extents) @ rot.T)
    p = RNG.uniform(-1, 1, (5000, 3))
    np.testing.assert_allclose(mesh.signed_distance(p), box.signed_distance(p), atol=1e-12)


def test_convex_mesh_prism_approaches_cylinder():
    ang = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ring = np.stack([0.3 * np.cos(ang), 0.3 * np.sin(ang)], axis=1)
    verts = np.concatenate([np.c_[ring, np.full(400, -0.2)], np.c_[ring, np.full(400, 0.2)]])
    mesh, cyl = ConvexMesh(verts), Cylinder([0, 0, 0], 0.3, 0.2)
    p = RNG.uniform(-0.8, 0.8, (3000, 3))
    # Inscribed 400-gon: radial gap at most r (1 - cos(pi/400)) ~ 9e-6 m.
    np.testing.assert_allclose(mesh.signed_distance(p), cyl.signed_distance(p), atol=1e-5)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_mesh_sign_matches_delaunay_and_is_1_lipschitz(seed):
    rng = np.random.default_rng(seed)
    verts = rng.normal(size=(rng.integers(4, 30), 3))
    mesh = ConvexMesh(verts)
    p = rng.normal(size=(300, 3)) * 1.5
    sd = mesh.signed_distance(p)
    inside = Delaunay(verts).find_simplex(p) >= 0
    clear = np.abs(sd) > 1e-9
    assert np.array_equal((sd < 0)[clear], inside[clear])
    # Outside, the distance never exceeds the distance to the nearest vertex.
    dv = np.min(np.linalg.norm(p[:, None] - verts[None], axis=2), axis=1)
    assert np.all(sd <= dv + 1e-12)
    q = p + rng.normal(size=p.shape) * 0.1
    assert np.all(np.abs(mesh.signed_distance(q) - sd) <= np.linalg.norm(q - p, axis=1) + 1e-12)


@pytest.mark.parametrize("shape", _shapes(), ids=lambda s: type(s).__name__)
def test_aabb_is_tight_bound(shape):
    lo, hi = shape.aabb()
    p = RNG.uniform(lo - 0.05, hi + 0.05, (200_000, 3))
    inside = p[shape.signed_distance(p) <= 0]
    assert np.all(inside >= lo - 1e-12) and np.all(inside <= hi + 1e-12)
    np.testing.assert_allclose(inside.min(axis=0), lo, atol=0.03)
    np.testing.assert_allclose(inside.max(axis=0), hi, atol=0.03)


@pytest.mark.parametrize("shape", [*_shapes(), PointCloud(RNG.normal(size=(50, 3)))],
                         ids=lambda s: type(s).__name__)
def test_transformed_is_rigid_motion(shape):
    rot = Rotation.random(random_state=11).as_matrix()
    t = np.array([0.3, -0.5, 0.8])
    moved = shape.transformed(t, rot)
    p = RNG.normal(size=(500, 3))
    np.testing.assert_allclose(moved.signed_distance(p @ rot.T + t), shape.signed_distance(p),
                               atol=1e-10)
    np.testing.assert_allclose(shape.transformed(t).signed_distance(p + t),
                               shape.signed_distance(p), atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_primitives_are_1_lipschitz(seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(200, 3))
    q = p + rng.normal(size=p.shape) * rng.uniform(0.001, 0.5)
    for shape in _shapes():
        diff = np.abs(shape.signed_distance(q) - shape.signed_distance(p))
        assert np.all(diff <= np.linalg.norm(q - p, axis=1) + 1e-12)


def test_point_cloud_distance():
    pts = RNG.normal(size=(40, 3))
    cloud = PointCloud(pts)
    p = RNG.normal(size=(100, 3))
    ref = np.min(np.linalg.norm(p[:, None] - pts[None], axis=2), axis=1)
    np.testing.assert_allclose(cloud.signed_distance(p), ref, atol=1e-14)
    np.testing.assert_array_equal(cloud.aabb()[0], pts.min(axis=0))


def test_shapes_are_immutable():
    s = Sphere([0, 0, 0], 1.0)
    with pytest.raises(AttributeError):
        s.radius = 2.0
    with pytest.raises(ValueError):
        s.center[0] = 1.0


@pytest.mark.parametrize(
    ("factory", "err", "match"),
    [
        (lambda: Sphere([0, 0, 0], 0.0), InvalidParameterError, "radius must be > 0"),
        (lambda: Sphere([0, np.nan, 0], 1.0), InvalidInputError, "center contains"),
        (lambda: Sphere([0, 0], 1.0), InvalidInputError, r"center must have shape \(3\)"),
        (lambda: Box([0, 0, 0], [1, 0, 1]), InvalidParameterError, "half_extents"),
        (lambda: Box([0, 0, 0], [1, 1, 1], 2 * np.eye(3)), InvalidParameterError, "rotation"),
        (lambda: Box([0, 0, 0], [1, 1, 1], np.diag([1.0, 1.0, -1.0])), InvalidParameterError,
         "det"),
        (lambda: Capsule([0, 0, 0], [1, 0, 0], -1.0), InvalidParameterError, "radius"),
        (lambda: Cylinder([0, 0, 0], 1.0, 0.0), InvalidParameterError, "half_height"),
        (lambda: ConvexMesh(np.eye(3)), InvalidInputError, ">= 4 vertices"),
        (lambda: ConvexMesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]), InvalidInputError,
         "degenerate"),
        (lambda: PointCloud(np.zeros((0, 3))), InvalidInputError, "at least one point"),
        (lambda: Sphere([0, 0, 0], 1.0).signed_distance(np.zeros((4, 2))), InvalidInputError,
         "points must have shape"),
        (lambda: Sphere([0, 0, 0], 1.0).transformed([0, 0, np.inf]), InvalidInputError,
         "position"),
    ],
)
def test_bad_input(factory, err, match):
    with pytest.raises(err, match=match) as info:
        factory()
    assert isinstance(info.value, PSFError)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_sphere_and_capsule_kernel_data_are_the_generic_packing(seed):
    """The compiled packing of spheres and capsules is bitwise the generic one (packed
    parameters, AABB from ``aabb()``, ball from ``_bounding_sphere()``)."""
    from psf_gym.geometry import Shape

    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.uniform(-3, 2)
    for shape in (Sphere(rng.normal(size=3) * scale, rng.uniform(1e-3, 1.0) * scale),
                  Capsule(rng.normal(size=3) * scale, rng.normal(size=3) * scale,
                          rng.uniform(1e-3, 1.0) * scale)):
        fast, generic = shape._kernel_data, Shape._kernel_data.func(shape)
        assert fast[0] == generic[0]
        for a, b in zip(fast[1:], generic[1:], strict=True):
            assert a.dtype == b.dtype and a.flags.c_contiguous
            np.testing.assert_array_equal(a, b)
