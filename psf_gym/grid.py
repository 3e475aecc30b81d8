"""Cubic, cell-centred voxel grid and rasterization of obstacles into occupancy.

Cell ``(i, j, k)`` covers ``lower + [i, i+1) * spacing`` (per axis) and has its centre at
``lower + (i + 0.5) * spacing``. The continuous index of a point is
``(p - lower) / spacing - 0.5``, so integer indices are cell centres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from psf_gym import _kernels as K
from psf_gym.errors import GridError, InvalidInputError, InvalidParameterError, check_finite
from psf_gym.geometry import PointCloud, Shape

__all__ = ["VoxelGrid"]

_CUBIC_RTOL = 1e-9


def check_shapes(shapes: Shape | Sequence[Shape]) -> list[Shape]:
    """``shapes`` as a list (one shape or a sequence of them).

    Raises:
        InvalidInputError: If an element is not a :class:`~psf_gym.geometry.Shape` (the
            message names its index).
    """
    shapes = [shapes] if isinstance(shapes, Shape) else list(shapes)
    for n, shape in enumerate(shapes):
        if not isinstance(shape, Shape):
            raise InvalidInputError(
                f"shapes[{n}] must be a psf_gym.geometry.Shape, got {type(shape).__name__}"
            )
    return shapes


def check_inflation(inflate) -> float:
    """An inflation radius [m] as a float.

    Raises:
        InvalidInputError: If it is not finite.
        InvalidParameterError: If it is negative.
    """
    if type(inflate) is float and math.isfinite(inflate):
        infl = inflate  # (the common case without the array round trip: ~15 us a call)
    else:
        infl = float(check_finite("inflate", inflate, shape=()))
    if infl < 0.0:
        raise InvalidParameterError(f"inflate must be >= 0 [m], got {infl}")
    return infl


class VoxelGrid:
    """Axis-aligned box ``[lower, upper]`` [m] split into ``shape`` cubic cells.

    Args:
        lower: Lower corner (3,) [m].
        upper: Upper corner (3,) [m], strictly above ``lower``.
        shape: Cells per axis, three positive ints.

    Attributes:
        parallel_min_cells: :meth:`rasterize` uses all numba threads once the shapes' grown
            AABBs hold this many cells in total (the 10-primitive benchmark holds ~0.4 M).

    Raises:
        GridError: If the box is empty, ``shape`` is not positive, or the three spacings
            ``(upper - lower) / shape`` differ by more than 1e-9 relative.
    """

    parallel_min_cells: int = 2_000_000

    def __init__(self, lower=(-1.0, -1.0, 0.0), upper=(1.0, 1.0, 2.0), shape=(100, 100, 100)):
        lo = check_finite("lower", lower, shape=(3,))
        hi = check_finite("upper", upper, shape=(3,))
        try:
            shp = tuple(int(s) for s in shape)
        except (TypeError, ValueError) as exc:
            raise GridError(f"shape must be three positive ints, got {shape!r}") from exc
        integral = all(s == v for s, v in zip(shp, shape, strict=True))
        if len(shp) != 3 or any(s <= 0 for s in shp) or not integral:
            raise GridError(f"shape must be three positive ints, got {shape!r}")
        if np.any(hi <= lo):
            raise GridError(f"upper must exceed lower on every axis, got {lo} and {hi}")
        sp = (hi - lo) / np.asarray(shp, dtype=np.float64)
        if np.max(sp) - np.min(sp) > _CUBIC_RTOL * np.max(sp):
            raise GridError(
                "voxels must be cubic: spacings (upper - lower) / shape are "
                f"{sp[0]:.9g}, {sp[1]:.9g}, {sp[2]:.9g} m; choose shape proportional to the extents"
            )
        lo.setflags(write=False)
        hi.setflags(write=False)
        self._lower, self._upper, self._shape = lo, hi, shp
        self._spacing = float(np.mean(sp))

    @property
    def lower(self) -> np.ndarray:
        """Lower corner (3,) [m]."""
        return self._lower

    @property
    def upper(self) -> np.ndarray:
        """Upper corner (3,) [m]."""
        return self._upper

    @property
    def shape(self) -> tuple[int, int, int]:
        """Cells per axis ``(nx, ny, nz)``."""
        return self._shape

    @property
    def spacing(self) -> float:
        """Cell edge length [m]."""
        return self._spacing

    def __repr__(self) -> str:
        return (f"VoxelGrid(lower={self.lower.tolist()}, upper={self.upper.tolist()}, "
                f"shape={self.shape})")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, VoxelGrid):
            return NotImplemented
        return (self.shape == other.shape and np.array_equal(self.lower, other.lower)
                and np.array_equal(self.upper, other.upper))

    def __hash__(self) -> int:
        return hash((self.shape, self.lower.tobytes(), self.upper.tobytes()))

    def world_to_index(self, points) -> np.ndarray:
        """Continuous index (N, 3) of world points (N, 3) [m]; cell centre ``i`` <-> ``i``."""
        pts = check_finite("points", points, shape=(-1, 3))
        return (pts - self.lower) / self.spacing - 0.5

    def index_to_world(self, idx) -> np.ndarray:
        """World position (N, 3) [m] of continuous indices (N, 3)."""
        ind = check_finite("idx", idx, shape=(-1, 3))
        return self.lower + (ind + 0.5) * self.spacing

    def points(self) -> np.ndarray:
        """Cell centres (nx, ny, nz, 3) [m]."""
        axes = [self.lower[a] + (np.arange(n) + 0.5) * self.spacing
                for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def contains(self, points) -> np.ndarray:
        """(N,) bool: point inside the closed box ``[lower, upper]``."""
        pts = check_finite("points", points, shape=(-1, 3))
        return np.all((pts >= self.lower) & (pts <= self.upper), axis=1)

    def check_array(self, name: str, array, dtype=None) -> np.ndarray:
        """Return ``array`` as an ndarray after checking it has this grid's shape.

        Raises:
            GridError: If the shape differs from ``self.shape``.
        """
        arr = np.asarray(array) if dtype is None else np.asarray(array, dtype=dtype)
        if arr.shape != self.shape:
            raise GridError(f"{name} must have the grid shape {self.shape}, got {arr.shape}")
        return arr

    def rasterize(self, shapes: Shape | Sequence[Shape], inflate: float = 0.0,
                  out: np.ndarray | None = None) -> np.ndarray:
        """Occupancy of shapes: cell occupied iff its centre's signed distance <= ``inflate``.

        Only the cells inside each shape's AABB grown by ``inflate`` are evaluated, so an
        analytic inflation (Minkowski sum with a ball) costs nothing extra. A
        :class:`~psf_gym.geometry.PointCloud` marks the cells whose centre is within
        ``inflate`` of one of its points.

        Args:
            shapes: A shape or a sequence of shapes.
            inflate: Inflation radius [m] >= 0.
            out: Optional writeable C-contiguous (nx, ny, nz) bool array that the shapes are
                added to (e.g. a copy of the occupancy of shapes that did not move).

        Returns:
            (nx, ny, nz) bool occupancy (``out`` when given).

        Raises:
            InvalidInputError: If an element is not a :class:`~psf_gym.geometry.Shape`.
            InvalidParameterError: If ``inflate`` is negative or not finite, or ``out`` does
                not fit.
        """
        infl = check_inflation(inflate)
        shapes = check_shapes(shapes)
        if out is None:
            occ = np.zeros(self.shape, dtype=np.bool_)
        elif (isinstance(out, np.ndarray) and out.shape == self.shape and out.dtype == np.bool_
              and out.flags.c_contiguous and out.flags.writeable):
            occ = out
        else:
            raise InvalidParameterError(
                f"out must be a writeable C-contiguous bool array of shape {self.shape}")
        kinds, params, boxes, balls = [], [], [], []
        for shape in shapes:
            if isinstance(shape, PointCloud):
                K.rasterize_cloud(occ, self.lower, self.spacing, shape.points, infl)
                continue
            kind, prm, box, ball = shape._kernel_data
            kinds.append(kind)
            params.append(prm)
            boxes.append(box)
            balls.append(ball)
        if kinds:
            # Index blocks of the AABBs (one extra cell each side absorbs rounding; the exact
            # test is in the kernel) in one compiled call: a dozen numpy calls on (n, 6)
            # arrays cost ~0.1 ms a step in the moving scene.
            boxes = np.array(boxes)
            blocks = np.empty(boxes.shape, dtype=np.int64)
            cells = int(K.index_blocks(boxes, self.lower, self.spacing, infl, *self._shape,
                                       blocks))
            offsets = np.zeros(len(params) + 1, dtype=np.int64)
            np.cumsum([len(p) for p in params], out=offsets[1:])
            # Threads pay off only for big blocks: a parallel launch on a busy 2-core machine
            # can wait milliseconds for a preempted thread.
            kernel = (K.rasterize_shapes_parallel if cells >= self.parallel_min_cells
                      else K.rasterize_shapes)
            kernel(occ, self.lower, self.spacing, np.array(kinds, dtype=np.int64), offsets,
                   np.concatenate(params), blocks, np.array(balls), infl)
        return occ

    def rasterize_points(self, points) -> np.ndarray:
        """Occupancy of the cells that contain at least one point; points outside are ignored.

        A point exactly on ``upper`` belongs to the last cell.

        Args:
            points: (N, 3) [m].

        Returns:
            (nx, ny, nz) bool occupancy.
        """
        pts = check_finite("points", points, shape=(-1, 3))
        occ = np.zeros(self.shape, dtype=np.bool_)
        inside = np.all((pts >= self.lower) & (pts <= self.upper), axis=1)
        idx = np.floor((pts[inside] - self.lower) / self.spacing).astype(np.int64)
        idx = np.minimum(idx, np.asarray(self.shape) - 1)
        occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        return occ
