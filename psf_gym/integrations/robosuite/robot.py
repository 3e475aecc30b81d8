"""The robosuite Panda as a :class:`psf_gym.robot.RobotModel`.

Kinematics and arm collision hulls come from robosuite's own ``panda_arm.urdf`` (bullet
data; its link frames equal the simulated bodies ``robot0_link*`` to 1e-11 m, see
``tests/robosuite``). The hand is read from the simulation: every collision geom of the
gripper, expressed in ``panda_link8``; each finger's geom is stored as the hull of its poses
at both ends of its slide range, so one fixed hull covers every opening (a translation
sweeps the hull of its end poses). The end effector is robosuite's ``grip_site``.

Link 1 only turns about the vertical base axis, so no joint motion changes its distance to
the static scene: it is merged into the fixed base (the hull of its poses over the whole
joint range, attached to ``panda_link0``). Its samples are then never constraints (the
region swept by link 0 and link 1 is the base keep-out that robosuite's scenes keep clear).
"""

from __future__ import annotations

from itertools import product
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from psf_gym.errors import RobotModelError
from psf_gym.integrations.robosuite._compat import robosuite_root
from psf_gym.robot import RobotModel, loaders
from psf_gym.robot import mesh as meshes
from psf_gym.robot.mesh import ConvexPiece

PANDA_DESCRIPTION = "models/assets/bullet_data"
PANDA_URDF = "panda_description/urdf/panda_arm.urdf"
#: Angular step [rad] of the swept hull of link 1 (it is never a constraint: no accuracy need).
SWEEP_STEP = np.deg2rad(2.0)


def panda_urdf_path() -> Path:
    """Path of robosuite's ``panda_arm.urdf`` (found without importing robosuite)."""
    path = robosuite_root() / PANDA_DESCRIPTION / PANDA_URDF
    if not path.is_file():
        raise RobotModelError(f"robosuite's Panda URDF is missing: {path}")
    return path


def panda_velocity_limits() -> np.ndarray:
    """Joint speed limits (7,) [rad/s] of ``panda_arm.urdf``."""
    return np.asarray(pin.buildModelFromUrdf(str(panda_urdf_path())).velocityLimit, float)


def geom_vertices(model: mujoco.MjModel, gid: int) -> tuple[np.ndarray, float]:
    """Vertices (V, 3) of a geom in its own frame [m] and their surface error [m].

    Raises:
        RobotModelError: For geom types without a convex vertex set (plane, hfield, SDF).
    """
    kind, size = model.geom_type[gid], model.geom_size[gid]
    t = mujoco.mjtGeom
    if kind == t.mjGEOM_MESH:
        mid = model.geom_dataid[gid]
        adr, num = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        return np.asarray(model.mesh_vert[adr:adr + num], dtype=np.float64), 0.0
    if kind == t.mjGEOM_BOX:
        return meshes.box_vertices(size.copy())
    if kind == t.mjGEOM_SPHERE:
        return meshes.rounded_vertices(float(size[0]), 0.0)
    if kind == t.mjGEOM_CAPSULE:
        return meshes.rounded_vertices(float(size[0]), float(size[1]))
    if kind == t.mjGEOM_CYLINDER:
        return meshes.cylinder_vertices(float(size[0]), float(size[1]))
    raise RobotModelError(
        f"robot geom {model.geom(gid).name!r} has type {int(kind)}; valid robot geom "
        "types: mesh, box, sphere, capsule, cylinder"
    )


def _pose(xpos: np.ndarray, xmat: np.ndarray) -> pin.SE3:
    return pin.SE3(np.asarray(xmat, dtype=np.float64).reshape(3, 3), np.asarray(xpos, float))


def _swept_link1(pin_model: pin.Model, pieces: list[ConvexPiece]) -> list[ConvexPiece]:
    """Replace link 1's pieces by their hull over joint 1's range, attached to link 0."""
    data = pin_model.createData()
    lo, hi = pin_model.lowerPositionLimit[0], pin_model.upperPositionLimit[0]
    angles = np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / SWEEP_STEP)) + 1))
    fid0, fid1 = pin_model.getFrameId("panda_link0"), pin_model.getFrameId("panda_link1")
    poses = []
    for theta in angles:
        q = pin.neutral(pin_model)
        q[0] = theta
        pin.framesForwardKinematics(pin_model, data, q)
        poses.append(data.oMf[fid0].inverse() * data.oMf[fid1])
    out = []
    for p in pieces:
        if p.body != "panda_link1":
            out.append(p)
            continue
        verts = np.concatenate(
            [meshes.transform(p.vertices, m.rotation, m.translation) for m in poses]
        )
        out.append(ConvexPiece(f"{p.name}_swept", "panda_link0", verts, p.surface_error))
    return out


def hand_pieces(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    gripper_geoms: np.ndarray,
    link7_body: int,
    link7_m_link8: pin.SE3,
) -> list[ConvexPiece]:
    """Collision pieces of the gripper in ``panda_link8``, fingers swept over their range.

    Args:
        model, data: The robosuite simulation (``data`` is not modified).
        gripper_geoms: (G,) collision geom ids of the gripper.
        link7_body: Body id of the simulated link 7.
        link7_m_link8: Pose of ``panda_link8`` in link 7 (from the URDF).
    """
    probe = mujoco.MjData(model)
    probe.qpos[:] = data.qpos
    bodies = np.unique(model.geom_bodyid[gripper_geoms])
    # Joints between the hand and its geoms (the finger slides): every end combination.
    joints = sorted({j for b in bodies.tolist() for j in _joints_above(model, b, link7_body)})
    ends = [model.jnt_range[j] for j in joints] if joints else [np.zeros(1)]
    verts: dict[int, list[np.ndarray]] = {int(g): [] for g in gripper_geoms}
    errors: dict[int, float] = {}
    for combo in product(*ends):
        for j, value in zip(joints, combo, strict=False):
            probe.qpos[model.jnt_qposadr[j]] = value
        mujoco.mj_kinematics(model, probe)
        world_m_link8 = _pose(probe.xpos[link7_body], probe.xmat[link7_body]) * link7_m_link8
        inv = world_m_link8.inverse()
        for g in verts:
            v, err = geom_vertices(model, g)
            world = meshes.transform(v, probe.geom_xmat[g].reshape(3, 3), probe.geom_xpos[g])
            verts[g].append(meshes.transform(world, inv.rotation, inv.translation))
            errors[g] = err
    return [
        ConvexPiece(model.geom(g).name, "panda_link8", np.concatenate(v), errors[g])
        for g, v in verts.items()
    ]


def _joints_above(model: mujoco.MjModel, body: int, stop: int) -> list[int]:
    """Joints of the bodies from ``body`` up to (excluding) ``stop``."""
    out = []
    while body not in (stop, 0):
        adr, num = model.body_jntadr[body], model.body_jntnum[body]
        out.extend(range(adr, adr + num))
        body = model.body_parentid[body]
    return out


def panda_robot(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    *,
    robot_prefix: str = "robot0_",
    gripper_geoms: np.ndarray | None = None,
    ee_site: str | None = "gripper0_right_grip_site",
    q_home: np.ndarray | None = None,
) -> RobotModel:
    """The robosuite Panda (arm from ``panda_arm.urdf``, hand from the simulation).

    Args:
        model, data: A robosuite simulation containing the Panda (MuJoCo objects).
        robot_prefix: Naming prefix of the robot's bodies (``robot0_`` for the first robot).
        gripper_geoms: (G,) collision geoms of the gripper; None for the bare arm.
        ee_site: Site whose position is the end effector (None: the flange, ``panda_link8``).
        q_home: (7,) neutral configuration [rad]; default robosuite's ``init_qpos``.

    Returns:
        A :class:`RobotModel` whose base frame is the simulated ``{robot_prefix}link0``.

    Raises:
        RobotModelError: If the simulation lacks the Panda's bodies or sites.
    """
    urdf = panda_urdf_path()
    pin_model, pieces = loaders.load_urdf(urdf, [str(urdf.parents[2])])
    pieces = _swept_link1(pin_model, pieces)
    fid8 = pin_model.getFrameId("panda_link8")
    link7_m_link8 = pin_model.frames[fid8].placement  # relative to joint 7 = link 7 frame
    try:
        link7 = model.body(f"{robot_prefix}link7").id
    except KeyError as exc:
        raise RobotModelError(f"the simulation has no body {robot_prefix}link7") from exc
    ee_offset = np.zeros(3)
    if gripper_geoms is not None and len(gripper_geoms):
        pieces += hand_pieces(model, data, np.asarray(gripper_geoms), link7, link7_m_link8)
    if ee_site is not None:
        try:
            sid = model.site(ee_site).id
        except KeyError as exc:
            raise RobotModelError(f"the simulation has no site {ee_site!r}") from exc
        probe = mujoco.MjData(model)
        probe.qpos[:] = data.qpos
        mujoco.mj_kinematics(model, probe)
        link8 = _pose(probe.xpos[link7], probe.xmat[link7]) * link7_m_link8
        ee_offset = link8.actInv(probe.site_xpos[sid].copy())
    return RobotModel(
        pin_model, pieces, ee_frame="panda_link8", ee_offset=ee_offset, q_home=q_home,
        name="robosuite-panda",
    )
