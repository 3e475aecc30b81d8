"""robosuite scene geoms as :mod:`psf_gym.geometry` shapes in the robot's base frame.

Each shape contains its geom grown by ``inflate`` [m] (the tracking allowance of the
adapter): spheres, capsules and cylinders exactly, boxes by their half extents (a superset
of the rounded Minkowski sum), meshes as the hull of their vertices shifted to the corners
of a cube of half size ``inflate`` (which contains the ball). MuJoCo collides meshes as
their convex hull, so a :class:`~psf_gym.geometry.ConvexMesh` of the vertices is exact.
A plane (robosuite's floor) becomes a slab of thickness :data:`PLANE_DEPTH` behind it;
an ellipsoid its bounding box.
"""

from __future__ import annotations

import mujoco
import numpy as np

from psf_gym import geometry as g
from psf_gym.errors import InvalidParameterError

#: Thickness [m] of the slab that stands for a plane (the robot is never behind the floor).
PLANE_DEPTH = 0.5
#: Half extent [m] used for an infinite plane (size 0 in MJCF).
PLANE_EXTENT = 10.0
_CUBE = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def _box(center, half, rot, inflate):
    return g.Box(center, np.asarray(half, float) + inflate, rot)


def geom_shape(
    model: mujoco.MjModel, data: mujoco.MjData, gid: int, base_rot: np.ndarray,
    base_pos: np.ndarray, inflate: float = 0.0,
) -> g.Shape:
    """One geom at ``data``'s pose as a shape in the base frame.

    Args:
        model, data: robosuite simulation (kinematics up to date).
        gid: Geom id.
        base_rot, base_pos: World pose of the robot base (3, 3), (3,) [m].
        inflate: Growth of the shape [m] (>= 0).

    Raises:
        InvalidParameterError: For a height field or SDF geom (no convex description).
    """
    t = mujoco.mjtGeom
    kind, size = model.geom_type[gid], model.geom_size[gid].astype(np.float64)
    rot = base_rot.T @ data.geom_xmat[gid].reshape(3, 3)
    c = base_rot.T @ (data.geom_xpos[gid] - base_pos)
    if kind == t.mjGEOM_BOX:
        return _box(c, size, rot, inflate)
    if kind == t.mjGEOM_SPHERE:
        return g.Sphere(c, size[0] + inflate)
    if kind == t.mjGEOM_CAPSULE:
        axis = rot[:, 2] * size[1]
        return g.Capsule(c - axis, c + axis, size[0] + inflate)
    if kind == t.mjGEOM_CYLINDER:
        return g.Cylinder(c, size[0] + inflate, size[1] + inflate, rot)
    if kind == t.mjGEOM_ELLIPSOID:
        return _box(c, size, rot, inflate)
    if kind == t.mjGEOM_PLANE:
        half = np.where(size[:2] > 0, size[:2], PLANE_EXTENT)
        centre = c - rot[:, 2] * (0.5 * PLANE_DEPTH)
        return _box(centre, [half[0], half[1], 0.5 * PLANE_DEPTH], rot, inflate)
    if kind == t.mjGEOM_MESH:
        mid = model.geom_dataid[gid]
        adr, num = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        verts = np.asarray(model.mesh_vert[adr:adr + num], dtype=np.float64) @ rot.T + c
        if inflate > 0:
            verts = (verts[:, None, :] + inflate * _CUBE[None]).reshape(-1, 3)
        return g.ConvexMesh(verts)
    raise InvalidParameterError(
        f"obstacle geom {model.geom(gid).name!r} has type {int(kind)} without a convex "
        "description; valid: box, sphere, capsule, cylinder, ellipsoid, plane, mesh"
    )


def scene_shapes(
    model: mujoco.MjModel, data: mujoco.MjData, geoms, base_rot: np.ndarray,
    base_pos: np.ndarray, inflate: float = 0.0,
) -> list[g.Shape]:
    """Shapes of several geoms (see :func:`geom_shape`), in the order of ``geoms``."""
    if not np.isfinite(inflate) or inflate < 0:
        raise InvalidParameterError(f"inflate must be a finite value >= 0 [m], got {inflate}")
    return [geom_shape(model, data, int(k), base_rot, base_pos, inflate)
            for k in np.asarray(geoms).tolist()]
