"""Locating and importing the optional robosuite extra, with clear errors when it is absent.

robosuite 1.5.2 works with MuJoCo <= 3.9.0 only (with 3.10+ ``MjData.qM`` is gone and
``get_joint_qpos_addr`` asserts), so the import is checked against the MuJoCo version.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from psf_gym.errors import PSFError

#: Newest MuJoCo release robosuite 1.5.2 runs on.
MAX_MUJOCO = (3, 9, 0)
INSTALL_HINT = ("pip install -e '.[robosuite]' && pip install --no-deps robosuite==1.5.2 "
                "(the extra pins mujoco<=3.9.0; see the README)")


class RobosuiteUnavailableError(PSFError, ImportError):
    """robosuite is not installed, or the installed MuJoCo is too new for it."""


def robosuite_root() -> Path:
    """Folder of the installed robosuite package, found without importing it.

    Raises:
        RobosuiteUnavailableError: If robosuite is not installed.
    """
    spec = importlib.util.find_spec("robosuite")
    if spec is None or spec.origin is None:
        raise RobosuiteUnavailableError(f"robosuite is not installed; {INSTALL_HINT}")
    return Path(spec.origin).parent


def mujoco_version() -> tuple[int, ...]:
    """Installed MuJoCo version as a tuple of ints."""
    import mujoco

    return tuple(int(p) for p in mujoco.__version__.split(".")[:3] if p.isdigit())


def import_robosuite():
    """Import robosuite after checking that the installed MuJoCo supports it.

    Raises:
        RobosuiteUnavailableError: If robosuite is missing or MuJoCo is newer than 3.9.0.
    """
    robosuite_root()
    version = mujoco_version()
    if version > MAX_MUJOCO:
        raise RobosuiteUnavailableError(
            f"robosuite 1.5.2 needs mujoco <= 3.9.0, found {'.'.join(map(str, version))}; "
            f"{INSTALL_HINT} in a separate environment"
        )
    import robosuite

    return robosuite


def gym_wrapper_class() -> type:
    """robosuite's own ``robosuite.wrappers.GymWrapper`` class.

    ``robosuite.wrappers/__init__`` imports every wrapper, and ``DemoSamplerWrapper`` needs
    ``h5py``, which robosuite does not declare; without h5py the package is set up from its
    folder without running that ``__init__``, and ``gym_wrapper`` (which needs no h5py) is
    imported from it.
    """
    import_robosuite()
    try:
        from robosuite.wrappers import GymWrapper
    except ModuleNotFoundError as exc:
        if exc.name != "h5py":
            raise
        import importlib
        import sys
        import types

        # A failed package import leaves no entry behind; install a bare package object.
        pkg = types.ModuleType("robosuite.wrappers")
        pkg.__path__ = [str(robosuite_root() / "wrappers")]
        sys.modules["robosuite.wrappers"] = pkg
        pkg.Wrapper = importlib.import_module("robosuite.wrappers.wrapper").Wrapper
        GymWrapper = importlib.import_module("robosuite.wrappers.gym_wrapper").GymWrapper
        pkg.GymWrapper = GymWrapper
    return GymWrapper
