"""psf-gym: robot manipulation learning under guaranteed full-body safety.

The core turns occupancy into one smooth Poisson Safety Function ``h`` and filters a
manipulator's joint velocities so that every sample of its surface keeps ``h > 0``.
Heavy submodules are imported lazily so that ``import psf_gym`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from psf_gym.errors import (
    EmptyFreeSpaceError,
    FilterError,
    GridError,
    InvalidInputError,
    InvalidParameterError,
    PSFError,
    RobotModelError,
    SolverError,
    UnknownOptionError,
)

__version__ = "0.1.0"

_LAZY = {
    "VoxelGrid": "psf_gym.grid",
    "SafetyFunction": "psf_gym.field",
    "FieldQuery": "psf_gym.field",
    "buffer": "psf_gym.buffer",
    "discretization_margin": "psf_gym.buffer",
    "geometry": "psf_gym.geometry",
    "poisson": "psf_gym.poisson",
    "robot": "psf_gym.robot",
    "filter": "psf_gym.filter",
}

__all__ = [
    "EmptyFreeSpaceError",
    "FieldQuery",
    "FilterError",
    "GridError",
    "InvalidInputError",
    "InvalidParameterError",
    "PSFError",
    "RobotModelError",
    "SafetyFunction",
    "SolverError",
    "UnknownOptionError",
    "VoxelGrid",
    "__version__",
    "buffer",
    "discretization_margin",
]

if TYPE_CHECKING:  # pragma: no cover
    from psf_gym.buffer import buffer, discretization_margin
    from psf_gym.field import FieldQuery, SafetyFunction
    from psf_gym.grid import VoxelGrid


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'psf_gym' has no attribute {name!r}")
    mod = importlib.import_module(module)
    value = mod if module == f"psf_gym.{name}" and not hasattr(mod, name) else getattr(mod, name)
    globals()[name] = value
    return value
