"""RobotModel kinematics against MuJoCo (fr3.xml), pinocchio, the URDF and finite differences."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, cKDTree

from psf_gym.errors import InvalidParameterError, RobotModelError
from psf_gym.robot import (
    FINGER_OPENING,
    TCP_OFFSET,
    RobotModel,
    SurfaceSamples,
    fr3,
    fr3_assets,
    fr3_mjcf_path,
    fr3_mjcf_string,
)

FINGERS = {"fr3_finger_joint1": FINGER_OPENING, "fr3_finger_joint2": FINGER_OPENING}


@pytest.fixture(scope="module")
def robot():
    return fr3()


@pytest.fixture(scope="module")
def samples(robot):
    return robot.sample_surface(0.05)


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_string(fr3_mjcf_string())
    return model, mujoco.MjData(model)


def set_mj(mj, robot, q):
    model, data = mj
    for name, value in zip(robot.joint_names, q, strict=True):
        data.qpos[model.joint(name).qposadr[0]] = value
    for name in ("finger_joint1", "finger_joint2"):
        data.qpos[model.joint(name).qposadr[0]] = FINGER_OPENING
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    return data


def random_q(robot, rng):
    return rng.uniform(robot.q_min, robot.q_max)


def test_positions_and_jacobians_match_mujoco(robot, samples, mj):
    model, _ = mj
    rng = np.random.default_rng(0)
    for q in [robot.q_home, *(random_q(robot, rng) for _ in range(8))]:
        data = set_mj(mj, robot, q)
        pos, jac = robot.kinematics(q, samples)
        cols = [model.joint(n).dofadr[0] for n in robot.joint_names]
        for i, (li, p) in enumerate(zip(samples.link, samples.points, strict=True)):
            body = model.body(robot.link_names[li]).id
            world = data.xpos[body] + data.xmat[body].reshape(3, 3) @ p
            assert np.linalg.norm(pos[i] - world) < 1e-6
            jp = np.zeros((3, model.nv))
            mujoco.mj_jac(model, data, jp, None, world, body)
            np.testing.assert_allclose(jac[i], jp[:, cols], atol=1e-6)


def test_positions_equal_first_block_of_kinematics(robot, samples):
    q = random_q(robot, np.random.default_rng(3))
    pos, jac = robot.kinematics(q, samples)
    np.testing.assert_array_equal(robot.positions(q, samples), pos)
    np.testing.assert_array_equal(robot.jacobians(q, samples), jac)
    assert jac.shape == (len(samples.link), 3, robot.nq)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_jacobians_match_finite_differences(seed):
    robot = fr3()
    samples = robot.sample_surface(0.1)
    q = random_q(robot, np.random.default_rng(seed))
    jac = robot.jacobians(q, samples)
    h = 1e-6
    for k in range(robot.nq):
        dq = np.zeros(robot.nq)
        dq[k] = h
        fd = (robot.positions(q + dq, samples) - robot.positions(q - dq, samples)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, k], fd, atol=1e-7)
    fd_ee = np.column_stack(
        [
            (robot.ee_position(q + h * e) - robot.ee_position(q - h * e)) / (2 * h)
            for e in np.eye(robot.nq)
        ]
    )
    np.testing.assert_allclose(robot.ee_jacobian(q), fd_ee, atol=1e-7)


def test_base_link_does_not_move(robot, samples):
    base = samples.link == 0
    assert robot.link_names[0] == "fr3_link0"
    assert not samples.movable[base].any() and samples.movable[~base].all()
    jac = robot.jacobians(random_q(robot, np.random.default_rng(1)), samples)
    assert np.all(jac[base] == 0.0)
    # A link's Jacobian has no column for joints after it on the chain.
    for li in range(1, len(robot.link_names)):
        assert np.all(jac[samples.link == li][:, :, li:] == 0.0)


def test_collision_geometry_is_mujocos(robot, mj):
    """Each link's hull vertices coincide with MuJoCo's collision geoms of that link."""
    model, _ = mj
    rng = np.random.default_rng(2)
    q = random_q(robot, rng)
    data = set_mj(mj, robot, q)
    named = set()
    for li, link in enumerate(robot.link_names):
        mine_local = np.unique(robot.link_triangles(li).reshape(-1, 3), axis=0)
        idx = np.full(len(mine_local), li)
        mine = robot.positions(q, SurfaceSamples(idx, mine_local, 0.0, idx > 0, 0.0, 0.0))
        theirs = []
        for name in robot.mujoco_collision_geoms[link]:
            g = model.geom(name)
            named.add(g.id)
            assert model.body(g.bodyid[0]).name in robot.link_bodies[link]
            rot, pos = data.geom_xmat[g.id].reshape(3, 3), data.geom_xpos[g.id]
            if g.type[0] == mujoco.mjtGeom.mjGEOM_MESH:
                adr, num = model.mesh_vertadr[g.dataid[0]], model.mesh_vertnum[g.dataid[0]]
                local = model.mesh_vert[adr : adr + num].astype(np.float64)
            else:
                assert g.type[0] == mujoco.mjtGeom.mjGEOM_BOX
                signs = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
                local = signs * g.size
            verts = local @ rot.T + pos
            theirs.append(verts[ConvexHull(verts).vertices])
        theirs = np.concatenate(theirs)
        assert cKDTree(mine).query(theirs)[0].max() < 1e-6, link
        assert cKDTree(theirs).query(mine)[0].max() < 1e-6, link
    colliding = {
        i for i in range(model.ngeom) if model.geom_contype[i] or model.geom_conaffinity[i]
    }
    assert named == colliding


def test_joint_limits_are_the_tighter_and_shared_with_mujoco(robot, mj):
    model, _ = mj
    folder = fr3_assets()
    xml = {j.get("name"): j for j in ET.parse(folder / "fr3.xml").getroot().iter("joint")}
    urdf = {j.get("name"): j for j in ET.parse(folder / "fr3.urdf").getroot().iter("joint")}
    for k, name in enumerate(robot.joint_names):
        lo_x, hi_x = map(float, xml[name].get("range").split())
        lim = urdf[name].find("limit")
        assert robot.q_min[k] == max(lo_x, float(lim.get("lower")))
        assert robot.q_max[k] == min(hi_x, float(lim.get("upper")))
        assert robot.v_max[k] == float(lim.get("velocity"))
        np.testing.assert_array_equal(model.joint(name).range, [robot.q_min[k], robot.q_max[k]])
    np.testing.assert_allclose(robot.v_max, [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
    assert np.all(robot.q_min <= robot.q_home) and np.all(robot.q_home <= robot.q_max)
    assert robot.joint_names == tuple(f"fr3_joint{i}" for i in range(1, 8))


def test_urdf_loads_through_the_generic_path(robot, samples):
    """fr3.urdf via from_urdf (the route a robosuite Panda URDF takes) matches fr3()."""
    urdf = RobotModel.from_urdf(
        fr3_assets() / "fr3.urdf", ee_frame="fr3_hand_tcp", fixed_joints=FINGERS
    )
    assert urdf.nq == 7 and urdf.link_names == robot.link_names
    assert set(urdf.link_bodies["fr3_link7"]) == {
        "fr3_link7",
        "fr3_hand",
        "fr3_leftfinger",
        "fr3_rightfinger",
    }
    rng = np.random.default_rng(4)
    for q in (robot.q_home, random_q(robot, rng), random_q(robot, rng)):
        p_mj, j_mj = robot.kinematics(q, samples)
        p_ur, j_ur = urdf.kinematics(q, samples)
        assert np.abs(p_mj - p_ur).max() < 1e-6 and np.abs(j_mj - j_ur).max() < 1e-6
        assert np.linalg.norm(urdf.ee_position(q) - robot.ee_position(q)) < 1e-6
    for li in range(7):  # same collision STL files on the arm links
        a = np.unique(robot.link_triangles(li).reshape(-1, 3), axis=0)
        b = np.unique(urdf.link_triangles(li).reshape(-1, 3), axis=0)
        assert cKDTree(a).query(b)[0].max() < 1e-6
    assert np.all(urdf.q_min <= robot.q_min) and np.all(urdf.q_max >= robot.q_max)
    np.testing.assert_array_equal(urdf.v_max, robot.v_max)


def test_ee_is_franka_tcp(robot):
    model = pin.buildModelFromUrdf(str(fr3_assets() / "fr3.urdf"))
    data = model.createData()
    q = np.concatenate([random_q(robot, np.random.default_rng(5)), [0.04, 0.04]])
    pin.framesForwardKinematics(model, data, q)
    tcp = data.oMf[model.getFrameId("fr3_hand_tcp")].translation
    assert np.linalg.norm(robot.ee_position(q[:7]) - tcp) < 1e-6
    assert TCP_OFFSET[2] == pytest.approx(0.1034)


URDF_TOY = """<robot name="toy">
  <link name="base"><collision><geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
  <link name="slider"><collision><origin xyz="0 0 0.05"/>
    <geometry><cylinder radius="0.04" length="0.1"/></geometry></collision></link>
  <link name="arm"><collision><origin xyz="0.1 0 0" rpy="0 1.5707963 0"/>
    <geometry><cylinder radius="0.03" length="0.2"/></geometry></collision></link>
  <link name="tip"><collision><geometry><sphere radius="0.02"/></geometry></collision></link>
  <joint name="j1" type="prismatic"><parent link="base"/><child link="slider"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="0.3" velocity="0.5" effort="10"/></joint>
  <joint name="j2" type="revolute"><parent link="slider"/><child link="arm"/>
    <origin xyz="0 0 0.1" rpy="0.3 0 0.2"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-2" upper="2" velocity="1.5" effort="10"/></joint>
  <joint name="j3" type="fixed"><parent link="arm"/><child link="tip"/>
    <origin xyz="0.25 0 0"/></joint>
</robot>"""


def test_generic_joints_and_primitives_match_pinocchio(tmp_path):
    path = tmp_path / "toy.urdf"
    path.write_text(URDF_TOY)
    toy = RobotModel.from_urdf(path, ee_frame="tip")
    assert toy.link_names == ("base", "slider", "arm")
    assert toy.mujoco_collision_geoms["arm"] == ["arm_0", "tip_0"]
    assert 0 < toy.surface_error <= 2e-4
    s = toy.sample_surface(0.02)
    model = toy.pin_model
    data = model.createData()
    q = np.array([0.17, 0.9])
    pin.computeJointJacobians(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    pos, jac = toy.kinematics(q, s)
    for i, (li, p) in enumerate(zip(s.link, s.points, strict=True)):
        fid = model.getFrameId(toy.link_names[li])
        np.testing.assert_allclose(pos[i], data.oMf[fid].act(p), atol=1e-12)
        frame = pin.SE3(np.eye(3), p)
        model_frame = pin.Frame(
            "tmp",
            model.frames[fid].parentJoint,
            fid,
            model.frames[fid].placement * frame,
            pin.FrameType.OP_FRAME,
        )
        tmp_model = pin.Model(model)
        tid = tmp_model.addFrame(model_frame)
        tmp_data = tmp_model.createData()
        jf = pin.computeFrameJacobian(tmp_model, tmp_data, q, tid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jac[i], jf[:3], atol=1e-12)
    tip = data.oMf[model.getFrameId("tip")].translation
    np.testing.assert_allclose(toy.ee_position(q), tip, atol=1e-12)


def test_unparsable_urdf_geometry_is_an_error(tmp_path):
    path = tmp_path / "capsule.urdf"
    path.write_text(
        URDF_TOY.replace('<sphere radius="0.02"/>', '<capsule radius="0.02" length="0.1"/>')
    )
    with pytest.raises(RobotModelError, match="1 of 4 collision elements"):
        RobotModel.from_urdf(path, ee_frame="tip")


MJCF_TOY = """<mujoco model="toy">
  <compiler eulerseq="zyx"/>
  <default>
    <default class="arm"><geom type="capsule" size="0.03"/>
      <default class="ghost"><geom contype="0" conaffinity="0"/></default>
      <default class="pad">
        <geom type="box" size="0.01 0.02 0.03" pos="0.1 0.02 0" euler="10 20 30"/>
      </default>
    </default>
  </default>
  <worldbody>
    <geom type="cylinder" size="0.1 0.05" pos="0 0 0.05"/>
    <body name="b1" pos="0 0 0.1" childclass="arm">
      <joint name="j1" axis="0 0 1" range="-2 2"/>
      <geom fromto="0 0 0 0 0 0.3"/>
      <geom class="ghost" type="sphere" size="0.5"/>
      <body name="b2" pos="0 0 0.3" axisangle="1 0 0 30">
        <joint name="j2" type="slide" axis="0.6 0.8 0" range="0 0.2"/>
        <geom class="pad"/>
        <geom type="sphere" size="0.04" pos="0 0 0.2" xyaxes="0 1 0 -1 0 0"/>
        <geom type="ellipsoid" size="0.01 0.02 0.03" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_mjcf_reader_matches_mujoco(tmp_path):
    """Defaults, childclass, degrees, euler/axisangle/xyaxes/fromto: placed as MuJoCo does."""
    path = tmp_path / "toy.xml"
    path.write_text(MJCF_TOY)
    toy = RobotModel.from_mjcf(path, ee_frame="b2", v_max=[1.0, 1.0])
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    q = np.array([0.7, 0.15])
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    assert toy.link_names == ("universe", "b1", "b2")
    assert toy.link_bodies["universe"] == ["world"]
    assert [len(v) for v in toy.mujoco_collision_geoms.values()] == [1, 1, 2]
    s = toy.sample_surface(0.02)
    pos = toy.positions(q, s)
    link_of = {b: toy.link_names.index(k) for k, bs in toy.link_bodies.items() for b in bs}
    gids = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    glink = np.array([link_of[model.body(model.geom_bodyid[g]).name] for g in gids])
    dist = np.array([[_mj_distance(model, data, g, p) for g in gids] for p in pos])
    own = glink[None, :] == s.link[:, None]
    # every sample lies on the surface of a collision geom of its own link ...
    assert np.all(np.where(own, np.abs(dist), np.inf).min(axis=1) <= toy.surface_error + 1e-9)
    # ... and every collision geom carries samples
    assert np.all(np.where(own, np.abs(dist), np.inf).min(axis=0) <= toy.surface_error + 1e-9)


def _mj_distance(model, data, gid, point):
    """Signed distance from a world point to a primitive geom (MuJoCo's pose and size)."""
    local = data.geom_xmat[gid].reshape(3, 3).T @ (point - data.geom_xpos[gid])
    size, kind = model.geom_size[gid], model.geom_type[gid]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.linalg.norm(local) - size[0]
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        z = np.clip(local[2], -size[1], size[1])
        return np.linalg.norm(local - [0, 0, z]) - size[0]
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        d = np.array([np.hypot(local[0], local[1]) - size[0], abs(local[2]) - size[1]])
        return min(d.max(), 0.0) + np.linalg.norm(np.maximum(d, 0.0))
    assert kind == mujoco.mjtGeom.mjGEOM_BOX
    d = np.abs(local) - size
    return min(d.max(), 0.0) + np.linalg.norm(np.maximum(d, 0.0))


def test_bad_input_raises_clear_errors(robot, samples):
    with pytest.raises(RobotModelError, match=r"shape \(7,\)"):
        robot.positions(np.zeros(6), samples)
    with pytest.raises(RobotModelError, match="NaN"):
        robot.jacobians(np.full(7, np.nan), samples)
    with pytest.raises(RobotModelError, match="numeric"):
        robot.ee_position("home")
    bad = samples._replace(link=np.full_like(samples.link, 99))
    with pytest.raises(RobotModelError, match="out of range"):
        robot.positions(robot.q_home, bad)
    bad = samples._replace(points=np.full_like(samples.points, np.inf))
    with pytest.raises(RobotModelError, match="NaN or inf"):
        robot.kinematics(robot.q_home, bad)
    for eps in (0.0, -0.1, np.nan, robot.extent * 1.01):
        with pytest.raises(InvalidParameterError, match="eps must be in"):
            robot.sample_surface(eps)
    with pytest.raises(InvalidParameterError, match="delta"):
        robot.sample_surface(0.05, delta=0.1)
    with pytest.raises(InvalidParameterError, match="dense points"):
        robot.sample_surface(0.0005)
    with pytest.raises(RobotModelError, match="not in the model"):
        RobotModel.from_mjcf(fr3_mjcf_path(), ee_frame="nope", v_max=np.ones(9))
    with pytest.raises(RobotModelError, match="fixed joint 'nope'"):
        RobotModel.from_mjcf(fr3_mjcf_path(), ee_frame="hand", fixed_joints={"nope": 0.0})
    with pytest.raises(RobotModelError, match="not found"):
        RobotModel.from_urdf("/nonexistent.urdf", ee_frame="x")
    with pytest.raises(RobotModelError, match="v_max must be 9 finite"):
        RobotModel.from_mjcf(fr3_mjcf_path(), ee_frame="hand")  # MJCF has no speed limits


def test_caching_and_mapping(robot):
    assert fr3() is robot
    assert robot.sample_surface(0.05) is robot.sample_surface(0.05)
    assert robot.sample_surface(0.05, seed=1) is not robot.sample_surface(0.05)
    assert robot.link_bodies["fr3_link7"] == ["fr3_link7", "hand", "left_finger", "right_finger"]
    assert fr3_mjcf_path().read_text() == fr3_mjcf_string()
