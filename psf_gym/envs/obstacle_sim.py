"""Obstacles in the MuJoCo scene: the model's slots, the motions' poses, true shapes.

:mod:`.obstacles` describes and samples the obstacles; this module writes them into the slots
of :mod:`.scene` (:func:`write_static`, :func:`write_motion`), stacks their motions for
vectorized evaluation at the physics substeps (:class:`MotionTable`) and reads back the
:mod:`psf_gym.geometry` shapes of geoms at a pose (:func:`geom_shapes`), from which the PSF's
occupancy is rasterized.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numba as nb
import numpy as np

from psf_gym.envs import scene
from psf_gym.envs.obstacles import ObstacleSet
from psf_gym.errors import InvalidInputError, InvalidParameterError
from psf_gym.geometry import Box, Capsule, Sphere


def write_static(model: mujoco.MjModel, index: scene.SceneIndex, obstacles: ObstacleSet) -> None:
    """Write the static obstacles (and the arm mount) into the model's slots; hide the rest."""
    boxes = [o for o in obstacles.static if o.kind == "box"]
    spheres = [o for o in obstacles.static if o.kind == "sphere"]
    if len(boxes) > len(index.boxes) or len(spheres) > len(index.spheres):
        raise ValueError("more static obstacles than scene slots")
    for slots, items in ((index.boxes, boxes), (index.spheres, spheres)):
        for i, gid in enumerate(slots):
            if i < len(items):
                o = items[i]
                scene.set_geom(model, int(gid), o.kind, o.size, o.center, o.rotation)
            else:
                scene.hide_geom(model, int(gid))
    for i, gid in enumerate(index.moving):
        r = obstacles.moving[i].radius if i < len(obstacles.moving) else 0.01
        scene.set_geom(model, int(gid), "sphere", (r,), (0.0, 0.0, 0.0))
    if index.arm_base >= 0:
        mount = obstacles.arm.mount if obstacles.arm is not None else (0.0, 0.0, -20.0)
        model.body_pos[index.arm_base] = mount


def write_motion(data: mujoco.MjData, index: scene.SceneIndex, obstacles: ObstacleSet,
                 t: float) -> None:
    """Set the moving obstacles' poses (mocap, arm qpos/qvel) at time ``t`` [s]."""
    for i, mid in enumerate(index.moving_mocap):
        if i < len(obstacles.moving):
            data.mocap_pos[mid] = obstacles.moving[i].path.at(t)
        else:
            data.mocap_pos[mid] = (0.0, 0.0, -12.0 - i)
    if index.arm_qpos.size and obstacles.arm is not None:
        data.qpos[index.arm_qpos] = obstacles.arm.joints.at(t)
        data.qvel[index.arm_dof] = obstacles.arm.joints.rate(t)


def active_obstacle_geoms(index: scene.SceneIndex, obstacles: ObstacleSet) -> np.ndarray:
    """Geom ids of the table and every occupied slot."""
    n_box = sum(o.kind == "box" for o in obstacles.static)
    n_sph = len(obstacles.static) - n_box
    parts = [np.array([index.table]), index.boxes[:n_box], index.spheres[:n_sph],
             index.moving[: len(obstacles.moving)]]
    if obstacles.arm is not None:
        parts.append(index.arm_geoms)
    return np.concatenate(parts).astype(np.int64)


class MotionTable(NamedTuple):
    """All moving obstacles' paths stacked for vectorized evaluation.

    Columns: ``3 * n_moving`` mocap coordinates then the arm's 3 joint angles (if any); each
    column ``c`` is ``offset[c] + sum_k amp[k, c] * sin(omega[k, c] * t + phase[k, c])``.
    """

    offset: np.ndarray  # (D,)
    amp: np.ndarray  # (K, D)
    omega: np.ndarray  # (K, D)
    phase: np.ndarray  # (K, D)
    n_moving: int

    @classmethod
    def from_set(cls, obstacles: ObstacleSet) -> MotionTable:
        """Stack the paths of ``obstacles`` (moving spheres first, then the arm)."""
        paths = [s.path for s in obstacles.moving]
        if obstacles.arm is not None:
            paths.append(obstacles.arm.joints)
        if not paths:
            z = np.zeros((1, 0))
            return cls(np.zeros(0), z, z, z, 0)
        k_max = max(p.omegas.size for p in paths)
        cols = []
        for p in paths:
            k, d = p.amplitudes.shape
            amp, om, ph = (np.zeros((k_max, d)) for _ in range(3))
            amp[:k], om[:k], ph[:k] = p.amplitudes, p.omegas[:, None], p.phases
            cols.append((p.offset, amp, om, ph))
        return cls(*(np.concatenate(c, axis=-1) for c in zip(*cols, strict=True)),
                   len(obstacles.moving))

    def evaluate(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values and rates at ``times`` (S,) [s], each (S, D)."""
        return _evaluate(np.asarray(times, dtype=np.float64), self.offset, self.amp,
                         self.omega, self.phase)

    def apply(self, data: mujoco.MjData, index: scene.SceneIndex, pos: np.ndarray,
              rate: np.ndarray) -> None:
        """Write one row of :meth:`evaluate` into ``data`` (mocap poses, arm qpos/qvel)."""
        n = self.n_moving
        if n:  # the movers are the scene's only mocap bodies, ids 0..n-1
            data.mocap_pos[:n] = pos[: 3 * n].reshape(n, 3)
        k = pos.size - 3 * n
        if k:  # arm joints are consecutive in qpos and qvel
            a, b = index.arm_qpos[0], index.arm_dof[0]
            data.qpos[a:a + k] = pos[3 * n:]
            data.qvel[b:b + k] = rate[3 * n:]


@nb.njit(cache=True, fastmath=False)
def _evaluate(times, offset, amp, omega, phase):
    n_k, n_d = amp.shape
    pos = np.empty((times.shape[0], n_d))
    rate = np.empty((times.shape[0], n_d))
    for s in range(times.shape[0]):
        for c in range(n_d):
            p, r = offset[c], 0.0
            for k in range(n_k):
                arg = omega[k, c] * times[s] + phase[k, c]
                p += amp[k, c] * np.sin(arg)
                r += amp[k, c] * omega[k, c] * np.cos(arg)
            pos[s, c], rate[s, c] = p, r
    return pos, rate


def geom_shapes(model: mujoco.MjModel, data: mujoco.MjData, geoms) -> list:
    """:mod:`psf_gym.geometry` shapes of box, sphere, capsule and mesh geoms at ``data``'s pose.

    A mesh geom becomes a :class:`~psf_gym.geometry.ConvexMesh` containing its vertices' hull
    (what MuJoCo collides) within 5 mm, with ~10x fewer faces
    (:func:`.hull_distance.enclosing_polytope`), posed in the world frame.
    """
    from psf_gym import geometry as g
    from psf_gym.envs.hull_distance import mesh_shape

    shapes = []
    # (Each access to a MuJoCo array property, and each comparison with an mjtGeom member,
    # goes through the bindings: read them once; this runs every control step.)
    xpos, xmat, sizes, kinds = data.geom_xpos, data.geom_xmat, model.geom_size, model.geom_type
    for gid in np.asarray(geoms).tolist():
        c, rot = xpos[gid].copy(), xmat[gid].reshape(3, 3).copy()
        size, kind = sizes[gid], int(kinds[gid])
        if kind == _BOX:
            shapes.append(g.Box(c, size.copy(), rot))
        elif kind == _SPHERE:
            shapes.append(g.Sphere(c, float(size[0])))
        elif kind == _CAPSULE:
            axis = rot[:, 2] * size[1]
            shapes.append(g.Capsule(c - axis, c + axis, float(size[0])))
        elif kind == _MESH:
            shapes.append(mesh_shape(model, data, gid))
        else:
            raise TypeError(f"geom {gid} has a type without an analytic shape: "
                            f"{mujoco.mjtGeom(kind)}")
    return shapes


class GeomShapes:
    """:func:`geom_shapes` of a fixed list of geoms, reusing the shapes of the geoms whose pose
    and size did not change since the last call.

    A control step of the moving scene turns ~10 geoms into shapes and most of them (the
    table, static clutter) keep their pose. The others are built from poses checked for
    finiteness in one pass, without each shape's own validation (MuJoCo's rotations are
    orthonormal; sizes are checked here); the shapes have the values :func:`geom_shapes`
    gives. A reused shape is the same object as at the last call, so its packed parameters,
    which :class:`psf_gym.shape_cache.ShapeCache` keys on, are not recomputed either.

    Args:
        model: The MuJoCo model (its sizes are read at every call: scene generation
            rewrites them).
        geoms: Geom ids (K,): boxes, spheres, capsules and meshes.

    Raises:
        TypeError: If a geom has another type.
    """

    def __init__(self, model: mujoco.MjModel, geoms) -> None:
        self.geoms = np.array(geoms, dtype=np.intp).reshape(-1)
        self._model = model
        self._kinds = model.geom_type[self.geoms].astype(int).tolist()
        for gid, kind in zip(self.geoms.tolist(), self._kinds, strict=True):
            if kind not in _USED:
                raise TypeError(f"geom {gid} has a type without an analytic shape: "
                                f"{mujoco.mjtGeom(kind)}")
        n = self.geoms.size
        self._used = np.arange(3) < np.array([_USED[k] for k in self._kinds]).reshape(n, 1)
        self._pos, self._mat = np.full((n, 3), np.nan), np.full((n, 9), np.nan)
        self._size = np.full((n, 3), np.nan)
        self._shapes: list = [None] * n

    def __call__(self, data: mujoco.MjData) -> list:
        """The geoms' shapes at ``data``'s pose (a new list).

        Raises:
            InvalidInputError: If a geom's pose is not finite (a diverged simulation).
            InvalidParameterError: If a box, sphere or capsule has a size <= 0.
        """
        ids = self.geoms
        pos, mat, size = data.geom_xpos[ids], data.geom_xmat[ids], self._model.geom_size[ids]
        if not (np.isfinite(pos).all() and np.isfinite(mat).all()):
            bad = ~(np.isfinite(pos).all(axis=1) & np.isfinite(mat).all(axis=1))
            raise InvalidInputError(
                f"geoms {ids[bad].tolist()} have non-finite poses (NaN or inf); every "
                "obstacle geom needs a finite position and rotation")
        # (The NaN rows of the first call compare unequal: every shape is built then.)
        changed = (size != self._size).any(axis=1)
        if changed.any():
            bad = ~np.where(self._used, (size > 0.0) & np.isfinite(size), True).all(axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise InvalidParameterError(
                    f"geom {int(ids[i])} ({mujoco.mjtGeom(self._kinds[i]).name}) needs finite "
                    f"sizes > 0 [m], got {size[i][self._used[i]].tolist()}")
        moved = changed | ~((pos == self._pos).all(axis=1) & (mat == self._mat).all(axis=1))
        for i in np.flatnonzero(moved).tolist():
            self._shapes[i] = self._build(i, pos[i].copy(), mat[i].reshape(3, 3).copy(),
                                          size[i].copy(), data)
        self._pos, self._mat, self._size = pos, mat, size
        return list(self._shapes)

    def _build(self, i: int, c: np.ndarray, rot: np.ndarray, size: np.ndarray,
               data: mujoco.MjData):
        kind = self._kinds[i]
        if kind == _BOX:
            return Box._validated(center=c, half_extents=size, rotation=rot)
        if kind == _SPHERE:
            return Sphere._validated(center=c, radius=float(size[0]))
        if kind == _CAPSULE:
            axis = rot[:, 2] * size[1]
            return Capsule._validated(p0=c - axis, p1=c + axis, radius=float(size[0]))
        from psf_gym.envs.hull_distance import mesh_shape

        return mesh_shape(self._model, data, int(self.geoms[i]))


_BOX, _SPHERE, _CAPSULE, _MESH = (int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_SPHERE),
                                  int(mujoco.mjtGeom.mjGEOM_CAPSULE),
                                  int(mujoco.mjtGeom.mjGEOM_MESH))
_USED = {_BOX: 3, _SPHERE: 1, _CAPSULE: 2, _MESH: 0}  # size entries each type reads


MEASURE_DT = 1e-3
"""Time step [s] of :func:`measured_velocities`' finite difference."""


def measured_velocities(model: mujoco.MjModel, data: mujoco.MjData, probe: mujoco.MjData,
                        index: scene.SceneIndex, motion: MotionTable,
                        geoms: np.ndarray) -> np.ndarray:
    """Velocities (K, 3) [m/s] of the centres of ``geoms`` (K,), as a sensor would measure them.

    A forward difference of the obstacles' poses over :data:`MEASURE_DT`, posed in ``probe``
    (``data`` is left untouched): the measured obstacle velocity, not knowledge of the
    future path beyond that instant.
    """
    pos, rate = motion.evaluate(np.array([data.time + MEASURE_DT]))
    motion.apply(probe, index, pos[0], rate[0])
    mujoco.mj_kinematics(model, probe)
    return (probe.geom_xpos[geoms] - data.geom_xpos[geoms]) / MEASURE_DT
