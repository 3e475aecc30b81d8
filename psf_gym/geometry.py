"""Obstacle shapes with exact signed distances.

Each shape is a frozen dataclass validated at construction. ``signed_distance(points)`` is
negative inside, positive outside and exact for every primitive (for :class:`ConvexMesh`
exact outside; inside it is minus the distance to the nearest face plane, which is exact
too for a convex solid). ``aabb()`` bounds the shape, and ``transformed(position, rotation)``
returns the shape moved by the rigid motion ``x -> rotation @ x + position`` (moving
obstacles). The distance kernels live in :mod:`psf_gym._kernels`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from psf_gym import _kernels as K
from psf_gym.errors import InvalidInputError, InvalidParameterError, check_finite

__all__ = ["Box", "Capsule", "ConvexMesh", "Cylinder", "PointCloud", "Shape", "Sphere"]

_ROT_TOL = 1e-6


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


def _rotation(name: str, value) -> np.ndarray:
    rot = check_finite(name, value, shape=(3, 3))
    err = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
    if err > _ROT_TOL or np.linalg.det(rot) < 0.0:
        raise InvalidParameterError(
            f"{name} must be a rotation matrix (orthonormal, det +1 within {_ROT_TOL}); "
            f"got |R^T R - I|max={err:.3g}, det={np.linalg.det(rot):.6g}"
        )
    return _frozen(rot)


def _positive(name: str, value) -> float:
    v = float(check_finite(name, value, shape=()))
    if v <= 0.0:
        raise InvalidParameterError(f"{name} must be > 0 [m], got {v}")
    return v


def _points(points) -> np.ndarray:
    return np.ascontiguousarray(check_finite("points", points, shape=(-1, 3)))


class Shape(ABC):
    """An obstacle with an exact signed distance field."""

    @abstractmethod
    def _packed(self) -> tuple[int, np.ndarray]:
        """(kind code, flat float64 parameters) for :mod:`psf_gym._kernels`."""

    @abstractmethod
    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box.

        Returns:
            ``(lo (3,), hi (3,))`` [m].
        """

    @abstractmethod
    def transformed(self, position, rotation=None) -> Shape:
        """The shape moved by ``x -> rotation @ x + position``.

        Args:
            position: Translation (3,) [m].
            rotation: Rotation matrix (3, 3); identity if omitted.
        """

    def _bounding_sphere(self) -> tuple[np.ndarray, float]:
        """A ball (centre (3,), radius) [m] containing the shape; the AABB's by default."""
        lo, hi = self.aabb()
        return 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))

    @classmethod
    def _validated(cls, **fields) -> Shape:
        """The shape with ``fields`` as given, skipping ``__post_init__``'s checks: for callers
        that validated them in bulk (finite float64 arrays of the right shapes, radii and
        half-extents > 0, proper rotations), e.g. the environments' per-step geom shapes
        (:class:`psf_gym.envs.obstacle_sim.GeomShapes`). Arrays are frozen, not copied."""
        obj = object.__new__(cls)
        for name, value in fields.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(obj, name, value)
        return obj

    @cached_property
    def _kernel_data(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        # Shapes are immutable, so the packed form, AABB and bounding ball are computed once.
        kind, prm = self._packed()
        lo, hi = self.aabb()
        c, r = self._bounding_sphere()
        return (kind, np.ascontiguousarray(prm, dtype=np.float64), np.concatenate([lo, hi]),
                np.array([*c, r]))

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance [m] from each point to the shape (negative inside).

        Args:
            points: Query points (N, 3) [m].

        Returns:
            (N,) signed distances [m].
        """
        pts = _points(points)
        kind, prm, _, _ = self._kernel_data
        out = np.empty(pts.shape[0])
        K.sd_points(kind, prm, pts, out)
        return out


def _motion(position, rotation) -> tuple[np.ndarray, np.ndarray]:
    p = check_finite("position", position, shape=(3,))
    r = np.eye(3) if rotation is None else _rotation("rotation", rotation)
    return p, r


@dataclass(frozen=True, eq=False)
class Sphere(Shape):
    """Ball of ``radius`` [m] around ``center`` (3,) [m]."""

    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _frozen(check_finite("center", self.center, shape=(3,))))
        object.__setattr__(self, "radius", _positive("radius", self.radius))

    def _packed(self):
        return K.SPHERE, np.array([*self.center, self.radius])

    def aabb(self):
        return self.center - self.radius, self.center + self.radius

    def _bounding_sphere(self):
        return self.center, self.radius

    @cached_property
    def _kernel_data(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        # The generic packing's values in one compiled call (the moving scene builds ~5
        # spheres a step: ~20 us each the generic way).
        prm, box = np.empty(4), np.empty(6)
        K.sphere_data(self.center, self.radius, prm, box)
        return K.SPHERE, prm, box, prm.copy()

    def transformed(self, position, rotation=None) -> Sphere:
        p, r = _motion(position, rotation)
        return Sphere(r @ self.center + p, self.radius)


@dataclass(frozen=True, eq=False)
class Box(Shape):
    """Oriented box: ``center`` (3,) [m], ``half_extents`` (3,) [m] > 0, ``rotation`` (3, 3).

    The box's local axes are the columns of ``rotation``.
    """

    center: np.ndarray
    half_extents: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _frozen(check_finite("center", self.center, shape=(3,))))
        half = check_finite("half_extents", self.half_extents, shape=(3,))
        if np.any(half <= 0.0):
            raise InvalidParameterError(f"half_extents must all be > 0 [m], got {half.tolist()}")
        object.__setattr__(self, "half_extents", _frozen(half))
        object.__setattr__(self, "rotation", _rotation("rotation", self.rotation))

    def _packed(self):
        return K.BOX, np.concatenate([self.center, self.rotation.ravel(), self.half_extents])

    def aabb(self):
        ext = np.abs(self.rotation) @ self.half_extents
        return self.center - ext, self.center + ext

    def _bounding_sphere(self):
        return self.center, float(np.linalg.norm(self.half_extents))

    def transformed(self, position, rotation=None) -> Box:
        p, r = _motion(position, rotation)
        return Box(r @ self.center + p, self.half_extents, r @ self.rotation)


@dataclass(frozen=True, eq=False)
class Capsule(Shape):
    """Points within ``radius`` [m] of the segment ``p0``-``p1`` (3,) [m] (may coincide)."""

    p0: np.ndarray
    p1: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _frozen(check_finite("p0", self.p0, shape=(3,))))
        object.__setattr__(self, "p1", _frozen(check_finite("p1", self.p1, shape=(3,))))
        object.__setattr__(self, "radius", _positive("radius", self.radius))

    def _packed(self):
        return K.CAPSULE, np.array([*self.p0, *self.p1, self.radius])

    def aabb(self):
        lo = np.minimum(self.p0, self.p1) - self.radius
        return lo, np.maximum(self.p0, self.p1) + self.radius

    def _bounding_sphere(self):
        half = 0.5 * float(np.linalg.norm(self.p1 - self.p0))
        return 0.5 * (self.p0 + self.p1), half + self.radius

    @cached_property
    def _kernel_data(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        # The generic packing's values with one compiled call (the norm stays numpy's, so
        # the ball is bitwise the generic one).
        prm, box, ball = np.empty(7), np.empty(6), np.empty(4)
        K.capsule_data(self.p0, self.p1, self.radius,
                       0.5 * float(np.linalg.norm(self.p1 - self.p0)), prm, box, ball)
        return K.CAPSULE, prm, box, ball

    def transformed(self, position, rotation=None) -> Capsule:
        p, r = _motion(position, rotation)
        return Capsule(r @ self.p0 + p, r @ self.p1 + p, self.radius)


@dataclass(frozen=True, eq=False)
class Cylinder(Shape):
    """Solid cylinder with axis ``rotation[:, 2]`` through ``center`` (3,) [m].

    Args:
        radius: Radius [m] > 0.
        half_height: Half of the length along the axis [m] > 0.
    """

    center: np.ndarray
    radius: float
    half_height: float
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _frozen(check_finite("center", self.center, shape=(3,))))
        object.__setattr__(self, "radius", _positive("radius", self.radius))
        object.__setattr__(self, "half_height", _positive("half_height", self.half_height))
        object.__setattr__(self, "rotation", _rotation("rotation", self.rotation))

    def _packed(self):
        return K.CYLINDER, np.concatenate(
            [self.center, self.rotation.ravel(), [self.radius, self.half_height]]
        )

    def aabb(self):
        axis = self.rotation[:, 2]
        # Disc of radius r normal to the axis: extent r*sqrt(1 - a_i^2) along world axis i.
        ext = self.half_height * np.abs(axis) + self.radius * np.sqrt(
            np.clip(1.0 - axis**2, 0.0, None)
        )
        return self.center - ext, self.center + ext

    def _bounding_sphere(self):
        return self.center, float(np.hypot(self.radius, self.half_height))

    def transformed(self, position, rotation=None) -> Cylinder:
        p, r = _motion(position, rotation)
        return Cylinder(r @ self.center + p, self.radius, self.half_height, r @ self.rotation)


@dataclass(frozen=True, eq=False)
class ConvexMesh(Shape):
    """Convex hull of ``vertices`` (M, 3) [m], M >= 4 and not coplanar.

    A triangle mesh given by its vertices is replaced by its convex hull (a conservative
    obstacle for non-convex meshes).
    """

    vertices: np.ndarray
    _prm: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        verts = check_finite("vertices", self.vertices, shape=(-1, 3))
        if verts.shape[0] < 4:
            raise InvalidInputError(f"ConvexMesh needs >= 4 vertices, got {verts.shape[0]}")
        try:
            hull = ConvexHull(verts)
        except QhullError as exc:
            raise InvalidInputError(
                "ConvexMesh vertices are degenerate (coplanar or coincident); a solid hull "
                "needs 4 affinely independent points"
            ) from exc
        object.__setattr__(self, "vertices", _frozen(verts))
        tris = verts[hull.simplices].reshape(-1, 9)
        corners = verts[hull.vertices]
        prm = np.concatenate([[len(tris)], hull.equations.ravel(), tris.ravel(),
                              [len(corners)], corners.ravel()])
        object.__setattr__(self, "_prm", _frozen(prm))

    def _packed(self):
        return K.MESH, self._prm

    def aabb(self):
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def transformed(self, position, rotation=None) -> ConvexMesh:
        p, r = _motion(position, rotation)
        return ConvexMesh(self.vertices @ r.T + p)


@dataclass(frozen=True, eq=False)
class PointCloud(Shape):
    """A set of obstacle points (N, 3) [m], N >= 1; the distance is to the nearest point."""

    points: np.ndarray
    _tree: cKDTree = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = check_finite("points", self.points, shape=(-1, 3))
        if pts.shape[0] == 0:
            raise InvalidInputError("PointCloud needs at least one point, got an empty (0, 3)")
        object.__setattr__(self, "points", _frozen(pts))
        object.__setattr__(self, "_tree", cKDTree(pts))

    def _packed(self):  # pragma: no cover - point clouds use their own kernels
        raise NotImplementedError("PointCloud has no packed primitive form")

    def signed_distance(self, points) -> np.ndarray:
        """Distance [m] (>= 0) from each point (N, 3) to the nearest cloud point."""
        dist, _ = self._tree.query(_points(points))
        return np.asarray(dist, dtype=np.float64)

    def aabb(self):
        return self.points.min(axis=0), self.points.max(axis=0)

    def transformed(self, position, rotation=None) -> PointCloud:
        p, r = _motion(position, rotation)
        return PointCloud(self.points @ r.T + p)
