"""Many small arrays packed into one flat buffer per dtype, for cheap compiled calls.

numba unboxes every array argument of a call from Python separately (~150 ns each, tuples
of arrays included), and the fused filter step reads about sixty arrays: its dispatch alone
cost ~9 µs of a ~100 µs call. An :class:`Arena` stores the arrays back to back in one flat
buffer per dtype (float64, int64, bool); Python code keeps NumPy views of it in place of the
original arrays, and a kernel receives the three buffers and one int64 layout table and
rebuilds the views it needs with :func:`view1`, :func:`view2` and :func:`view3` (a slice and
a reshape: no copy, a few ns each).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

from psf_gym.errors import FilterError

_KINDS = (np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_))


class Arena:
    """Flat float64, int64 and bool buffers holding ``arrays`` (copied in, in order).

    Args:
        arrays: Arrays of dtype float64, int64 or bool with at most three dimensions.

    Attributes:
        buffers: (float64, int64, bool) flat buffers.
        layout: (K, 5) int64, row k = (offset into its buffer, size, shape0, shape1, shape2).
        views: K NumPy views, ``views[k]`` shaped like ``arrays[k]`` and holding its values.

    Raises:
        FilterError: On an array of another dtype or with more than three dimensions.
    """

    def __init__(self, arrays: Sequence[np.ndarray]) -> None:
        sizes = [0, 0, 0]
        rows = []
        for k, a in enumerate(arrays):
            if a.dtype not in _KINDS or a.ndim > 3:
                raise FilterError(f"arena entry {k}: dtype {a.dtype}, ndim {a.ndim}; only "
                                  "float64, int64 or bool arrays with ndim <= 3 are packed")
            kind = _KINDS.index(a.dtype)
            shape = (*a.shape, 1, 1, 1)[:3]
            rows.append((kind, sizes[kind], a.size, *shape))
            sizes[kind] += a.size
        self.buffers = tuple(np.zeros(max(s, 1), dtype=d) for s, d in zip(sizes, _KINDS,
                                                                           strict=True))
        self.layout = np.array([r[1:] for r in rows], dtype=np.int64).reshape(-1, 5)
        self.views = []
        for (kind, off, size, *_), a in zip(rows, arrays, strict=True):
            v = self.buffers[kind][off:off + size].reshape(a.shape)
            v[...] = a
            self.views.append(v)


@nb.njit(cache=True, fastmath=False)
def view1(flat, layout, k):
    """Entry k of ``layout`` as a 1-D view of ``flat``."""
    o = layout[k, 0]
    return flat[o:o + layout[k, 1]]


@nb.njit(cache=True, fastmath=False)
def view2(flat, layout, k):
    """Entry k of ``layout`` as a 2-D view of ``flat``."""
    o = layout[k, 0]
    return flat[o:o + layout[k, 1]].reshape((layout[k, 2], layout[k, 3]))


@nb.njit(cache=True, fastmath=False)
def view3(flat, layout, k):
    """Entry k of ``layout`` as a 3-D view of ``flat``."""
    o = layout[k, 0]
    return flat[o:o + layout[k, 1]].reshape((layout[k, 2], layout[k, 3], layout[k, 4]))
