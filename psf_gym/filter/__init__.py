"""Multi-constraint CBF-QP safety filter over joint velocities (seed paper, section III.D).

Constraint sources (:mod:`.constraints`, :mod:`.limits`, :mod:`.clf`) fill one QP
(:mod:`.qp`) that a backend (:mod:`.solvers`: DAQP, OSQP) solves; :class:`SafetyFilter` runs
the whole step and returns a :class:`FilterResult`. :mod:`.margin` derives the sampled-data
margin that keeps h ≥ 0 over the whole control period, not only at its ends. The QP is built
in one compiled call (:mod:`.fused`) or stage by stage (:mod:`.reference`); when it has no
certified answer, :mod:`.escape` searches the full speed box and :mod:`.fallback` brakes or
relaxes.
"""

from psf_gym.filter.base import (
    BoxConstraint,
    Constraint,
    FilterContext,
    Inequality,
    QPData,
    VariableLayout,
)
from psf_gym.filter.clf import EndEffectorCLF
from psf_gym.filter.constraints import SampleCBF
from psf_gym.filter.limits import JointPositionLimit, NominalSpeedBox, SpeedScale, VelocityLimit
from psf_gym.filter.margin import (
    curvature_at,
    interval_lower_bound,
    joint_support,
    kinematic_bounds,
    margin_coefficients,
    sampled_data_margin,
)
from psf_gym.filter.params import FALLBACKS, TIME_DERIVATIVES
from psf_gym.filter.qp import QPBuilder
from psf_gym.filter.result import FilterResult, FilterStatus
from psf_gym.filter.safety_filter import SafetyFilter
from psf_gym.filter.solvers import SOLVERS, DaqpSolver, OsqpSolver, QPSolver, make_solver

__all__ = [
    "FALLBACKS",
    "SOLVERS",
    "TIME_DERIVATIVES",
    "BoxConstraint",
    "Constraint",
    "DaqpSolver",
    "EndEffectorCLF",
    "FilterContext",
    "FilterResult",
    "FilterStatus",
    "Inequality",
    "JointPositionLimit",
    "NominalSpeedBox",
    "OsqpSolver",
    "QPBuilder",
    "QPData",
    "QPSolver",
    "SafetyFilter",
    "SampleCBF",
    "SpeedScale",
    "VariableLayout",
    "VelocityLimit",
    "curvature_at",
    "interval_lower_bound",
    "joint_support",
    "kinematic_bounds",
    "make_solver",
    "margin_coefficients",
    "sampled_data_margin",
]
