"""robosuite's UR5e as a moving obstacle arm for psf-gym scenes (asset files only).

The FR3 environments run on the newest MuJoCo, which robosuite 1.5.2 cannot be imported
with; only robosuite's asset files are used here, located with
``importlib.util.find_spec("robosuite")`` (nothing of robosuite is imported). The UR5e's
``robot.xml`` is loaded as an ``MjSpec`` with its visual geoms, actuators, cameras and sites
stripped, so it can be attached to a scene as an obstacle (collision meshes only).

For the guaranteed obstacle speed bound of ``FR3ReachDynamic`` the module also gives the
arm's reach: :attr:`UR5eGeometry.reach` ``[j]`` bounds the distance of every collision point
distal to joint ``j`` from that joint's axis, in every configuration, so every point of the
arm moves at most at ``reach @ |q_dot|`` [m/s] (:func:`ur5e_speed_bound`).
:func:`arm_geometry` computes the same facts for the UR5e attached to a scene (the
``"ur5e"`` obstacle arm of ``FR3ReachDynamic``, :mod:`psf_gym.envs.ur5e_motion`).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from psf_gym.errors import InvalidInputError
from psf_gym.integrations.robosuite._compat import robosuite_root

UR5E_XML = "models/assets/robots/ur5e/robot.xml"


class UR5eGeometry(NamedTuple):
    """Kinematic facts of the obstacle UR5e.

    Attributes:
        joint_names: The 6 hinge joints, base to wrist.
        q_min, q_max: (6,) joint ranges [rad].
        reach: (6,) bound [m] on the distance of any collision point distal to joint j from
            its axis, over all configurations.
        extent: Bound [m] on the distance of any collision point from the base origin.
    """

    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    reach: np.ndarray
    extent: float


def ur5e_xml_path(root: str | Path | None = None) -> Path:
    """robosuite's ``ur5e/robot.xml``.

    Args:
        root: robosuite's package folder; default: found with ``find_spec`` (no import).

    Raises:
        RobosuiteUnavailableError: If robosuite is not installed (and no root is given).
        InvalidInputError: If the file is missing under ``root``.
    """
    path = (robosuite_root() if root is None else Path(root)) / UR5E_XML
    if not path.is_file():
        raise InvalidInputError(f"the UR5e description is missing: {path}")
    return path


def ur5e_spec(root: str | Path | None = None) -> mujoco.MjSpec:
    """The UR5e as an ``MjSpec``: bodies, joints and collision meshes only.

    Its root body is ``"base"``; attach it with ``frame.attach_body(spec.body("base"),
    prefix, "")``. Geom groups and contact bits are left to the caller.
    """
    spec = mujoco.MjSpec.from_file(str(ur5e_xml_path(root)))
    for geom in list(spec.geoms):
        if geom.contype == 0 and geom.conaffinity == 0:
            spec.delete(geom)
    for element in [*spec.actuators, *spec.cameras, *spec.sites]:
        spec.delete(element)
    used = {g.meshname for g in spec.geoms}
    for mesh in list(spec.meshes):
        if mesh.name not in used:
            spec.delete(mesh)
    for element in [*spec.materials, *spec.textures]:
        spec.delete(element)
    return spec


def ur5e_geometry(root: str | Path | None = None) -> UR5eGeometry:
    """Joint ranges and the reach bound of the UR5e (compiled once from its spec)."""
    model = ur5e_spec(root).compile()
    return arm_geometry(model, model.body("base").id)


def arm_geometry(model: mujoco.MjModel, base: int) -> UR5eGeometry:
    """:class:`UR5eGeometry` of the kinematic subtree rooted at body ``base`` of ``model``.

    Works on the UR5e alone and on a scene it is attached to (then ``joint_names`` carry the
    attachment prefix); ``extent`` is measured from ``base``'s origin, so the pose of the
    mount does not enter.

    Raises:
        InvalidInputError: If ``base`` is not a body id or its subtree has no hinge joint.
    """
    nb = model.nbody
    if not 0 < base < nb:
        raise InvalidInputError(f"base must be a body id in 1..{nb - 1}, got {base}")
    inside = np.zeros(nb, dtype=bool)
    inside[base] = True
    for b in range(base + 1, nb):  # MuJoCo numbers parents before children
        inside[b] = inside[model.body_parentid[b]]
    joints = [j for j in range(model.njnt) if inside[model.jnt_bodyid[j]]]
    if not joints:
        raise InvalidInputError(f"body {model.body(base).name!r} carries no joint")
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    rho = np.zeros(nb)  # farthest collision vertex of each body from its origin
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        if not inside[b]:
            continue
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mid = model.geom_dataid[g]
            adr, num = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            world = model.mesh_vert[adr:adr + num] @ data.geom_xmat[g].reshape(3, 3).T
            far = float(np.linalg.norm(world + data.geom_xpos[g] - data.xpos[b], axis=1).max())
        else:  # a primitive: its bounding sphere
            far = float(np.linalg.norm(data.geom_xpos[g] - data.xpos[b]) + model.geom_rbound[g])
        rho[b] = max(rho[b], far)
    offset = np.linalg.norm(model.body_pos, axis=1)  # |origin of body in its parent| [m]
    reach = np.zeros(len(joints))
    for i, j in enumerate(joints):
        body = model.jnt_bodyid[j]
        # Walk every descendant chain: distance to the joint's axis point <= the sum of the
        # body offsets along the chain + the body's own radius (triangle inequality).
        lever = np.full(nb, -np.inf)
        lever[body] = float(np.linalg.norm(model.jnt_pos[j]))
        for b in range(body + 1, nb):
            parent = model.body_parentid[b]
            if lever[parent] > -np.inf:
                lever[b] = lever[parent] + offset[b]
        distal = lever > -np.inf
        reach[i] = float(np.max(lever[distal] + rho[distal]))
    extent_lever = np.zeros(nb)
    for b in range(base + 1, nb):
        if inside[b]:
            extent_lever[b] = extent_lever[model.body_parentid[b]] + offset[b]
    names = tuple(model.joint(j).name for j in joints)
    rng = model.jnt_range[joints]
    return UR5eGeometry(names, rng[:, 0].copy(), rng[:, 1].copy(), reach,
                        float(np.max((extent_lever + rho)[inside])))


def ur5e_speed_bound(geometry: UR5eGeometry, joint_rates) -> float:
    """Bound [m/s] on the speed of every collision point for joint speeds ``joint_rates``.

    Args:
        geometry: From :func:`ur5e_geometry`.
        joint_rates: (6,) bounds on ``|q_dot|`` [rad/s] (or (K, 6) summed over K terms, as
            the amplitude-times-frequency terms of a smooth path).

    Raises:
        InvalidInputError: On a wrong shape or non-finite rates.
    """
    rates = np.abs(np.asarray(joint_rates, dtype=np.float64))
    if rates.shape[-1:] != geometry.reach.shape or not np.all(np.isfinite(rates)):
        raise InvalidInputError(f"joint_rates must be finite with last axis 6, got {rates.shape}")
    return float(geometry.reach @ rates.reshape(-1, 6).sum(axis=0))
