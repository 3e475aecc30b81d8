"""Grid hierarchy for cell-centred geometric multigrid on a masked (obstacle) domain.

Level 0 is the caller's grid; level l+1 has ``ceil(n / 2)`` cells per axis and twice the
spacing (100 -> 50 -> 25 -> 13 -> 7 -> 4). Obstacles are represented on coarse levels by
coarsening the free mask (a coarse cell is free only if all of its existing 8 children are
free, so coarse obstacles contain the fine ones) and re-discretizing the 7-point operator at the
coarse spacing with a boundary-distance correction of its diagonal (:mod:`._coarsen`), which
keeps the coarse Dirichlet boundary where the fine one is.

The arrays are allocated once per (shape, rule) and reused between solves (thread-local), so a
warm update does not pay page faults for ~10 MB of fresh memory; rebuilding the masks for a new
free set costs one pass over the fine mask plus 1/8 of that per level.
"""

from __future__ import annotations

import math
import threading
import weakref
from typing import TYPE_CHECKING

import numpy as np

from psf_gym.poisson import _coarsen as co
from psf_gym.poisson import _extrap as ex
from psf_gym.poisson import _split_io as sio
from psf_gym.poisson import _stencil as st
from psf_gym.poisson import _warm as wk
from psf_gym.poisson._fold import build as build_fold
from psf_gym.poisson._patch import patch_levels
from psf_gym.poisson._planes import Deferred
from psf_gym.poisson.level import Level, set_lists

if TYPE_CHECKING:
    from psf_gym.poisson.split_level import SplitFine

COARSEST_MAX_CELLS = 64
"""Coarsening stops once a level has at most this many cells."""
PATCH = True
"""After :meth:`Hierarchy.patch`, update the coarse levels only around the changed cells
(:mod:`._patch`); False: rebuild them (the benchmark baseline)."""
PATCH_MAX_CELLS = 0.01
"""Patch only while the changed fine cells since the last build are at most this fraction of
the grid (a patch costs O(changed cells), :mod:`._patch`; the warm start's mask diff already
stops listing at ``multigrid.PATCH_MAX_CHANGED`` = 0.2%, above which the hierarchy is rebuilt
anyway)."""


def _coarse_shape(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    return tuple((n + 1) // 2 for n in shape)


class Hierarchy:
    """Levels for one fine shape; :meth:`build` fills the masks for a free set.

    Args:
        shape: Fine interior shape.
    """

    def __init__(self, shape: tuple[int, int, int]) -> None:
        self.shape = tuple(int(n) for n in shape)
        self._all: list[Level] = [Level(self.shape, 1.0)]
        while True:
            last = self._all[-1].shape
            coarse = _coarse_shape(last)
            if int(np.prod(last)) <= COARSEST_MAX_CELLS or min(coarse) < 2 or coarse == last:
                break
            self._all.append(Level(coarse, 1.0, coarse=True))
        self.levels: list[Level] = []
        self._last: np.ndarray | None = None
        self._coarse_ok = False
        self._split: SplitFine | None = None
        self._split_ok = False
        self._twins: dict[int, SplitFine] = {}
        self._pending: list | None = None  # changed fine cells since the last valid coarsening
        self._patched: np.ndarray | None = None  # the mask the last patch brought _last to
        self.shell = None  # warm-start shell buffers (multigrid, ._shell), made on first use
        # The h whose float32 image is split_twin(0).x (a loose warm solve's answer, .mixed).
        self._resume: tuple | None = None
        self.changed_restriction = None  # level-1 scratch of ._local_restrict, on first use
        self.loose_v = False  # the next loose warm solve may run a V-cycle (.mixed.LOOSE_V)

    def split_fine(self) -> SplitFine:
        """The split-layout twin of level 0 with the mask of the last :meth:`build`."""
        from psf_gym.poisson.split_level import SplitFine

        if self._split is None:
            self._split = SplitFine(self.shape)
        if not self._split_ok:
            self._split.load_mask(self._last)
            self._split_ok = True
        self._split.spacing = self._all[0].spacing
        return self._split

    def split_twin(self, slot: int) -> SplitFine:
        """A float32 split level sharing :meth:`split_fine`'s mask (mixed precision, :mod:`.mixed`).

        Args:
            slot: Which of the cached twins (0: cold base iterate, 1: correction).
        """
        fine = self.split_fine()
        twin = self._twins.get(slot)
        if twin is None:
            twin = self._twins[slot] = fine.twin(np.float32)
        twin.spacing = fine.spacing
        return twin

    def build(self, free: np.ndarray, spacing: float) -> int:
        """Load ``free`` (bool (n0, n1, n2)) into level 0 and coarsen it.

        Coarse levels that end up without a free cell are dropped. When ``free`` equals the
        previous call's mask (one ~0.1 ms comparison) nothing is rebuilt.

        Returns:
            Number of free fine cells.
        """
        fine = self._all[0]
        patched, self._patched = self._patched, None
        if (self._last is not None and spacing == fine.spacing
                and (free is patched or np.array_equal(free, self._last))):
            if self._coarse_ok:
                return fine.nfree  # same free set: masks and coefficients still valid
        else:
            fine.spacing = spacing
            fine.nfree = int(st.load_mask(fine.m, free))
            self._last = free.copy()
            self._split_ok = False
            self._pending = None
        pending, self._pending = self._pending, None
        if pending is not None and (sum(len(c) for c in pending)
                                    > PATCH_MAX_CELLS * np.prod(self.shape)):
            pending = None
        if (not PATCH or pending is None or len(self.levels) != len(self._all)
                or not patch_levels(self.levels, np.concatenate(
                    pending or [np.empty((0, 3), dtype=np.int64)]))):
            self._coarsen()
        self._coarse_ok = True
        return fine.nfree

    def _coarsen(self) -> None:
        fine = self._all[0]
        self.levels = [fine]
        for coarse in self._all[1:]:
            parent = self.levels[-1]
            coarse.spacing = 2.0 * parent.spacing
            coarse.nfree = int(co.coarsen_mask(parent.m, coarse.m, True))
            if coarse.nfree == 0:
                break
            co.boundary_coefficients(parent.m, parent.th, not parent.coarse, coarse.m, coarse.th,
                                     coarse.d)
            np.divide(1.0, coarse.d, out=coarse.dinv)
            set_lists(parent, coarse)
            self.levels.append(coarse)
        self._coarse_ok = True

    def build_lists(self) -> None:
        """Build the deferred lists of every level now (:func:`set_lists`): a solve that will
        apply them several times (cold, tight warm) skips their dense first application."""
        for parent, coarse in zip(self.levels[:-1], self.levels[1:], strict=True):
            if isinstance(coarse.ext, Deferred):
                coarse.ext = ex.build(coarse.m, coarse.th)
            if isinstance(coarse.fold, Deferred):
                coarse.fold = build_fold(parent.m, coarse.m)

    @property
    def last_free(self) -> np.ndarray | None:
        """The fine free mask (n0, n1, n2) bool of the last build/patch (None: none yet)."""
        return self._last

    def patch(self, free: np.ndarray, idx: np.ndarray, count: int) -> None:
        """Set the fine mask to ``free`` given the ``count`` cells ``idx`` where it changed.

        Costs O(count); the next :meth:`build` patches the coarse levels around the changed
        cells (:mod:`._patch`) instead of rebuilding them.
        """
        wk.patch_mask(self._all[0].m, free, idx, count)
        sel = tuple(idx[:count].T)
        now_free = int(np.count_nonzero(free[sel]))  # of the changed cells
        self._last[sel] = free[sel]
        self._all[0].nfree += 2 * now_free - count
        self._patched = free  # build(free) next: no need to compare the masks again
        if self._coarse_ok:
            self._pending = []  # the coarse levels are valid for the mask before this patch
        if self._pending is not None and count:
            self._pending.append(idx[:count].copy())
        self._coarse_ok = False
        if self._split is not None and self._split_ok:
            # (One pass over the changed cells instead of reloading the whole split mask.)
            sio.patch_mask(self._split.m, free, idx, count)
        else:
            self._split_ok = False

    def invalidate(self) -> None:
        """Forget the cached free set so that the next :meth:`build` rebuilds every level."""
        self._last = None
        self._pending = None
        self._patched = None
        self._resume = None
        self.loose_v = False

    def keep_iterate(self, h: np.ndarray, restricted: bool, residual: float) -> None:
        """Record that ``h`` is exactly the float64 image of ``split_twin(0).x``, whose mask
        is the last :meth:`build`'s, with relative ``residual``; ``restricted``: and
        ``levels[1].b`` holds the unfolded restriction of its float64 residual
        (``_split_mixed.residual_store_restrict``)."""
        self._resume = (weakref.ref(h), bool(restricted), float(residual))

    def take_iterate(self, initial: np.ndarray | None) -> tuple[bool, bool, float]:
        """(whether ``split_twin(0).x`` still holds the iterate recorded for ``initial`` by
        :meth:`keep_iterate` (identity), whether its restriction is kept too, its relative
        residual). Forgets the record either way: every solve that calls this may overwrite
        them."""
        rec, self._resume = self._resume, None
        if initial is None or rec is None or rec[0]() is not initial:
            return False, False, math.inf
        return True, rec[1], rec[2]


_CACHE = threading.local()


def invalidate_cache() -> None:
    """Make the next solve of this thread rebuild its hierarchy (benchmarks time the build)."""
    for hier in getattr(_CACHE, "store", {}).values():
        hier.invalidate()


def get_hierarchy(shape: tuple[int, int, int]) -> Hierarchy:
    """Thread-local reusable hierarchy for ``shape`` (the two most recent shapes are kept)."""
    store = getattr(_CACHE, "store", None)
    if store is None:
        store = {}
        _CACHE.store = store
    key = tuple(int(n) for n in shape)
    hier = store.pop(key, None)
    if hier is None:
        hier = Hierarchy(key)
    store[key] = hier  # most recent last
    while len(store) > 2:
        store.pop(next(iter(store)))
    return hier
