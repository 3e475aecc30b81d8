"""MuJoCo scene assembly for the FR3 reaching environments.

The scene is built once per layout with :class:`mujoco.MjSpec`: the FR3 of franky-sim
(``fr3.xml``, fingers fixed open, joint ranges set to the robot model's limits), a table whose
top is the plane ``z = 0``, a fixed number of obstacle *slots* (world-body boxes and spheres,
mocap spheres, optionally a 3-link arm of the project's own MJCF carrying a ball) and two
invisible probe geoms used for the fairness checks. Compiling the meshes takes about a second,
so every reset only rewrites slot poses and sizes in ``model`` (see :mod:`.obstacles`) instead of
recompiling; compiled models are cached per process and copied per environment.

Contacts: robot collision geoms have ``contype=1, conaffinity=0`` and obstacle geoms
``contype=0, conaffinity=1``, so MuJoCo only ever creates robot–obstacle contacts (no self
contacts, none among obstacles).
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

FR3_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
FINGER_OPENING = 0.04  # [m] per finger, the "home" keyframe of fr3.xml (fingers open)
EE_OFFSET = 0.1034  # [m] TCP (between the fingertips) along the hand's z axis
TABLE_HALF = (1.2, 1.2, 0.02)  # [m] table top at z = 0
OBSTACLE_GROUP = 1  # geom group of every obstacle (the depth sensor sees only this group)
PROBE_GROUP = 5
_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)  # [N m/rad], franky-sim's servos
_KV = (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)  # [N m s/rad]

ARM_MJCF = """
<mujoco model="obstacle_arm">
  <worldbody>
    <body name="base">
      <geom name="column" type="capsule" fromto="0 0 0.05 0 0 0.55" size="0.06" rgba=".3 .3 .8 1"/>
      <body name="link1" pos="0 0 0.6" gravcomp="1">
        <joint name="yaw" axis="0 0 1" damping="1"/>
        <geom name="shoulder" type="sphere" size="0.07" mass="2" rgba=".3 .3 .8 1"/>
        <body name="link2" gravcomp="1">
          <joint name="pitch" axis="0 1 0" damping="1"/>
          <geom name="upper" type="capsule" fromto="0 0 0 0.45 0 0" size="0.045" mass="2"
                rgba=".3 .3 .8 1"/>
          <body name="link3" pos="0.45 0 0" gravcomp="1">
            <joint name="elbow" axis="0 1 0" damping="1"/>
            <geom name="fore" type="capsule" fromto="0 0 0 0.4 0 0" size="0.04" mass="1"
                  rgba=".3 .3 .8 1"/>
            <geom name="ball" type="sphere" pos="0.4 0 0" size="0.08" mass="0.5" rgba=".9 .5 .1 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
ARM_LINKS = (0.45, 0.4)  # [m] upper arm and forearm of ARM_MJCF
ARM_SHOULDER_HEIGHT = 0.6  # [m]
ARM_BALL_RADIUS = 0.08  # [m]


ARM_KINDS = ("simple", "ur5e")  # the obstacle arms a scene can carry


class SceneLayout(NamedTuple):
    """Number of obstacle slots of each kind (fixed per environment).

    ``arm`` picks the obstacle arm when ``with_arm``: ``"simple"`` (:data:`ARM_MJCF`) or
    ``"ur5e"`` (robosuite's UR5e collision meshes, :mod:`psf_gym.integrations.ur5e`, read from
    ``arm_root``, robosuite's package folder; default: the installed robosuite).
    """

    n_boxes: int
    n_spheres: int
    n_moving: int
    with_arm: bool
    arm: str = "simple"
    arm_root: str | None = None


class RobotLimits(NamedTuple):
    """FR3 limits shared by MuJoCo and the robot model, shapes (7,)."""

    q_min: np.ndarray  # [rad]
    q_max: np.ndarray  # [rad]
    v_max: np.ndarray  # [rad/s]
    q_home: np.ndarray  # [rad]
    tau_max: np.ndarray  # [N m]


class SceneIndex(NamedTuple):
    """Ids into a compiled scene model."""

    qpos: np.ndarray  # (7,) FR3 qpos addresses
    dof: np.ndarray  # (7,) FR3 dof addresses
    robot_geoms: np.ndarray  # collision geoms of FR3 bodies except fr3_link0
    robot_bodies: np.ndarray  # every FR3 body id (fr3_link0 included)
    table: int
    boxes: np.ndarray
    spheres: np.ndarray
    moving: np.ndarray  # sphere geoms on mocap bodies
    moving_mocap: np.ndarray  # their mocap ids
    arm_geoms: np.ndarray
    arm_qpos: np.ndarray  # (3,) simple arm, (6,) UR5e or (0,)
    arm_dof: np.ndarray
    arm_base: int  # body id of the arm's base (-1 without arm)
    ee_site: int
    goal_site: int
    probe_keepout: int
    probe_goal: int
    arm_kind: str = "simple"  # one of ARM_KINDS (meaningful only with arm_base >= 0)


def fr3_xml_path() -> Path:
    """franky-sim's fr3.xml as patched by :func:`psf_gym.robot.fr3_mjcf_path`.

    That file is fr3.xml with an absolute meshdir, the robot model's joint ranges and named
    collision geoms (``hand_collision_0``, ``left_finger_collision_0``, ...), so MuJoCo geom
    names match ``RobotModel.mujoco_collision_geoms``.
    """
    from psf_gym.robot import fr3_mjcf_path

    return Path(fr3_mjcf_path())


@functools.lru_cache(maxsize=1)
def robot_limits() -> RobotLimits:
    """FR3 limits shared with :mod:`psf_gym.robot` (tighter of fr3.xml and fr3.urdf ranges)."""
    from psf_gym.robot.assets import fr3_home, fr3_joint_limits

    lim = fr3_joint_limits()
    spec = mujoco.MjSpec.from_file(str(fr3_xml_path()))
    tau = np.array([spec.joint(n).actfrcrange[1] for n in FR3_JOINTS], dtype=np.float64)
    q_min, q_max = np.asarray(lim.q_min, float), np.asarray(lim.q_max, float)
    q_home = np.clip(np.asarray(fr3_home(), float), q_min, q_max)
    return RobotLimits(q_min, q_max, np.asarray(lim.v_max, float), q_home, tau)


def _obstacle_geom(body, name: str, gtype, size, pos=(0.0, 0.0, -10.0), rgba=(0.8, 0.3, 0.3, 1)):
    return body.add_geom(
        name=name, type=gtype, size=list(size), pos=list(pos), rgba=list(rgba),
        group=OBSTACLE_GROUP, contype=0, conaffinity=1, mass=0, density=0,
    )


def _fr3_spec(limits: RobotLimits) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(fr3_xml_path()))
    # Fingers become fixed bodies at FINGER_OPENING; the gripper actuator, tendon and
    # equality go with them, and franky's position servos are replaced by our motors.
    for elem in [*spec.actuators, *spec.equalities, *spec.tendons, *spec.keys]:
        spec.delete(elem)
    for name, sign in (("finger_joint1", 1.0), ("finger_joint2", -1.0)):
        joint = spec.joint(name)
        body = joint.parent
        spec.delete(joint)
        body.pos = [0.0, sign * FINGER_OPENING, body.pos[2]]
    # Dynamic mode: a position servo on the integrated reference (ctrl = q_ref) plus a velocity
    # servo (ctrl = v_cmd); MuJoCo's implicitfast integrator treats both velocity gains
    # implicitly, so franky's stiff gains stay stable at 2 ms. The joints' actuatorfrcrange
    # (87/12 N m) clamps their sum; gravity is compensated by body gravcomp.
    for i, name in enumerate(FR3_JOINTS):
        spec.joint(name).range = [limits.q_min[i], limits.q_max[i]]
        for kind, gain in (("pos", _KP[i]), ("vel", _KV[i])):
            act = spec.add_actuator(name=f"{kind}{i + 1}", target=name,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            if kind == "pos":
                act.set_to_position(kp=gain)
            else:
                act.set_to_velocity(kv=gain)
    for body in spec.bodies:
        if body.name.startswith("fr3_") or body.name in ("hand", "left_finger", "right_finger"):
            body.gravcomp = 1.0
    spec.body("hand").add_site(name="ee_site", pos=[0, 0, EE_OFFSET], size=[0.01, 0, 0])
    for geom in spec.geoms:
        if geom.contype or geom.conaffinity:  # collision geoms only (visual ones are 0/0)
            geom.contype, geom.conaffinity = 1, 0
    return spec


def _arm_spec(layout: SceneLayout) -> mujoco.MjSpec:
    if layout.arm == "simple":
        return mujoco.MjSpec.from_string(ARM_MJCF)
    if layout.arm != "ur5e":
        from psf_gym.errors import UnknownOptionError

        raise UnknownOptionError("obstacle arm", layout.arm, ARM_KINDS)
    from psf_gym.integrations.ur5e import ur5e_spec

    arm = ur5e_spec(layout.arm_root)
    for body in arm.bodies:  # driven kinematically: gravity must not fight the overwrite
        body.gravcomp = 1.0
    for geom in arm.geoms:
        geom.rgba = [0.3, 0.3, 0.8, 1.0]
    return arm


@functools.lru_cache(maxsize=8)
def _compiled(layout: SceneLayout, limits_key: bytes) -> mujoco.MjModel:
    limits = robot_limits()
    spec = _fr3_spec(limits)
    spec.option.timestep = 0.002
    spec.visual.global_.offwidth, spec.visual.global_.offheight = 640, 480
    world = spec.worldbody
    box, sphere = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE
    _obstacle_geom(world, "obstacle_table", box, TABLE_HALF, (0, 0, -TABLE_HALF[2]),
                   (0.55, 0.45, 0.35, 1))
    for i in range(layout.n_boxes):
        _obstacle_geom(world, f"obstacle_box{i}", box, (0.05, 0.05, 0.05))
    for i in range(layout.n_spheres):
        _obstacle_geom(world, f"obstacle_sphere{i}", sphere, (0.05, 0, 0))
    for i in range(layout.n_moving):
        body = world.add_body(name=f"mover{i}", mocap=True, pos=[0, 0, -10])
        _obstacle_geom(body, f"obstacle_moving{i}", sphere, (0.05, 0, 0), (0, 0, 0),
                       (0.9, 0.6, 0.1, 1))
    if layout.with_arm:
        arm = _arm_spec(layout)
        for geom in arm.geoms:
            geom.group, geom.contype, geom.conaffinity = OBSTACLE_GROUP, 0, 1
        mount = world.add_body(name="arm_mount", pos=[1.1, 0, 0])
        mount.add_frame().attach_body(arm.body("base"), "obstacle_arm_", "")
    for name, gtype, size in (("probe_keepout", mujoco.mjtGeom.mjGEOM_CYLINDER, (0.3, 0.3, 0)),
                              ("probe_goal", sphere, (0.2, 0, 0))):
        world.add_geom(name=name, type=gtype, size=list(size), pos=[0, 0, -10], group=PROBE_GROUP,
                       contype=0, conaffinity=0, rgba=[0, 0, 0, 0])
    world.add_site(name="goal_marker", size=[0.025, 0, 0], rgba=[0.1, 0.9, 0.2, 0.8],
                   pos=[0, 0, -10])
    eye, target = np.array([1.9, -1.5, 1.4]), np.array([0.1, 0.0, 0.4])
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    world.add_camera(name="overview", pos=eye.tolist(),
                     xyaxes=[*right.tolist(), *np.cross(right, fwd).tolist()])
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7])
    return spec.compile()


def build_model(layout: SceneLayout) -> mujoco.MjModel:
    """A fresh copy of the compiled scene for ``layout`` (compiled once per process)."""
    limits = robot_limits()
    key = np.concatenate([limits.q_min, limits.q_max]).tobytes()
    return copy.copy(_compiled(layout, key))


def _ids(model: mujoco.MjModel, prefix: str, kind=mujoco.mjtObj.mjOBJ_GEOM) -> np.ndarray:
    count = {mujoco.mjtObj.mjOBJ_GEOM: model.ngeom, mujoco.mjtObj.mjOBJ_BODY: model.nbody}[kind]
    names = [mujoco.mj_id2name(model, kind, i) or "" for i in range(count)]
    return np.array([i for i, n in enumerate(names) if n.startswith(prefix)], dtype=np.int64)


def index_scene(model: mujoco.MjModel) -> SceneIndex:
    """Look up every id the environment needs in a model made by :func:`build_model`."""
    joints = [model.joint(n) for n in FR3_JOINTS]
    base = model.body("base").id
    robot_bodies = np.array([b for b in range(model.nbody) if model.body_rootid[b] == base])
    link0 = model.body("fr3_link0").id
    robot_geoms = np.array([
        g for g in range(model.ngeom)
        if model.geom_bodyid[g] in robot_bodies and model.geom_bodyid[g] != link0
        and model.geom_contype[g]
    ])
    moving = _ids(model, "obstacle_moving")
    # Every joint of the attached arm, in model order (yaw, pitch, elbow for the simple arm;
    # shoulder_pan ... wrist_3 for the UR5e).
    arm_j = [model.joint(i) for i in range(model.njnt)
             if model.joint(i).name.startswith("obstacle_arm_")]
    has_arm = bool(arm_j)
    arm_qpos = np.array([j.qposadr[0] for j in arm_j], dtype=np.int64)
    arm_dof = np.array([j.dofadr[0] for j in arm_j], dtype=np.int64)
    mocap = np.array([model.body_mocapid[model.geom_bodyid[g]] for g in moving], dtype=np.int64)
    # MotionTable.apply writes these with slices.
    assert np.array_equal(mocap, np.arange(mocap.size))
    assert np.all(np.diff(arm_qpos) == 1) and np.all(np.diff(arm_dof) == 1)
    return SceneIndex(
        qpos=np.array([j.qposadr[0] for j in joints]), dof=np.array([j.dofadr[0] for j in joints]),
        robot_geoms=robot_geoms, robot_bodies=robot_bodies, table=model.geom("obstacle_table").id,
        boxes=_ids(model, "obstacle_box"), spheres=_ids(model, "obstacle_sphere"), moving=moving,
        moving_mocap=mocap,
        arm_geoms=_ids(model, "obstacle_arm_"),
        arm_qpos=arm_qpos, arm_dof=arm_dof,
        arm_base=model.body("arm_mount").id if has_arm else -1,
        ee_site=model.site("ee_site").id, goal_site=model.site("goal_marker").id,
        probe_keepout=model.geom("probe_keepout").id,
        probe_goal=model.geom("probe_goal").id,
        arm_kind="ur5e" if arm_j and arm_j[0].name == "obstacle_arm_shoulder_pan_joint"
        else "simple",
    )


def set_geom(model: mujoco.MjModel, gid: int, kind: str, size, pos, rotation=None) -> None:
    """Write a box (half extents) or sphere (radius) slot and keep its bounds consistent.

    ``geom_rbound`` and ``geom_aabb`` are what MuJoCo's broad phases (and ``mj_geomDistance``'s
    early exit) read, so they are updated together with the size.
    """
    size = np.asarray(size, dtype=np.float64)
    if kind == "box":
        model.geom_size[gid] = size
        model.geom_aabb[gid] = [0, 0, 0, *size]
        model.geom_rbound[gid] = float(np.linalg.norm(size))
    else:
        r = float(size.reshape(-1)[0])
        model.geom_size[gid] = [r, 0, 0]
        model.geom_aabb[gid] = [0, 0, 0, r, r, r]
        model.geom_rbound[gid] = r
    model.geom_pos[gid] = pos
    quat = np.array([1.0, 0, 0, 0])
    if rotation is not None:
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).reshape(9))
    model.geom_quat[gid] = quat


def hide_geom(model: mujoco.MjModel, gid: int) -> None:
    """Park an unused slot far below the table (it is also dropped from the active list)."""
    set_geom(model, gid, "sphere", (0.01,), (0.0, 0.0, -10.0 - 0.1 * gid))
