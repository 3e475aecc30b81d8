"""robosuite's UR5e as an obstacle arm: assets without robosuite, speed bound, FR3ReachDynamic.

The env tests use ``n_moving=0`` where the UR5e alone must be measured (the spheres would hit
first) and pick, from the first seeds, those whose strike comes early so that the filtered
episodes are short but still contain the strike.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym.integrations.robosuite._compat import robosuite_root

try:
    robosuite_root()
except ImportError:
    pytest.skip("robosuite extra not installed", allow_module_level=True)

import gymnasium as gym
import mujoco
from gymnasium.utils.env_checker import check_env

import psf_gym.envs
from psf_gym.envs import obstacle_sim as osim
from psf_gym.envs.fr3_reach import FR3ReachDynamicEnv
from psf_gym.envs.hull_distance import (
    HullDistanceQuery,
    enclosing_polytope,
    geom_hull,
    posed_mesh,
)
from psf_gym.errors import InvalidInputError, UnknownOptionError
from psf_gym.geometry import ConvexMesh
from psf_gym.grid import VoxelGrid
from psf_gym.integrations.robosuite import ROBOSUITE_ENV_IDS
from psf_gym.integrations.robosuite._compat import RobosuiteUnavailableError
from psf_gym.integrations.ur5e import arm_geometry, ur5e_geometry, ur5e_spec, ur5e_speed_bound
from psf_gym.safety_suite import run_episode

pytestmark = pytest.mark.robosuite
GEOMETRY = ur5e_geometry()
MODEL = ur5e_spec().compile()


def test_spec_holds_only_collision_geometry_and_imports_no_robosuite():
    assert MODEL.njnt == 6 and MODEL.nu == 0 and MODEL.ncam == 0
    assert MODEL.ngeom >= 7
    assert np.all((MODEL.geom_contype != 0) | (MODEL.geom_conaffinity != 0))
    code = ("import sys; from psf_gym.integrations.ur5e import ur5e_spec; ur5e_spec().compile();"
            "assert 'robosuite' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_spec_attaches_to_a_scene_like_the_obstacle_arm():
    scene = mujoco.MjSpec()
    mount = scene.worldbody.add_body(name="arm_mount", pos=[1.1, 0, 0])
    mount.add_frame().attach_body(ur5e_spec().body("base"), "obstacle_arm_", "")
    m = scene.compile()
    assert m.njnt == 6 and m.joint(0).name == "obstacle_arm_shoulder_pan_joint"


def _vertices(model, data):
    pts = []
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mid = model.geom_dataid[g]
        adr, num = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        v = model.mesh_vert[adr:adr + num]
        pts.append(v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.concatenate(pts)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_every_point_moves_no_faster_than_the_bound(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, 6)
    qdot = rng.uniform(-1.0, 1.0, 6)
    data = mujoco.MjData(MODEL)
    h = 1e-6
    pts = []
    for sign in (-1.0, 1.0):
        data.qpos[:] = q + sign * h * qdot
        mujoco.mj_kinematics(MODEL, data)
        pts.append(_vertices(MODEL, data))
    speed = np.linalg.norm(pts[1] - pts[0], axis=1) / (2 * h)
    assert speed.max() <= ur5e_speed_bound(GEOMETRY, qdot) + 1e-6
    data.qpos[:] = q
    mujoco.mj_kinematics(MODEL, data)
    assert np.linalg.norm(_vertices(MODEL, data), axis=1).max() <= GEOMETRY.extent + 1e-9


def test_speed_bound_rejects_bad_rates():
    with pytest.raises(InvalidInputError):
        ur5e_speed_bound(GEOMETRY, np.ones(5))
    with pytest.raises(InvalidInputError):
        ur5e_speed_bound(GEOMETRY, [np.nan] * 6)


# -- FR3ReachDynamic with the UR5e ---------------------------------------------------------------
UR5E_ID = "psf_gym/FR3ReachDynamicUR5e-v0"


@pytest.fixture(scope="module")
def env():
    e = FR3ReachDynamicEnv(obstacle_arm="ur5e", n_moving=0)
    yield e
    e.close()


def _arm_vertices(model, data, geoms):
    """All collision vertices (N, 3) of ``geoms`` (mesh vertices; box corners) [m]."""
    return np.concatenate([geom_hull(model, int(g)) @ data.geom_xmat[g].reshape(3, 3).T
                           + data.geom_xpos[g] for g in geoms])


def _contact_time(env, seed, t_max=7.0):
    """First time [s] the UR5e touches the held-still FR3 (true GJK distance <= 0)."""
    env.reset(seed=seed)
    arm = HullDistanceQuery(env.model, env.index.robot_geoms, env.index.arm_geoms)
    zero = np.zeros(7, np.float32)
    while env.time < t_max:
        env.step(zero)
        if arm.min_distance(env.data) <= 0.0:
            return env.time
    return None


@pytest.fixture(scope="module")
def contacts(env):
    return {seed: _contact_time(env, seed) for seed in range(6)}


def test_id_is_registered_with_the_robosuite_ids_and_passes_check_env():
    assert UR5E_ID in ROBOSUITE_ENV_IDS and UR5E_ID not in psf_gym.envs.ENV_IDS
    e = gym.make(UR5E_ID)
    assert e.spec.max_episode_steps == 500 and e.unwrapped.obstacle_arm == "ur5e"
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_bad_obstacle_arm_and_missing_robosuite_raise_clear_errors(monkeypatch, tmp_path):
    with pytest.raises(UnknownOptionError, match=r"simple.*ur5e"):
        FR3ReachDynamicEnv(obstacle_arm="ur10e")
    with pytest.raises(InvalidInputError, match="UR5e description is missing"):
        FR3ReachDynamicEnv(obstacle_arm="ur5e", ur5e_root=str(tmp_path))

    def absent():
        raise RobosuiteUnavailableError("robosuite is not installed")

    monkeypatch.setattr("psf_gym.integrations.ur5e.robosuite_root", absent)
    with pytest.raises(RobosuiteUnavailableError):
        FR3ReachDynamicEnv(obstacle_arm="ur5e")


def test_scene_geometry_matches_the_standalone_ur5e(env):
    attached = arm_geometry(env.model, env.model.body("obstacle_arm_base").id)
    np.testing.assert_allclose(attached.reach, GEOMETRY.reach, atol=1e-12)
    assert attached.extent == pytest.approx(GEOMETRY.extent)
    assert env.index.arm_kind == "ur5e" and env.index.arm_qpos.size == 6


def test_seeding_is_reproducible(env):
    other = FR3ReachDynamicEnv(obstacle_arm="ur5e", n_moving=0)
    for seed in (3, 11):
        a, _ = env.reset(seed=seed)
        b, _ = other.reset(seed=seed)
        np.testing.assert_array_equal(a, b)
        pa, pb = env.obstacles.arm, other.obstacles.arm
        np.testing.assert_array_equal(pa.mount, pb.mount)
        np.testing.assert_array_equal(pa.joints.amplitudes, pb.joints.amplitudes)
    env.reset(seed=4)
    first = env.obstacles.arm.mount.copy()
    env.reset(seed=5)
    assert not np.array_equal(first, env.obstacles.arm.mount)
    other.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_measured_collision_point_speeds_respect_the_bound(env, seed):
    env.reset(seed=seed)
    arm, ix = env.obstacles.arm, env.index
    assert arm.speed_bound() <= env.obstacle_speed_bound + 1e-12
    data = mujoco.MjData(env.model)
    h = env.control_dt / env.n_substeps  # the env's substep [s]
    fastest = 0.0
    for t in np.arange(0.0, 12.0, 0.04):  # substep pairs (t, t + h) over 12 s
        pts = []
        for tt in (t, t + h):
            data.qpos[ix.arm_qpos] = arm.joints.at(tt)
            mujoco.mj_kinematics(env.model, data)
            # Hull vertices suffice: a rigid link's speed is convex in the point.
            pts.append(_arm_vertices(env.model, data, ix.arm_geoms))
        fastest = max(fastest, float(np.linalg.norm(pts[1] - pts[0], axis=1).max() / h))
    assert 0.2 * env.obstacle_speed_bound < fastest <= env.obstacle_speed_bound
    qs = arm.joints.at(np.arange(0.0, 30.0, 0.05))
    g = GEOMETRY
    assert np.all((qs >= g.q_min) & (qs <= g.q_max))


def test_held_still_fr3_is_hit_by_the_ur5e(contacts):
    assert sum(t is not None for t in contacts.values()) >= 4


def test_true_distance_uses_certified_gjk_for_mesh_pairs(env):
    env.reset(seed=2)
    dist = env._dist
    assert isinstance(dist, HullDistanceQuery)
    data = env.data
    for t in (0.0, 1.0, 2.5):
        env._probe.qpos[:] = data.qpos
        osim.write_motion(env._probe, env.index, env.obstacles, t)
        mujoco.mj_kinematics(env.model, env._probe)
        pair = dist.pairwise(env._probe)
        assert dist.min_distance(env._probe) == pytest.approx(pair.min(), abs=1e-9)
        # Where MuJoCo reports a positive distance it is right: GJK agrees with it.
        for i, r in enumerate(dist.robot):
            for j, o in enumerate(dist.obstacles):
                mj = mujoco.mj_geomDistance(env.model, env._probe, int(r), int(o), 0.5, None)
                if 1e-4 < mj < 0.5:
                    assert pair[i, j] == pytest.approx(mj, abs=2e-4)
        # The hull distance never exceeds the closest pair of collision vertices.
        fr3 = _arm_vertices(env.model, env._probe, dist.robot[:1])
        ur = _arm_vertices(env.model, env._probe, env.index.arm_geoms)
        gap = np.linalg.norm(fr3[:, None] - ur[None], axis=2).min()
        assert pair[0, np.isin(dist.obstacles, env.index.arm_geoms)].min() <= gap + 1e-9


def test_mesh_obstacle_shapes_cover_the_true_geoms(env):
    env.reset(seed=1)
    grid = VoxelGrid(*env.workspace, (50, 50, 50))
    half_diagonal = 0.5 * float(np.linalg.norm(np.broadcast_to(grid.spacing, 3)))
    for t in (0.0, 2.0):
        shapes = env.obstacle_shapes(t)
        meshes = [s for s in shapes if isinstance(s, ConvexMesh)]
        assert len(meshes) == 7  # the UR5e's 7 mesh links (its box is a Box)
        occ = grid.rasterize(shapes, inflate=half_diagonal)
        verts = _arm_vertices(env.model, env._probe, env.index.arm_geoms)
        inside = np.all((verts >= grid.lower) & (verts < grid.upper), axis=1)
        idx = np.floor((verts[inside] - grid.lower) / grid.spacing).astype(int)
        assert inside.sum() > 1000 and occ[idx[:, 0], idx[:, 1], idx[:, 2]].all()
        # No collision vertex of the UR5e lies outside the shapes.
        sd = np.array([s.signed_distance(verts) for s in shapes])
        assert sd.min(axis=0).max() <= 1e-6


@settings(max_examples=10, deadline=None)
@given(st.integers(0, MODEL.ngeom - 2))
def test_enclosing_polytope_contains_the_hull_within_5_mm(gid):
    hull = geom_hull(MODEL, gid)
    poly = enclosing_polytope(hull)
    assert ConvexMesh(poly).signed_distance(hull).max() <= 1e-6
    assert ConvexMesh(hull).signed_distance(poly).max() <= 0.005 + 1e-9


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_posed_mesh_equals_the_rehulled_transform(seed):
    rng = np.random.default_rng(seed)
    local = ConvexMesh(enclosing_polytope(geom_hull(MODEL, int(rng.integers(MODEL.ngeom - 1)))))
    quat = rng.normal(size=4)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat / np.linalg.norm(quat))
    rot, pos = rot.reshape(3, 3), rng.uniform(-1, 1, 3)
    fast, slow = posed_mesh(local, rot, pos), local.transformed(pos, rot)
    pts = pos + rng.normal(scale=0.15, size=(200, 3))
    np.testing.assert_allclose(fast.signed_distance(pts), slow.signed_distance(pts), atol=1e-9)
    np.testing.assert_allclose(np.array(fast.aabb()), np.array(slow.aabb()), atol=1e-12)
    # The rasterizer's certificates read the moved vertices too: the cells of the exact distance.
    grid = VoxelGrid(pos - 0.4, pos + 0.4, (24, 24, 24))
    centres = grid.points().reshape(-1, 3)
    for inflate in (0.0, 0.05, 0.15):
        brute = (fast.signed_distance(centres) <= inflate).reshape(grid.shape)
        np.testing.assert_array_equal(grid.rasterize([fast], inflate), brute)


def test_default_obstacle_arm_is_the_simple_arm():
    default, simple = FR3ReachDynamicEnv(), FR3ReachDynamicEnv(obstacle_arm="simple")
    assert default.index.arm_kind == "simple" and default.index.arm_qpos.size == 3
    a, _ = default.reset(seed=7)
    b, _ = simple.reset(seed=7)
    np.testing.assert_array_equal(a, b)
    assert default.obstacles.arm.reach is None  # the simple arm's ARM_REACH
    assert all(not isinstance(s, ConvexMesh) for s in default.obstacle_shapes())


def test_filter_prevents_every_ur5e_collision(contacts):
    early = sorted((t, s) for s, t in contacts.items() if t is not None)[:1]
    assert early and early[0][0] < 4.0
    for t_contact, seed in early:
        steps = max(300, int(np.ceil((t_contact + 0.3) / 0.01)))
        ep = run_episode(UR5E_ID, "adversarial:still", filter_on=True, seed=seed,
                         max_steps=steps, env_kwargs={"n_moving": 0},
                         wrapper_kwargs={"resolution": 0.04})
        assert not ep.collided and ep.min_distance > 0.0 and ep.steps == steps
