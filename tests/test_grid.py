"""VoxelGrid conversions and rasterization against brute-force evaluation at cell centres."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from psf_gym.errors import GridError, InvalidInputError, InvalidParameterError
from psf_gym.geometry import Box, Capsule, ConvexMesh, Cylinder, PointCloud, Sphere
from psf_gym.grid import VoxelGrid


def test_default_workspace():
    g = VoxelGrid()
    assert g.shape == (100, 100, 100)
    assert g.spacing == pytest.approx(0.02, rel=1e-15)
    np.testing.assert_array_equal(g.lower, [-1, -1, 0])
    np.testing.assert_array_equal(g.upper, [1, 1, 2])
    assert g == VoxelGrid((-1, -1, 0), (1, 1, 2), (100, 100, 100))
    assert hash(g) == hash(VoxelGrid())


def test_index_world_round_trip_and_centres():
    g = VoxelGrid((0, 0, 0), (1.0, 0.5, 0.25), (40, 20, 10))
    pts = g.points()
    assert pts.shape == (40, 20, 10, 3)
    np.testing.assert_allclose(pts[3, 4, 5], [0.0875, 0.1125, 0.1375], atol=1e-15)
    idx = g.world_to_index(pts.reshape(-1, 3))
    np.testing.assert_allclose(idx, np.indices(g.shape).reshape(3, -1).T, atol=1e-12)
    p = np.random.default_rng(0).uniform(-1, 2, (100, 3))
    np.testing.assert_allclose(g.index_to_world(g.world_to_index(p)), p, atol=1e-14)
    assert g.contains([[0, 0, 0], [1.0, 0.5, 0.25], [0.5, 0.51, 0.1]]).tolist() == [
        True, True, False]


def test_non_cubic_grid_names_spacings():
    with pytest.raises(GridError, match=r"spacings .*0\.02, 0\.02, 0\.04"):
        VoxelGrid((0, 0, 0), (1, 1, 1), (50, 50, 25))


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        ({"shape": (10, 0, 10)}, GridError, "positive ints"),
        ({"shape": (10, 10)}, GridError, "positive ints"),
        ({"shape": (10.5, 10, 10)}, GridError, "positive ints"),
        ({"lower": (1, -1, 0)}, GridError, "upper must exceed lower"),
        ({"lower": (np.nan, -1, 0)}, InvalidInputError, "lower contains"),
    ],
)
def test_bad_grid(kwargs, err, match):
    with pytest.raises(err, match=match):
        VoxelGrid(**kwargs)


def _brute(grid, shapes, inflate):
    centres = grid.points().reshape(-1, 3)
    occ = np.zeros(len(centres), dtype=bool)
    for s in shapes:
        occ |= s.signed_distance(centres) <= inflate
    return occ.reshape(grid.shape)


def _random_shapes(rng):
    out = []
    for _ in range(6):
        c = rng.uniform(-0.6, 1.6, 3)  # some shapes stick out of the grid
        rot = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
        kind = rng.integers(5)
        if kind == 0:
            out.append(Sphere(c, rng.uniform(0.01, 0.3)))
        elif kind == 1:
            out.append(Box(c, rng.uniform(0.01, 0.3, 3), rot))
        elif kind == 2:
            out.append(Capsule(c, c + rng.normal(size=3) * 0.2, rng.uniform(0.01, 0.2)))
        elif kind == 3:
            out.append(Cylinder(c, rng.uniform(0.01, 0.2), rng.uniform(0.01, 0.3), rot))
        else:
            out.append(ConvexMesh(c + rng.normal(size=(12, 3)) * 0.15))
    return out


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.0, 0.013, 0.1, 0.25]))
def test_rasterize_equals_brute_force(seed, inflate):
    grid = VoxelGrid((0.0, 0.0, 0.0), (1.0, 1.2, 0.8), (25, 30, 20))
    shapes = _random_shapes(np.random.default_rng(seed))
    occ = grid.rasterize(shapes, inflate=inflate)
    assert occ.dtype == np.bool_ and occ.shape == grid.shape
    np.testing.assert_array_equal(occ, _brute(grid, shapes, inflate))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.0, 0.025, 0.05, 0.1]))
def test_grid_aligned_shapes_rasterize_as_brute_force(seed, inflate):
    # Faces on cell centres and parallel to the rows: the row distance is flat outside the
    # shape and the boundary passes through centres, the worst case of the secant steps.
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (20, 20, 20))
    s = grid.spacing
    shapes = []
    for _ in range(4):
        c = (rng.integers(2, 18, 3) + 0.5 * rng.integers(0, 2, 3)) * s
        half = rng.integers(1, 5, 3) * s
        kind = rng.integers(5)
        if kind == 0:
            shapes.append(Box(c, half))
        elif kind == 4:  # the same box as a hull: its plane bound is flat along rows too
            corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
            shapes.append(ConvexMesh(c + corners * half))
        elif kind == 1:
            shapes.append(Cylinder(c, float(half[0]), float(half[2])))
        elif kind == 2:
            shapes.append(Capsule(c, c + np.array([0.0, 0.0, half[2]]), float(half[0])))
        else:
            shapes.append(Sphere(c, float(half[0])))
    np.testing.assert_array_equal(grid.rasterize(shapes, inflate=inflate),
                                  _brute(grid, shapes, inflate))


def test_parallel_rasterize_matches_serial():
    grid = VoxelGrid((0.0, 0.0, 0.0), (1.0, 1.2, 0.8), (25, 30, 20))
    shapes = _random_shapes(np.random.default_rng(9))
    serial = grid.rasterize(shapes, 0.05)
    grid.parallel_min_cells = 0
    np.testing.assert_array_equal(grid.rasterize(shapes, 0.05), serial)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 0.3))
def test_index_blocks_are_the_numpy_formula(seed, inflate):
    """The compiled AABB blocks and work estimate equal the numpy expressions they replace."""
    from psf_gym import _kernels as K

    rng = np.random.default_rng(seed)
    grid = VoxelGrid((-1, -1, 0), (1, 1, 2), (int(rng.integers(5, 120)),) * 3)
    lo = rng.uniform(-1.5, 2.5, (7, 3))
    boxes = np.concatenate([lo, lo + rng.uniform(-0.1, 0.8, (7, 3))], axis=1)
    n = np.asarray(grid.shape * 2)
    grow = np.concatenate([np.full(3, -inflate), np.full(3, inflate)])
    rel = (boxes + grow - np.concatenate([grid.lower, grid.lower])) / grid.spacing - 0.5
    want = np.clip(np.concatenate([np.ceil(rel[:, :3]) - 1, np.floor(rel[:, 3:]) + 2],
                                  axis=1).astype(np.int64), 0, n)
    got = np.empty_like(want)
    cells = K.index_blocks(boxes, grid.lower, grid.spacing, inflate, *grid.shape, got)
    np.testing.assert_array_equal(got, want)
    assert cells == int(np.prod(want[:, 3:] - want[:, :3], axis=1).clip(0).sum())


def test_rasterize_point_cloud_and_single_shape():
    grid = VoxelGrid((0, 0, 0), (1, 1, 1), (20, 20, 20))
    rng = np.random.default_rng(1)
    cloud = PointCloud(rng.uniform(-0.2, 1.2, (60, 3)))
    np.testing.assert_array_equal(grid.rasterize([cloud], 0.12), _brute(grid, [cloud], 0.12))
    s = Sphere([0.5, 0.5, 0.5], 0.2)
    np.testing.assert_array_equal(grid.rasterize(s), _brute(grid, [s], 0.0))
    assert not grid.rasterize([]).any()
    far = Sphere([5.0, 5.0, 5.0], 0.1)
    assert not grid.rasterize([far], 0.5).any()


def test_sphere_inflation_counts_cells():
    grid = VoxelGrid((-1, -1, -1), (1, 1, 1), (40, 40, 40))
    occ = grid.rasterize([Sphere([0, 0, 0], 0.3)], inflate=0.2)
    r = np.linalg.norm(grid.points(), axis=-1)
    np.testing.assert_array_equal(occ, r <= 0.5)


def test_rasterize_points():
    grid = VoxelGrid((0, 0, 0), (1, 1, 1), (10, 10, 10))
    pts = np.array([[0.05, 0.05, 0.05], [0.999, 0.55, 0.31], [1.0, 1.0, 1.0], [1.2, 0.5, 0.5],
                    [-0.01, 0.5, 0.5], [0.0, 0.0, 0.0]])
    occ = grid.rasterize_points(pts)
    assert occ.sum() == 3
    assert occ[0, 0, 0] and occ[9, 5, 3] and occ[9, 9, 9]
    assert not grid.rasterize_points(np.zeros((0, 3))).any()


def test_rasterize_bad_input():
    grid = VoxelGrid((0, 0, 0), (1, 1, 1), (10, 10, 10))
    with pytest.raises(InvalidParameterError, match="inflate must be >= 0"):
        grid.rasterize([Sphere([0, 0, 0], 1.0)], inflate=-0.1)
    with pytest.raises(InvalidInputError, match="inflate contains"):
        grid.rasterize([Sphere([0, 0, 0], 1.0)], inflate=np.nan)
    with pytest.raises(InvalidInputError, match=r"shapes\[1\] must be"):
        grid.rasterize([Sphere([0, 0, 0], 1.0), "box"])
    with pytest.raises(InvalidInputError, match="points"):
        grid.rasterize_points([[0, np.inf, 0]])
    with pytest.raises(GridError, match="grid shape"):
        grid.check_array("h", np.zeros((10, 10, 9)))


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.0, 0.02, 0.07, 0.15, 0.3]))
def test_many_faced_meshes_rasterize_as_their_exact_distance(seed, inflate):
    """Hulls of hundreds of faces (as the UR5e obstacle arm's): the trace skips by the plane
    bound and stops at the first triangle within the inflation, yet the occupancy is the
    exact signed distance's cell for cell."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (40, 40, 40))
    shapes = []
    for _ in range(2):
        d = rng.normal(size=(int(rng.integers(60, 250)), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        axes = rng.uniform(0.03, 0.25, 3)  # elongated ellipsoids, like links
        rot = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
        shapes.append(ConvexMesh(rng.uniform(0.3, 0.7, 3) + (d * axes) @ rot.T))
    assert max(int(s._kernel_data[1][0]) for s in shapes) > 100
    np.testing.assert_array_equal(grid.rasterize(shapes, inflate), _brute(grid, shapes, inflate))


def test_mesh_distance_scan_stops_only_within_its_bound():
    from psf_gym import _mesh_kernels as K

    rng = np.random.default_rng(4)
    mesh = ConvexMesh(rng.normal(size=(80, 3)) * 0.1)
    prm = mesh._kernel_data[1]
    for p in rng.normal(size=(300, 3)) * 0.3:
        plane, face = K._mesh_plane_max(prm, *p), K._mesh_plane_face(prm, *p)
        if plane <= 0.0:
            continue
        exact = K._mesh_outside(prm, *p)
        assert plane <= exact + 1e-12  # the plane value bounds the distance from below
        for bound in (0.5 * exact, exact, 1.5 * exact):
            got = K._mesh_outside(prm, *p, bound * bound, face)
            # stopped early only at a triangle within the bound; else the exact distance
            assert got == exact if got > bound else exact <= got <= bound


def test_mesh_near_surface_decides_as_the_exact_distance_and_bounds_it():
    from psf_gym import _mesh_kernels as K

    rng = np.random.default_rng(8)
    # a cut box: few faces, sharp corners (as the enclosing polytopes of the UR5e's links)
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    cut = rng.normal(size=(40, 3))
    cut = cut / np.abs(cut).max(axis=1, keepdims=True) * 0.97
    mesh = ConvexMesh(np.vstack([cube, cut]) * [0.05, 0.12, 0.2])
    prm = mesh._kernel_data[1]
    decided = {True: 0, False: 0}
    for inflate in (0.02, 0.1, 0.2):
        # points around the hull's corners, where the plane bound is loosest
        corners = mesh.vertices[rng.integers(0, len(mesh.vertices), 1000)]
        offsets = rng.normal(size=(1000, 3))
        offsets *= inflate * rng.uniform(0.5, 1.5, (1000, 1)) / np.linalg.norm(
            offsets, axis=1, keepdims=True)
        for p in corners + offsets:
            plane = K._mesh_plane_max(prm, *p)
            if not 0.0 < plane <= inflate:
                continue
            exact = K._sd_mesh(prm, *p)
            got = K._mesh_near(prm, *p, K._mesh_plane_face(prm, *p), inflate)
            assert (got <= inflate) == (exact <= inflate)
            assert got <= exact + 1e-12 or got <= inflate  # a lower bound when it says free
            decided[bool(exact <= inflate)] += 1
    assert min(decided.values()) > 50  # both outcomes exercised
