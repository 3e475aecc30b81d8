"""Compiled forward kinematics of points fixed on the links of a pinocchio model.

pinocchio builds the model (parsing, fixed-joint reduction, frames); its Python bindings
cost ~3 µs per SE3 read, too slow to read 7 joint placements per filter step, so the
chain's constants are copied out once into :class:`Chain` and one numba kernel computes
joint placements, then every point's world position and its 3×n Jacobian
``J_i[:, k] = a_k × (p_i − o_k)`` (revolute) or ``a_k`` (prismatic) for the joints ``k``
that support its link. Tests check it against pinocchio and MuJoCo.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
import pinocchio as pin

from psf_gym.errors import RobotModelError

_REVOLUTE = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}
_PRISMATIC = {"JointModelPX": 0, "JointModelPY": 1, "JointModelPZ": 2}


class Chain(NamedTuple):
    """Constants of a kinematic tree of 1-DOF joints (index 0 = the world).

    Attributes:
        parent: (J+1,) parent joint index.
        rot0: (J+1, 3, 3) joint frame rotation in its parent's frame at q = 0.
        pos0: (J+1, 3) joint frame origin in its parent's frame at q = 0 [m].
        axis: (J+1, 3) motion axis in the joint frame.
        prismatic: (J+1,) True for prismatic joints, False for revolute.
        idx_q: (J+1,) index of the joint's coordinate in q (-1 for the world).
        support: (J+1, J+1) ``support[j, k]``: joint k moves the frames of joint j.
    """

    parent: np.ndarray
    rot0: np.ndarray
    pos0: np.ndarray
    axis: np.ndarray
    prismatic: np.ndarray
    idx_q: np.ndarray
    support: np.ndarray


def chain_from_pinocchio(model: pin.Model) -> Chain:
    """Copy the 1-DOF joint tree of ``model`` into a :class:`Chain`.

    Raises:
        RobotModelError: If a joint is not a 1-DOF revolute or prismatic joint.
    """
    nj = model.njoints
    parent = np.asarray(model.parents, dtype=np.int64)
    placement = np.zeros((nj, 4, 4))
    axis = np.zeros((nj, 3))
    prismatic = np.zeros(nj, dtype=np.bool_)
    idx_q = np.full(nj, -1, dtype=np.int64)
    placement[0] = np.eye(4)
    for j in range(1, nj):
        jm = model.joints[j]
        kind = jm.shortname()
        if kind in _REVOLUTE:
            axis[j, _REVOLUTE[kind]] = 1.0
        elif kind in _PRISMATIC:
            axis[j, _PRISMATIC[kind]] = 1.0
            prismatic[j] = True
        elif kind in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
            axis[j] = np.asarray(jm.extract().axis, dtype=np.float64)
            prismatic[j] = kind == "JointModelPrismaticUnaligned"
        else:
            raise RobotModelError(
                f"joint {model.names[j]!r} is a {kind}; only 1-DOF revolute and prismatic "
                "joints are supported (lock the others with fixed_joints)"
            )
        if jm.nq != 1 or jm.nv != 1 or jm.idx_q != jm.idx_v:
            raise RobotModelError(f"joint {model.names[j]!r} must have nq = nv = 1")
        placement[j] = model.jointPlacements[j].homogeneous
        idx_q[j] = jm.idx_q
    support = np.zeros((nj, nj), dtype=np.bool_)
    for j in range(1, nj):
        k = j
        while k > 0:
            support[j, k] = True
            k = parent[k]
    rot0 = np.ascontiguousarray(placement[:, :3, :3])
    pos0 = np.ascontiguousarray(placement[:, :3, 3])
    return Chain(parent, rot0, pos0, axis, prismatic, idx_q, support)


@nb.njit(cache=True, fastmath=False)
def _compose(ra, ta, rb, tb, r_out, t_out):
    """(r_out, t_out) = (ra, ta) * (rb, tb) for 3x3 rotations; written out because numba's
    ``@`` calls BLAS, whose per-call overhead dominates at this size."""
    for a in range(3):
        for b in range(3):
            r_out[a, b] = ra[a, 0] * rb[0, b] + ra[a, 1] * rb[1, b] + ra[a, 2] * rb[2, b]
        t_out[a] = ra[a, 0] * tb[0] + ra[a, 1] * tb[1] + ra[a, 2] * tb[2] + ta[a]


@nb.njit(cache=True, fastmath=False)
def _joint_frames(q, parent, rot0, pos0, axis, prismatic, idx_q):
    nj = parent.shape[0]
    rot = np.empty((nj, 3, 3))
    pos = np.empty((nj, 3))
    fixed_r = np.empty((3, 3))
    fixed_t = np.empty(3)
    m = np.empty((3, 3))
    mt = np.zeros(3)
    rot[0] = np.eye(3)
    pos[0] = 0.0
    for j in range(1, nj):
        _compose(rot[parent[j]], pos[parent[j]], rot0[j], pos0[j], fixed_r, fixed_t)
        qj = q[idx_q[j]]
        x, y, z = axis[j, 0], axis[j, 1], axis[j, 2]
        if prismatic[j]:
            m[:] = 0.0
            m[0, 0] = m[1, 1] = m[2, 2] = 1.0
            mt[0], mt[1], mt[2] = x * qj, y * qj, z * qj
        else:
            c, s = np.cos(qj), np.sin(qj)
            v = 1.0 - c
            m[0, 0] = c + x * x * v
            m[0, 1] = x * y * v - z * s
            m[0, 2] = x * z * v + y * s
            m[1, 0] = y * x * v + z * s
            m[1, 1] = c + y * y * v
            m[1, 2] = y * z * v - x * s
            m[2, 0] = z * x * v - y * s
            m[2, 1] = z * y * v + x * s
            m[2, 2] = c + z * z * v
            mt[:] = 0.0
        _compose(fixed_r, fixed_t, m, mt, rot[j], pos[j])
    return rot, pos


@nb.njit(cache=True, fastmath=False)
def point_kinematics(
    q,
    parent,
    rot0,
    pos0,
    axis,
    prismatic,
    idx_q,
    support,
    frame_joint,
    frame_rot,
    frame_pos,
    point_frame,
    points,
    want_jacobian,
):
    """World positions (N,3) and Jacobians (N,3,nq) of points fixed in frames.

    Joint j sits at (``rot0[j]``, ``pos0[j]``) in its parent at q = 0; frame f at
    (``frame_rot[f]``, ``frame_pos[f]``) in joint ``frame_joint[f]``; point i has
    coordinates ``points[i]`` in frame ``point_frame[i]``. The Jacobian has shape
    (N,3,0) when ``want_jacobian`` is False. ``status`` is 0, or 1 when q is not finite,
    2 when a frame index is out of range, 3 when a point is not finite (outputs then
    empty); checking here is cheaper than separate NumPy passes.
    """
    n = points.shape[0]
    out = np.empty((n, 3))
    jac = np.empty((n, 3, q.shape[0] if want_jacobian else 0))
    status = _points_into(q, parent, rot0, pos0, axis, prismatic, idx_q, support, frame_joint,
                          frame_rot, frame_pos, point_frame, points, want_jacobian, out, jac)
    if status != 0:
        return np.empty((0, 3)), np.empty((0, 3, 0)), status
    return out, jac, 0


@nb.njit(cache=True, fastmath=False, inline="always")
def _points_into(q, parent, rot0, pos0, axis, prismatic, idx_q, support, frame_joint,
                 frame_rot, frame_pos, point_frame, points, want_jacobian, out, jac):
    """Shared body of :func:`point_kinematics` and :func:`point_kinematics_into`: checks the
    input, then writes positions into ``out`` (N, 3) and, if ``want_jacobian``, Jacobians into
    ``jac`` (N, 3, nq). Returns the status; on a nonzero one nothing is written."""
    n = points.shape[0]
    nq = q.shape[0]
    nf = frame_joint.shape[0]
    for k in range(nq):
        if not np.isfinite(q[k]):
            return 1
    for i in range(n):
        if point_frame[i] < 0 or point_frame[i] >= nf:
            return 2
        for a in range(3):
            if not np.isfinite(points[i, a]):
                return 3
    rot, pos = _joint_frames(q, parent, rot0, pos0, axis, prismatic, idx_q)
    frot = np.empty((nf, 3, 3))
    fpos = np.empty((nf, 3))
    for f in range(nf):
        j = frame_joint[f]
        _compose(rot[j], pos[j], frame_rot[f], frame_pos[f], frot[f], fpos[f])
    nj = parent.shape[0]
    waxis = np.empty((nj, 3))
    for j in range(1, nj):
        for a in range(3):
            waxis[j, a] = (
                rot[j, a, 0] * axis[j, 0] + rot[j, a, 1] * axis[j, 1] + rot[j, a, 2] * axis[j, 2]
            )
    if want_jacobian:
        jac[:] = 0.0
    for i in range(n):
        f = point_frame[i]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for a in range(3):
            out[i, a] = frot[f, a, 0] * px + frot[f, a, 1] * py + frot[f, a, 2] * pz + fpos[f, a]
        if not want_jacobian:
            continue
        jl = frame_joint[f]
        for k in range(1, nj):
            if not support[jl, k]:
                continue
            c = idx_q[k]
            ax, ay, az = waxis[k, 0], waxis[k, 1], waxis[k, 2]
            if prismatic[k]:
                jac[i, 0, c] = ax
                jac[i, 1, c] = ay
                jac[i, 2, c] = az
            else:
                dx = out[i, 0] - pos[k, 0]
                dy = out[i, 1] - pos[k, 1]
                dz = out[i, 2] - pos[k, 2]
                jac[i, 0, c] = ay * dz - az * dy
                jac[i, 1, c] = az * dx - ax * dz
                jac[i, 2, c] = ax * dy - ay * dx
    return 0


@nb.njit(cache=True, fastmath=False)
def point_kinematics_into(q, parent, rot0, pos0, axis, prismatic, idx_q, support, frame_joint,
                          frame_rot, frame_pos, point_frame, points, out, jac):
    """:func:`point_kinematics` with Jacobians, written into ``out`` (N, 3) and ``jac``
    (N, 3, nq) instead of fresh arrays (the fused filter step's buffers): the same
    arithmetic, so bitwise the same values. Returns the status of :func:`point_kinematics`
    (0 = ok); on a nonzero status the buffers are left as they were.
    """
    return _points_into(q, parent, rot0, pos0, axis, prismatic, idx_q, support, frame_joint,
                        frame_rot, frame_pos, point_frame, points, True, out, jac)
