"""Build pinocchio models plus convex collision pieces from URDF or MJCF files.

Both loaders return the pinocchio model with the requested joints locked (its frames keep
their names, so collision pieces are attached by body/link name) and the collision pieces
in their body frames.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pinocchio as pin

from psf_gym.errors import RobotModelError
from psf_gym.robot import mesh as meshes
from psf_gym.robot.mesh import ConvexPiece
from psf_gym.robot.mjcf import read_collision_geometry


def lock_joints(model: pin.Model, fixed_joints: Mapping[str, float] | None) -> pin.Model:
    """Return ``model`` with the named joints locked at the given positions [rad or m].

    Raises:
        RobotModelError: On an unknown joint name or a non-finite/out-of-range value.
    """
    if not fixed_joints:
        return model
    names = list(model.names)
    q_ref = pin.neutral(model)
    ids = []
    for name, value in fixed_joints.items():
        if name not in names:
            raise RobotModelError(
                f"fixed joint {name!r} is not in the model; joints: {', '.join(names[1:])}"
            )
        jid = names.index(name)
        jm = model.joints[jid]
        lo = model.lowerPositionLimit[jm.idx_q]
        hi = model.upperPositionLimit[jm.idx_q]
        if jm.nq != 1 or not np.isfinite(value) or not lo - 1e-12 <= value <= hi + 1e-12:
            raise RobotModelError(
                f"fixed joint {name!r} value {value!r} must be finite and in [{lo}, {hi}]"
            )
        q_ref[jm.idx_q] = value
        ids.append(jid)
    return pin.buildReducedModel(model, ids, q_ref)


def _coal_vertices(geometry) -> tuple[np.ndarray, float]:
    kind = type(geometry).__name__
    if kind == "Box":
        return meshes.box_vertices(np.asarray(geometry.halfSide))
    if kind == "Sphere":
        return meshes.rounded_vertices(float(geometry.radius), 0.0)
    if kind == "Capsule":
        return meshes.rounded_vertices(float(geometry.radius), float(geometry.halfLength))
    if kind == "Cylinder":
        return meshes.cylinder_vertices(float(geometry.radius), float(geometry.halfLength))
    if hasattr(geometry, "vertices"):
        return np.asarray(geometry.vertices(), dtype=np.float64).reshape(-1, 3), 0.0
    raise RobotModelError(
        f"collision geometry of type {kind} is not supported; "
        "valid: meshes, Box, Sphere, Capsule, Cylinder"
    )


def load_urdf(
    path: str | Path,
    package_dirs: list[str] | None = None,
    fixed_joints: Mapping[str, float] | None = None,
) -> tuple[pin.Model, list[ConvexPiece]]:
    """pinocchio model and collision pieces (in link frames) of a URDF file.

    Args:
        path: URDF file.
        package_dirs: Folders to resolve ``package://`` and relative mesh paths; the URDF's
            folder is always searched.
        fixed_joints: Joint name -> locked position.

    Raises:
        RobotModelError: If the file cannot be parsed or a mesh cannot be loaded.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotModelError(f"URDF file not found: {path}")
    dirs = [str(path.parent), *(package_dirs or [])]
    try:
        model = pin.buildModelFromUrdf(str(path))
        geom = pin.buildGeomFromUrdf(
            model, str(path), pin.GeometryType.COLLISION, package_dirs=dirs
        )
        declared = sum(1 for _ in ET.parse(path).getroot().iter("collision"))
    except (RuntimeError, ValueError, ET.ParseError) as exc:
        raise RobotModelError(f"cannot load URDF {path}: {exc}") from exc
    if geom.ngeoms != declared:
        # urdfdom drops collision elements it cannot parse (e.g. <capsule>) with a warning.
        raise RobotModelError(
            f"{path}: {declared - geom.ngeoms} of {declared} collision elements could not be "
            "parsed (valid: box, cylinder, sphere, mesh)"
        )
    pieces = []
    for g in geom.geometryObjects:
        frame = model.frames[g.parentFrame]
        verts, err = _coal_vertices(g.geometry)
        # GeometryObject.placement is relative to the parent joint; express it in the link.
        body_m_geom = frame.placement.inverse() * g.placement
        verts = meshes.transform(verts, body_m_geom.rotation, body_m_geom.translation)
        pieces.append(ConvexPiece(g.name, frame.name, verts, err))
    return lock_joints(model, fixed_joints), pieces


def load_mjcf(
    path: str | Path, fixed_joints: Mapping[str, float] | None = None
) -> tuple[pin.Model, list[ConvexPiece]]:
    """pinocchio model and collision pieces (in body frames) of an MJCF file.

    The kinematics come from ``pin.buildModelFromMJCF`` (body frames equal MuJoCo's
    bodies), the collision geometry from :func:`read_collision_geometry`.

    Raises:
        RobotModelError: If the file cannot be parsed.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotModelError(f"MJCF file not found: {path}")
    try:
        model = pin.buildModelFromMJCF(str(path))
    except (RuntimeError, ValueError) as exc:
        raise RobotModelError(f"cannot load MJCF {path}: {exc}") from exc
    return lock_joints(model, fixed_joints), read_collision_geometry(path)
