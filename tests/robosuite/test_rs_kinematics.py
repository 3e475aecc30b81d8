"""The adapter's Panda model matches robosuite's simulation: frames, end effector, hulls."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("robosuite")
from psf_gym.integrations.robosuite._compat import MAX_MUJOCO, mujoco_version

if mujoco_version() > MAX_MUJOCO:
    pytest.skip("robosuite 1.5.2 needs mujoco <= 3.9.0", allow_module_level=True)

import mujoco

from psf_gym.geometry import ConvexMesh
from psf_gym.integrations.robosuite.robot import geom_vertices
from psf_gym.robot import SurfaceSamples

pytestmark = pytest.mark.robosuite


def _random_q(robot, rng, n):
    return rng.uniform(robot.q_min, robot.q_max, size=(n, robot.nq))


def _sim_at(env, q, fingers=None):
    """A fresh MjData with the arm at q (and finger joints at ``fingers``), kinematics done."""
    d = mujoco.MjData(env.model)
    d.qpos[:] = env.data.qpos
    d.qpos[env._qpos] = q
    if fingers is not None:
        for j, value in fingers.items():
            d.qpos[env.model.jnt_qposadr[j]] = value
    mujoco.mj_kinematics(env.model, d)
    return d


def _to_base(env, pts):
    rot, pos = env.base_pose()
    return (np.asarray(pts) - pos) @ rot


def test_link_frames_and_end_effector_match_the_simulation(lift):
    robot, rng = lift.robot, np.random.default_rng(0)
    names = robot.link_names
    links = [n for n in names if n != "panda_link0"]
    origins = SurfaceSamples(np.array([names.index(n) for n in links]), np.zeros((len(links), 3)),
                             0.0, np.ones(len(links), bool), 0.0, 0.0)
    site = lift.model.site("gripper0_right_grip_site").id
    for q in _random_q(robot, rng, 6):
        d = _sim_at(lift, q)
        bodies = [lift.model.body(n.replace("panda_", "robot0_")).id for n in links]
        np.testing.assert_allclose(robot.positions(q, origins), _to_base(lift, d.xpos[bodies]),
                                   atol=1e-9)
        np.testing.assert_allclose(robot.ee_position(q), _to_base(lift, d.site_xpos[site]),
                                   atol=1e-9)


def _link_of_geom(env, gid):
    body = env.model.body(int(env.model.geom_bodyid[gid])).name
    if body.startswith("robot0_link"):
        name = body.replace("robot0_", "panda_")
        return "panda_link0" if name == "panda_link1" else name
    return "panda_link7"  # the hand and fingers ride on link 7 (through link 8)


def test_model_hulls_contain_every_protected_sim_geom(lift):
    """Every simulated collision vertex lies inside the model's hull of its link."""
    robot, rng, m = lift.robot, np.random.default_rng(1), lift.model
    slides = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
              and m.joint(j).name.startswith("gripper0_")]
    assert len(slides) == 2
    for q in _random_q(robot, rng, 4):
        opening = {j: rng.uniform(*m.jnt_range[j]) for j in slides}
        d = _sim_at(lift, q, opening)
        for gid in lift.policy.protected:
            li = robot.link_names.index(_link_of_geom(lift, gid))
            tri = robot.link_triangles(li).reshape(-1, 3)
            s = SurfaceSamples(np.full(len(tri), li), tri, 0.0, np.ones(len(tri), bool), 0.0, 0.0)
            hull = ConvexMesh(robot.positions(q, s))
            v, _ = geom_vertices(m, int(gid))
            world = v @ d.geom_xmat[gid].reshape(3, 3).T + d.geom_xpos[gid]
            sd = hull.signed_distance(_to_base(lift, world))
            # link 1's swept hull is built from 2-degree steps: a chord error of < 0.2 mm.
            tol = 2e-4 if li == 0 else 1e-6
            assert sd.max() <= tol, (m.geom(int(gid)).name, sd.max())


def test_jacobians_match_finite_differences(lift):
    robot = lift.robot
    samples = robot.sample_surface(0.1)
    q = robot.q_home
    jac = robot.jacobians(q, samples)
    step = 1e-6
    fd = np.stack([(robot.positions(q + step * e, samples) - robot.positions(q - step * e, samples))
                   / (2 * step) for e in np.eye(7)], axis=-1)
    np.testing.assert_allclose(jac, fd, atol=1e-7)
    # Link 1 is part of the fixed base: its samples are never constraints.
    assert not samples.movable[samples.link == robot.link_names.index("panda_link0")].any()


def test_contact_policy_roles(lift):
    roles = lift.policy.describe(lift.model)
    assert roles["task"] == ["cube_g0"]
    assert {"floor", "table_collision", "fixed_mount0_pedestal_col"} <= set(roles["obstacles"])
    assert not set(roles["obstacles"]) & set(roles["task"])
    assert set(roles["fingers"]) <= set(roles["gripper"]) <= set(roles["protected"])
    assert {"gripper0_right_finger1_pad_collision", "gripper0_right_finger2_pad_collision"} <= set(
        roles["fingers"])
    assert roles["base"] == ["robot0_link0_collision"]
    assert not any(n.startswith(("robot0_", "gripper0_")) for n in roles["obstacles"])


def test_shapes_match_the_geoms_mujoco_collides(lift):
    """At MuJoCo's closest pair of every (protected, obstacle) pair, the obstacle's point is on
    its shape (base frame, no growth) and the robot's point is at the exact distance from it."""
    from psf_gym.integrations.robosuite.shapes import scene_shapes

    robot, rng, m = lift.robot, np.random.default_rng(2), lift.model
    checked = 0
    for q in _random_q(robot, rng, 3):
        d = _sim_at(lift, q)
        rot, pos = lift.base_pose()
        shapes = scene_shapes(m, d, lift.policy.obstacles, rot, pos, 0.0)
        for gid in lift.policy.protected:
            for shape, oid in zip(shapes, lift.policy.obstacles, strict=True):
                fromto = np.zeros(6)
                dist = mujoco.mj_geomDistance(m, d, int(gid), int(oid), 10.0, fromto)
                if dist <= 1e-3:
                    continue
                on_robot, on_obstacle = _to_base(lift, fromto.reshape(2, 3))
                assert abs(shape.signed_distance(on_obstacle[None])[0]) <= 1e-5
                assert shape.signed_distance(on_robot[None])[0] == pytest.approx(dist, abs=1e-5)
                checked += 1
    assert checked > 100


def test_branch_and_bound_distance_equals_brute_force(lift):
    robot, rng = lift.robot, np.random.default_rng(3)
    for q in _random_q(robot, rng, 8):
        d = _sim_at(lift, q)
        brute = min(lift._dist.cutoff, float(lift._dist.pairwise(d).min()))
        assert lift._dist.min_distance(d) == pytest.approx(brute, abs=1e-12)


def test_importing_psf_gym_does_not_import_robosuite():
    code = ("import sys, psf_gym, psf_gym.envs, psf_gym.integrations.robosuite as r; r.register();"
            "assert 'robosuite' not in sys.modules, 'robosuite imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_true_distance_is_certified_where_mj_geom_distance_fails(lift):
    """Regression for google-deepmind/mujoco#3383: at robosuite's home pose MuJoCo 3.9 says
    the right finger touches the table (0.0); the certified GJK gives its real clearance,
    which the finger's lowest vertex confirms (the table top is a face: a vertex is closest)."""
    m = lift.model
    d = _sim_at(lift, lift.robot.q_home)
    finger, table = m.geom("gripper0_right_finger2_collision").id, m.geom("table_collision").id
    v, _ = geom_vertices(m, finger)
    lowest = (v @ d.geom_xmat[finger].reshape(3, 3).T + d.geom_xpos[finger])[:, 2].min()
    clearance = lowest - (d.geom_xpos[table][2] + m.geom_size[table][2])
    assert clearance > 0.15
    assert lift._dist.pair_distance(d, finger, table) == pytest.approx(clearance, abs=1e-7)


def test_gjk_bracket_against_brute_force_on_boxes():
    """GJK's bracket contains the distance from the hull to a box, found by dense sampling
    (an upper bound) and by its separating-plane certificate (a lower bound)."""
    from scipy.spatial.transform import Rotation

    from psf_gym.geometry import Box
    from psf_gym.integrations.robosuite._gjk import BOX, gjk_bracket

    rng = np.random.default_rng(4)
    for k in range(200):
        rot = Rotation.random(random_state=k).as_matrix()
        c, h = rng.normal(size=3) * 0.3, rng.uniform(0.05, 0.4, 3)
        pts = rng.normal(size=(10, 3)) * 0.08 + rng.normal(size=3) * 0.8
        lower, upper = gjk_bracket(pts, BOX, np.concatenate([c, rot.ravel(), h]),
                                   np.zeros((1, 3)))
        sampled = Box(c, h, rot).signed_distance(
            rng.dirichlet(np.full(10, 0.3), size=4000) @ pts).min()
        assert lower <= upper + 1e-12
        if upper > 0:
            assert upper <= min(sampled, Box(c, h, rot).signed_distance(pts).min()) + 1e-9
            assert upper - lower <= 1e-8
