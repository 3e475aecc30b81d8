"""Group collision pieces into rigid *links*, one per joint that moves them.

A hand and fingers locked to the last joint join the last link; each link's frame is the
first body frame (in pinocchio's depth-first order) of that joint that carries geometry,
e.g. ``fr3_link7`` for the FR3's link 7 + hand + fingers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from psf_gym.errors import RobotModelError
from psf_gym.robot.mesh import ConvexPiece, transform
from psf_gym.robot.sampling import hull_triangles


class LinkGeometry(NamedTuple):
    """Collision geometry of the links of a model.

    Attributes:
        names: (L,) link frame names, ordered by joint index (the base first).
        joint: (L,) int, pinocchio joint moving each link (0: fixed to the world).
        placement: (L, 4, 4) link frame in its joint frame.
        triangles: Per link, (F, 3, 3) hull triangles of its pieces in the link frame [m].
        vertices: Per link, (V, 3) all piece vertices in the link frame [m].
        geoms: Link name -> piece (geom) names.
        bodies: Link name -> source bodies merged into the link.
        surface_error: Largest tessellation error [m] of the pieces.
    """

    names: tuple[str, ...]
    joint: np.ndarray
    placement: np.ndarray
    triangles: list[np.ndarray]
    vertices: list[np.ndarray]
    geoms: dict[str, list[str]]
    bodies: dict[str, list[str]]
    surface_error: float


def group_links(model: pin.Model, pieces: Sequence[ConvexPiece]) -> LinkGeometry:
    """Attach every piece to its body frame in ``model`` and group them by joint.

    Raises:
        RobotModelError: If a piece's body is not a frame of ``model`` or there is none.
    """
    frames = model.frames
    by_joint: dict[int, list[tuple[ConvexPiece, pin.Frame]]] = {}
    for piece in pieces:
        # MJCF's worldbody is pinocchio's "universe" frame.
        body = "universe" if piece.body == "world" else piece.body
        if not model.existFrame(body):
            raise RobotModelError(
                f"collision geometry {piece.name!r} is attached to {piece.body!r}, "
                "which is not a frame of the model"
            )
        frame = frames[model.getFrameId(body)]
        by_joint.setdefault(frame.parentJoint, []).append((piece, frame))
    if not by_joint:
        raise RobotModelError("the robot description has no collision geometry")
    names, joints, placement, tris_out, verts_out = [], [], [], [], []
    geoms: dict[str, list[str]] = {}
    bodies: dict[str, list[str]] = {}
    error = 0.0
    for joint in sorted(by_joint):
        group = by_joint[joint]
        order = [f.name for f in frames if f.parentJoint == joint]
        owner = min(group, key=lambda pf: order.index(pf[1].name))[1]
        tris, verts = [], []
        for piece, frame in group:
            m = owner.placement.inverse() * frame.placement
            v = transform(piece.vertices, m.rotation, m.translation)
            tris.append(hull_triangles(v, piece.name))
            verts.append(v)
            error = max(error, piece.surface_error)
        names.append(owner.name)
        joints.append(joint)
        placement.append(owner.placement.homogeneous)
        tris_out.append(np.concatenate(tris))
        verts_out.append(np.concatenate(verts))
        geoms[owner.name] = [p.name for p, _ in group]
        bodies[owner.name] = list(dict.fromkeys(p.body for p, _ in group))
    return LinkGeometry(
        tuple(names),
        np.asarray(joints, dtype=np.int64),
        np.asarray(placement),
        tris_out,
        verts_out,
        geoms,
        bodies,
        error,
    )
