"""What one call of :meth:`SafetyFilter.filter` returns: the safe velocity and how it was found."""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np


class FilterStatus(enum.Enum):
    """How the returned velocity was obtained.

    Attributes:
        NOMINAL: ``v_nominal`` satisfied every constraint and is returned unchanged.
        SOLVED: The CBF-QP was solved; ``v`` is its optimum.
        RELAXED: The CBF-QP was infeasible (or its solver failed) while some obstacle
            approaches (∂h/∂t < 0 at a sample); ``v`` is the least-violating velocity of the
            slack-relaxed QP: velocity and joint limits hold, the CBF rows are violated by
            the smallest common amount ``FilterResult.violation``.
        BRAKE: Zero velocity. Chosen when the QP is infeasible and no obstacle approaches
            (then braking keeps every point of a kinematic arm exactly where it is, so no h
            can decrease), when every solver failed, or when the field returned non-finite
            values.
        INVALID_STATE: ``q`` held NaN/inf, so no kinematics can be computed; ``v`` is zero.
    """

    NOMINAL = "nominal"
    SOLVED = "solved"
    RELAXED = "relaxed"
    BRAKE = "brake"
    INVALID_STATE = "invalid_state"

    @property
    def is_fallback(self) -> bool:
        """True when ``v`` is not the optimum of the hard-constrained QP."""
        return self in (FilterStatus.RELAXED, FilterStatus.BRAKE, FilterStatus.INVALID_STATE)


class FilterResult(NamedTuple):
    """Outcome of one filter call.

    Attributes:
        v: (n,) safe joint velocity [rad/s]; never NaN.
        status: :class:`FilterStatus`.
        h_min: Minimum of h over the movable samples [h units]; ``nan`` only when ``q`` was
            invalid (nothing could be evaluated).
        h: (N,) h at every sample, movable or not (zeros when ``q`` was invalid).
        active: (N,) bool, samples whose CBF row, with its certified margin at ``v``, is
            tight to 1e-9·(1 + |rhs|); always False for the samples that are not movable.
        solve_time: Wall time of the QP solver call(s) [s]; 0 when no QP was solved.
        margin: (N,) certified sampled-data margin (dt/2)·K_i(v) at ``v`` [h units / s]
            (:func:`~psf_gym.filter.margin.curvature_at`); zero without ``dt`` and for
            non-movable samples.
        violation: Largest CBF-row violation at ``v`` [h units / s] (0 when every row holds;
            positive only for RELAXED/BRAKE).
        clf_slack: CLF slack δ at the optimum (0 when the CLF is off).
        nominal_valid: False when ``v_nominal`` held NaN/inf and was replaced by zero.
        total_time: Wall time of the whole call [s], kinematics and field queries included.
    """

    v: np.ndarray
    status: FilterStatus
    h_min: float
    h: np.ndarray
    active: np.ndarray
    solve_time: float
    margin: np.ndarray
    violation: float
    clf_slack: float
    nominal_valid: bool
    total_time: float

    @property
    def intervened(self) -> bool:
        """True when ``v`` is not the caller's nominal velocity."""
        return self.status is not FilterStatus.NOMINAL or not self.nominal_valid

    @property
    def unsafe(self) -> bool:
        """True when some movable sample already had h ≤ 0 at the call."""
        return not self.h_min > 0.0
