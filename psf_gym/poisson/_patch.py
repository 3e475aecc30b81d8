"""Patching the coarse levels of a hierarchy after a local change of the fine mask.

A full rebuild (:meth:`.hierarchy.Hierarchy._coarsen`) recomputes every coarse mask, boundary
distance ``θ`` and diagonal; after obstacles move by a cell only those near the changed fine
cells differ. Dependencies per level (unpadded indices, one axis; the kernels are those of
:mod:`._coarsen`):

* the coarse mask of ``c`` reads its children ``2c, 2c + 1`` only;
* the coefficients of ``c`` read the fine mask on ``[2c - 2, 2c + 3]`` (children and two cells
  beyond), the fine ``θ`` on ``[2c - 1, 2c + 2]`` and the coarse mask of ``c ± 1``.

So when the fine mask and ``θ`` changed only inside ``[lo, hi)``, the coarse mask can change
only on ``[lo // 2, (hi - 1) // 2]`` and the coefficients only on
``[ceil((lo - 3) / 2), floor((hi + 1) / 2)]``, which contains the former dilated by one; that
range is the changed region of the next level. Recomputing exactly those ranges (all boxes'
masks first, then all coefficients, since coefficients read neighbouring masks) gives bitwise
the arrays of a full rebuild on every entry that the cycles read (``θ`` of faces that are no
longer blocked keeps a stale value in both cases; it is never read). The extrapolation lists
and residual fold lists (:mod:`._fold`) are rebuilt per level (one scan of the coarse level).
"""

from __future__ import annotations

import numpy as np

from psf_gym.poisson import _coarsen as co


def coarse_ranges(lo: np.ndarray, hi: np.ndarray, coarse_shape) -> tuple:
    """Mask and coefficient ranges of the next level for a changed box ``[lo, hi)``.

    Args:
        lo, hi: (3,) int unpadded half-open bounds of the changed region of the finer level.
        coarse_shape: Interior shape of the coarser level.

    Returns:
        (mask_lo, mask_hi, coef_lo, coef_hi): unpadded half-open bounds, clipped to the level.
    """
    n = np.asarray(coarse_shape, dtype=np.int64)
    mlo, mhi = lo // 2, np.minimum((hi - 1) // 2 + 1, n)
    clo = np.maximum(-((3 - lo) // 2), 0)  # ceil((lo - 3) / 2)
    chi = np.minimum((hi + 1) // 2 + 1, n)
    return mlo, mhi, clo, chi


def patch_levels(levels: list, boxes: list[tuple[np.ndarray, np.ndarray]]) -> bool:
    """Update the coarse levels in place after the fine mask changed inside ``boxes``.

    Args:
        levels: Built levels (level 0 = the already patched fine level), each coarse one
            non-empty; the caller guarantees no level was dropped for being empty.
        boxes: (lo (3,), hi (3,)) unpadded fine boxes containing every changed fine cell.

    Returns:
        False when a coarse level would become empty (the caller rebuilds instead); the
        levels are then partially patched and must be rebuilt.
    """
    from psf_gym.poisson.hierarchy import set_lists

    for l in range(1, len(levels)):
        parent, coarse = levels[l - 1], levels[l]
        ranges = [coarse_ranges(lo, hi, coarse.shape) for lo, hi in boxes]
        for mlo, mhi, _, _ in ranges:
            coarse.nfree += int(co.coarsen_mask_box(parent.m, coarse.m, mlo + 1, mhi + 1))
        if coarse.nfree <= 0:
            return False
        for _, _, clo, chi in ranges:
            co.boundary_coefficients_box(parent.m, parent.th, not parent.coarse, coarse.m,
                                         coarse.th, coarse.d, clo + 1, chi + 1)
            sl = tuple(slice(a + 1, b + 1) for a, b in zip(clo, chi, strict=True))
            np.divide(1.0, coarse.d[sl], out=coarse.dinv[sl])
        set_lists(parent, coarse)
        boxes = [(clo, chi) for _, _, clo, chi in ranges]
    return True
