"""`RobotModel`: kinematics of surface points and surface sampling for a serial arm.

Built from a pinocchio model plus convex collision pieces, grouped into links by
:func:`psf_gym.robot.links.group_links`; the kinematics run in one compiled kernel
(:mod:`psf_gym.robot.kinematics`), the sampling in :mod:`psf_gym.robot.sampling`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from psf_gym.errors import InvalidParameterError, RobotModelError
from psf_gym.robot import loaders
from psf_gym.robot.kinematics import chain_from_pinocchio, point_kinematics
from psf_gym.robot.links import group_links
from psf_gym.robot.mesh import ConvexPiece
from psf_gym.robot.sampling import SurfaceSamples, sample_links

#: Largest dense cloud sample_surface builds (about 1 GB of temporaries).
MAX_DENSE_POINTS = 20_000_000


class RobotModel:
    """Kinematics of points fixed on the links of an n-DOF arm, and its surface samples.

    Args:
        model: pinocchio model whose joints are all 1-DOF revolute/prismatic.
        pieces: Collision pieces, each attached to a body frame of ``model`` by name.
        ee_frame: Frame of ``model`` whose origin (plus ``ee_offset``) is the end effector.
        ee_offset: (3,) end-effector point in ``ee_frame`` [m].
        q_min, q_max: (n,) joint limits [rad|m]; default: the model's.
        v_max: (n,) joint speed limits [rad/s|m/s]; default: the model's (must be finite).
        q_home: (n,) neutral configuration; default: mid-range.
        name: Robot name.

    Attributes:
        nq, joint_names, q_min, q_max, v_max, q_home: as in the arguments (joint names are
            those of the description, e.g. fr3.xml's).
        link_names: Links carrying geometry; index = ``SurfaceSamples.link``.
        movable_links: (L,) bool, False for links fixed to the world.
        mujoco_collision_geoms: Link name -> names of its collision geoms in the source
            description (MuJoCo geom names for an MJCF).
        link_bodies: Link name -> bodies (MJCF) or links (URDF) merged into it.
        ee_link, ee_point: End-effector link index and its point (3,) in that link [m].
        extent: Diagonal [m] of the bounding box of the geometry at ``q_home``.
        surface_error: Tessellation bound [m] of curved primitives (0 for meshes/boxes).

    Configurations outside the joint limits are accepted by the kinematics (a filter may
    evaluate them); only their shape and finiteness are checked.

    Raises:
        RobotModelError: On geometry attached to an unknown frame, missing or inconsistent
            limits, or an unknown end-effector frame.
    """

    def __init__(
        self,
        model: pin.Model,
        pieces: Sequence[ConvexPiece],
        *,
        ee_frame: str,
        ee_offset: ArrayLike = (0.0, 0.0, 0.0),
        q_min: ArrayLike | None = None,
        q_max: ArrayLike | None = None,
        v_max: ArrayLike | None = None,
        q_home: ArrayLike | None = None,
        name: str = "robot",
    ) -> None:
        self.name = name
        self.pin_model = model
        self._chain = chain_from_pinocchio(model)
        self.nq = int(model.nq)
        self.joint_names = tuple(model.names[1:])
        self.q_min = self._vector("q_min", model.lowerPositionLimit if q_min is None else q_min)
        self.q_max = self._vector("q_max", model.upperPositionLimit if q_max is None else q_max)
        self.v_max = self._vector("v_max", model.velocityLimit if v_max is None else v_max)
        if np.any(self.q_min >= self.q_max) or np.any(self.v_max <= 0):
            raise RobotModelError("need q_min < q_max and v_max > 0 for every joint")
        mid = 0.5 * (self.q_min + self.q_max)
        self.q_home = self._vector("q_home", mid if q_home is None else q_home)
        if np.any(self.q_home < self.q_min) or np.any(self.q_home > self.q_max):
            raise RobotModelError(f"q_home {self.q_home} is outside the joint limits")
        links = group_links(model, pieces)
        self.link_names = links.names
        self.mujoco_collision_geoms = links.geoms
        self.link_bodies = links.bodies
        self.surface_error = links.surface_error
        self.movable_links = links.joint != 0
        self._link_tris, self._link_verts = links.triangles, links.vertices
        self._joint = links.joint
        self._placement = links.placement
        self._frame_rot = np.ascontiguousarray(links.placement[:, :3, :3])
        self._frame_pos = np.ascontiguousarray(links.placement[:, :3, 3])
        self.ee_frame = ee_frame
        if not model.existFrame(ee_frame):
            raise RobotModelError(f"end-effector frame {ee_frame!r} is not in the model")
        ee = model.frames[model.getFrameId(ee_frame)]
        self.ee_link = self._link_of_joint(ee.parentJoint)
        link_m_ee = pin.SE3(self._placement[self.ee_link]).inverse() * ee.placement
        self.ee_point = link_m_ee.act(np.asarray(ee_offset, dtype=np.float64))
        self._ee_samples = (np.array([self.ee_link]), self.ee_point[None, :].copy())
        home = self.positions(self.q_home, self._all_vertices())
        self.extent = float(np.linalg.norm(home.max(axis=0) - home.min(axis=0)))
        self._cache: dict[tuple, SurfaceSamples] = {}

    def _vector(self, what: str, value) -> np.ndarray:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
        if out.shape != (self.nq,) or not np.all(np.isfinite(out)):
            raise RobotModelError(
                f"{what} must be {self.nq} finite numbers (one per joint of {self.name}), "
                f"got {out.tolist()}; pass it explicitly if the description lacks it"
            )
        return out

    def _link_of_joint(self, joint: int) -> int:
        if joint not in self._joint:
            raise RobotModelError(f"end-effector joint {joint} carries no collision link")
        return int(np.flatnonzero(self._joint == joint)[0])

    def _all_vertices(self) -> SurfaceSamples:
        link = np.concatenate([np.full(len(v), i) for i, v in enumerate(self._link_verts)])
        pts = np.concatenate(self._link_verts)
        return SurfaceSamples(link, pts, 0.0, self.movable_links[link], 0.0, 0.0)

    # ------------------------------------------------------------------ kinematics
    def _q(self, q: ArrayLike) -> np.ndarray:
        try:
            out = np.ascontiguousarray(q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RobotModelError(f"q must be a numeric array, got {type(q).__name__}") from exc
        if out.shape != (self.nq,):
            raise RobotModelError(
                f"q must have shape ({self.nq},) for {self.name} (joints "
                f"{', '.join(self.joint_names)}), got {out.shape}"
            )
        return out

    def _run(self, q, link, points, jac: bool):
        c = self._chain
        q = self._q(q)
        try:
            link = np.ascontiguousarray(link, dtype=np.int64)
            points = np.ascontiguousarray(points, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RobotModelError("samples.link/points must be numeric arrays") from exc
        if points.ndim != 2 or points.shape[1] != 3 or link.shape != (points.shape[0],):
            raise RobotModelError(
                f"samples need link (N,) and points (N, 3), got {link.shape}, {points.shape}"
            )
        pos, jacobian, status = point_kinematics(
            q,
            c.parent,
            c.rot0,
            c.pos0,
            c.axis,
            c.prismatic,
            c.idx_q,
            c.support,
            self._joint,
            self._frame_rot,
            self._frame_pos,
            link,
            points,
            jac,
        )
        if status == 1:
            raise RobotModelError(f"q contains NaN or inf: {q.tolist()}")
        if status == 2:
            raise RobotModelError(
                f"sample link index out of range [0, {len(self.link_names)}) for {self.name}"
            )
        if status == 3:
            raise RobotModelError("sample points contain NaN or inf")
        return pos, jacobian

    def kernel_arguments(self, samples: SurfaceSamples) -> tuple:
        """The constant arguments of :func:`~psf_gym.robot.kinematics.point_kinematics`
        after ``q`` for ``samples`` (chain, frames, link (N,) int64, points (N, 3)), for
        compiled callers that fuse the kinematics with later stages.

        Raises:
            RobotModelError: If the samples' link/points arrays are malformed.
        """
        c = self._chain
        link = np.ascontiguousarray(samples.link, dtype=np.int64)
        points = np.ascontiguousarray(samples.points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or link.shape != (points.shape[0],):
            raise RobotModelError(
                f"samples need link (N,) and points (N, 3), got {link.shape}, {points.shape}"
            )
        if link.size and (link.min() < 0 or link.max() >= len(self.link_names)):
            raise RobotModelError(
                f"sample link index out of range [0, {len(self.link_names)}) for {self.name}"
            )
        return (c.parent, c.rot0, c.pos0, c.axis, c.prismatic, c.idx_q, c.support,
                self._joint, self._frame_rot, self._frame_pos, link, points)

    def positions(self, q: ArrayLike, samples: SurfaceSamples) -> np.ndarray:
        """World positions (N, 3) [m] of the samples at configuration q (n,)."""
        return self._run(q, samples.link, samples.points, False)[0]

    def jacobians(self, q: ArrayLike, samples: SurfaceSamples) -> np.ndarray:
        """Translational Jacobians (N, 3, n) [m/rad] of the samples at q."""
        return self._run(q, samples.link, samples.points, True)[1]

    def kinematics(self, q: ArrayLike, samples: SurfaceSamples) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 3) and Jacobians (N, 3, n) of the samples, in one pass."""
        return self._run(q, samples.link, samples.points, True)

    def ee_position(self, q: ArrayLike) -> np.ndarray:
        """End-effector point (3,) [m] in the world at q."""
        return self._run(q, *self._ee_samples, False)[0][0]

    def ee_jacobian(self, q: ArrayLike) -> np.ndarray:
        """Translational Jacobian (3, n) of the end-effector point at q."""
        return self._run(q, *self._ee_samples, True)[1][0]

    # ------------------------------------------------------------------ sampling
    def sample_surface(
        self, eps: float, *, delta: float | None = None, seed: int = 0, cache: bool = True
    ) -> SurfaceSamples:
        """Poisson-disk samples of the collision surface at radius ε (cached per process).

        Args:
            eps: Poisson-disk radius ε [m], in (0, robot bounding-box diagonal].
            delta: Dense-cloud resolution [m]; default ε/10.
            seed: Seed of the visiting order.
            cache: Reuse/store the result for (eps, delta, seed); False recomputes.

        Returns:
            :class:`SurfaceSamples` with the measured ``coverage_radius``.

        Raises:
            InvalidParameterError: For ε or δ out of range or a too large dense cloud.
        """
        eps = float(eps)
        if not (np.isfinite(eps) and 0.0 < eps <= self.extent):
            raise InvalidParameterError(
                f"eps must be in (0, {self.extent:.3f}] m (the diagonal of {self.name}'s "
                f"bounding box at q_home), got {eps}"
            )
        delta = eps / 10.0 if delta is None else float(delta)
        if not (np.isfinite(delta) and 0.0 < delta <= eps):
            raise InvalidParameterError(f"delta must be in (0, eps={eps}] m, got {delta}")
        key = (eps, delta, int(seed))
        if cache and key in self._cache:
            return self._cache[key]
        area = sum(float(_area(t)) for t in self._link_tris)
        estimate = 2.0 * area / (delta * delta)
        if estimate > MAX_DENSE_POINTS:
            raise InvalidParameterError(
                f"eps={eps} / delta={delta} m needs ~{estimate:.2e} dense points "
                f"(> {MAX_DENSE_POINTS}); use a larger eps or delta"
            )
        samples = sample_links(
            self._link_tris, self.movable_links, eps, delta, self.surface_error, seed
        )[0]
        if cache:
            self._cache[key] = samples
        return samples

    def dense_surface(
        self, eps: float, *, delta: float | None = None, seed: int = 0
    ) -> list[np.ndarray]:
        """The per-link dense clouds behind ``sample_surface`` (not cached; diagnostics)."""
        delta = float(eps) / 10.0 if delta is None else float(delta)
        return sample_links(
            self._link_tris, self.movable_links, eps, delta, self.surface_error, seed
        )[1]

    def link_triangles(self, link: int | str) -> np.ndarray:
        """Hull triangles (F, 3, 3) of one link, in its frame [m]."""
        idx = self.link_names.index(link) if isinstance(link, str) else int(link)
        return self._link_tris[idx]

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        *,
        ee_frame: str,
        fixed_joints: Mapping[str, float] | None = None,
        package_dirs: list[str] | None = None,
        **kwargs,
    ) -> RobotModel:
        """Build from a URDF and its collision elements (keyword args as for ``__init__``)."""
        model, pieces = loaders.load_urdf(path, package_dirs, fixed_joints)
        return cls(model, pieces, ee_frame=ee_frame, **kwargs)

    @classmethod
    def from_mjcf(
        cls,
        path: str | Path,
        *,
        ee_frame: str,
        fixed_joints: Mapping[str, float] | None = None,
        **kwargs,
    ) -> RobotModel:
        """Build from an MJCF file: its bodies and collision geoms, as MuJoCo sees them."""
        model, pieces = loaders.load_mjcf(path, fixed_joints)
        return cls(model, pieces, ee_frame=ee_frame, **kwargs)

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, nq={self.nq}, links={len(self.link_names)})"


def _area(tri: np.ndarray) -> float:
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return 0.5 * float(np.linalg.norm(cross, axis=1).sum())
