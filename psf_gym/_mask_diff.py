"""Which planes of two bool masks differ: the first, cheap step of the per-step mask diffs.

A step of a moving scene changes a few hundred of the grid's cells, in a few dozen of its
planes. Both the solver's changed-cell list (:func:`psf_gym.poisson._composite.diff_mask_par`)
and the interior labels' changed box (:mod:`psf_gym.layer_labels`) therefore first compare
whole planes, as 64-bit words where the plane size allows, and look inside the planes that
differ only.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _planes_differ(a, b, out):
    """``out[i]`` = whether rows ``a[i]`` and ``b[i]`` differ (2-D, any unsigned type: the
    masks' planes viewed as uint64 words where their size allows, 8 cells per compare)."""
    for i in nb.prange(a.shape[0]):
        d = a.dtype.type(0)
        ra, rb = a[i], b[i]
        for c in range(ra.shape[0]):
            d |= ra[c] ^ rb[c]
        out[i] = d != 0


def _words(a: np.ndarray, b: np.ndarray, rows: int):
    # The masks as (rows, -1) arrays of 64-bit words where a row's size allows, else bytes.
    flat_a, flat_b = a.reshape(rows, -1).view(np.uint8), b.reshape(rows, -1).view(np.uint8)
    if flat_a.shape[1] % 8 == 0:
        flat_a, flat_b = flat_a.view(np.uint64), flat_b.view(np.uint64)
    return flat_a, flat_b


def differing_planes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n0,) bool: whether plane ``i`` (axis 0) of the same-shape C-contiguous bool masks
    ``a`` and ``b`` differs."""
    n0 = a.shape[0]
    flat_a, flat_b = _words(a, b, n0)
    out = np.empty(n0, dtype=np.bool_)
    _planes_differ(flat_a, flat_b, out)
    return out


@nb.njit(cache=True, boundscheck=False)
def _equal(a, b):
    # Blocks of 64 words OR-reduced branch-free (SIMD), one test per block: a moving scene's
    # masks differ somewhere in the first planes, so the scan usually stops early.
    n = a.shape[0]
    for start in range(0, n, 64):
        d = a.dtype.type(0)
        for c in range(start, min(start + 64, n)):
            d |= a[c] ^ b[c]
        if d:
            return False
    return True


def masks_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the same-shape C-contiguous bool masks ``a`` and ``b`` are equal (what
    ``np.array_equal`` says, compared as 64-bit words where the size allows and stopping at
    the first differing block, without a temporary)."""
    flat_a, flat_b = _words(a, b, 1)
    return bool(_equal(flat_a[0], flat_b[0]))
