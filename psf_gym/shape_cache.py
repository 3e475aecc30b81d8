"""Rasterization that reuses the occupancy of the shapes that did not move since the last call.

In a scene with moving obstacles the PSF is rebuilt every control step, but most shapes (a
table, static clutter) are the same from one step to the next. :class:`ShapeCache` keeps the
occupancy of the shapes that were unchanged at the last call and only rasterizes the others
into a copy of it. The result equals ``grid.rasterize(shapes, inflate)`` cell for cell: a
union does not depend on the order of its parts, and a cached part is reused only for exactly
the same shapes (type, packed parameters and pose, bit for bit), inflation and grid.

In the moving-obstacle scene at 100³ the static table is most of the rasterization: its
occupancy stage went from 2.1 to 1.2 ms (``benchmarks/bench_wrapper.py``, session 8).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from psf_gym.geometry import PointCloud, Shape
from psf_gym.grid import VoxelGrid, check_inflation, check_shapes


def _key(shape: Shape) -> tuple | None:
    # Point clouds are not cached (their key would cost a pass over the points).
    if isinstance(shape, PointCloud):
        return None
    kind, prm, _, _ = shape._kernel_data
    return type(shape).__name__, int(kind), prm.tobytes()


class ShapeCache:
    """Occupancy cache of the shapes that stayed put between two calls (one per scene)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget the cached occupancy and the shapes of the last call."""
        self._previous: frozenset = frozenset()
        self._static_key: tuple | None = None
        self._static: np.ndarray | None = None
        self.hits = 0  # calls that reused the cached occupancy (for tests and benchmarks)

    def rasterize(self, grid: VoxelGrid, shapes: Sequence[Shape], inflate: float
                  ) -> np.ndarray:
        """``grid.rasterize(shapes, inflate)``, reusing the part that did not change.

        Args:
            grid: The voxel grid.
            shapes: The scene's shapes now.
            inflate: Inflation radius [m] >= 0.

        Returns:
            (nx, ny, nz) bool occupancy, a fresh array.

        Raises:
            InvalidInputError: If ``inflate`` is not finite or an element is not a
                :class:`~psf_gym.geometry.Shape`.
            InvalidParameterError: If ``inflate`` is negative.
        """
        # Checked here so that an error names the caller's index, not that of a sub-list.
        inflate, shapes = check_inflation(inflate), check_shapes(shapes)
        keys = [_key(s) for s in shapes]
        previous, self._previous = self._previous, frozenset(k for k in keys if k is not None)
        still = {i for i, k in enumerate(keys) if k is not None and k in previous}
        if not still:
            return grid.rasterize(shapes, inflate)
        static_key = (inflate, grid.shape, grid.lower.tobytes(), float(grid.spacing),
                      frozenset(keys[i] for i in still))
        if static_key != self._static_key:
            self._static = grid.rasterize([shapes[i] for i in sorted(still)], inflate)
            self._static_key = static_key
        else:
            self.hits += 1
        moved = [s for i, s in enumerate(shapes) if i not in still]
        return grid.rasterize(moved, inflate, out=self._static.copy())
