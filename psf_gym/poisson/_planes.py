"""Prefix offsets for lists built plane by plane in parallel, and deferred lists.

The parallel list builders (``_extrap``, ``_fold``, ``_split_io.gather_changed``) count their
entries per plane in one parallel pass, then fill each plane from its offset in a second one,
so that the lists come out in C order, as a serial scan would make them.

A coarse level's extrapolation and fold lists cost several scans of the level to build and
pay off from the second application on: a warm update that runs one cycle applies those of
level 1 once, where building them cost ~3x the dense kernel (100³ moving scene: 0.86 + 0.30
ms to build against 0.28 + 0.14 ms dense). :class:`Deferred` stands in for them after a build
and lets the first application run the dense reference kernel (bitwise the same result);
solves that will apply them several times build them up front
(``Hierarchy.build_lists``). After a hierarchy patch only the fold lists are deferred again:
the extrapolation lists are updated where the patch changed the level
(:class:`._extrap.KeptExtrapolation`).
"""

from __future__ import annotations

import numpy as np
from numba import njit


class Deferred:
    """Lists of a level not built yet: the next ``dense`` applications run the dense
    reference kernel, the one after them builds the lists.

    Attributes:
        dense: Dense applications left.
        parent_m: The finer level's padded mask (what the fold lists are built from).
    """

    __slots__ = ("dense", "parent_m")

    def __init__(self, dense: int, parent_m: np.ndarray | None = None) -> None:
        self.dense = int(dense)
        self.parent_m = parent_m

    def take_dense(self) -> bool:
        """Whether this application runs dense (and count it)."""
        if self.dense > 0:
            self.dense -= 1
            return True
        return False


@njit(cache=True, fastmath=False)
def plane_offsets(counts):
    """(n + 1,) int64 start of each plane's entries; the last one is the total."""
    offsets = np.zeros(counts.shape[0] + 1, np.int64)
    for i in range(counts.shape[0]):
        offsets[i + 1] = offsets[i] + counts[i]
    return offsets


@njit(inline="always")
def touch_row(span, rows, nrows, i, j, lo, hi):
    """Widen row (i, j)'s k-span in ``span`` (2, ., .) to cover ``[lo, hi]`` (k >= 1), listing
    the row in ``rows[nrows]`` on its first touch (a span of 0 ends an untouched row's);
    returns the number of rows listed."""
    if span[1, i, j] == 0:
        rows[nrows, 0], rows[nrows, 1] = i, j
        span[0, i, j], span[1, i, j] = lo, hi
        return nrows + 1
    span[0, i, j] = min(span[0, i, j], lo)
    span[1, i, j] = max(span[1, i, j], hi)
    return nrows
