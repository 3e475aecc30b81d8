"""Prefix offsets for lists built plane by plane in parallel.

The parallel list builders (``_extrap``, ``_fold``, ``_split_io.gather_changed``) count their
entries per plane in one parallel pass, then fill each plane from its offset in a second one,
so that the lists come out in C order, as a serial scan would make them.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False)
def plane_offsets(counts):
    """(n + 1,) int64 start of each plane's entries; the last one is the total."""
    offsets = np.zeros(counts.shape[0] + 1, np.int64)
    for i in range(counts.shape[0]):
        offsets[i + 1] = offsets[i] + counts[i]
    return offsets
