"""The generic URDF path loads robosuite's Panda (when the robosuite extra is installed)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from psf_gym.robot import RobotModel


def _panda_description() -> Path | None:
    spec = importlib.util.find_spec("robosuite")
    if spec is None or spec.origin is None:
        return None
    root = Path(spec.origin).parent / "models/assets/bullet_data"
    return root if (root / "panda_description/urdf/panda_arm.urdf").exists() else None


@pytest.mark.robosuite
def test_robosuite_panda_urdf_loads_with_consistent_kinematics():
    root = _panda_description()
    if root is None:
        pytest.skip("robosuite extra not installed (pip install -e '.[robosuite]')")
    robot = RobotModel.from_urdf(
        root / "panda_description/urdf/panda_arm.urdf", ee_frame="panda_link8",
        package_dirs=[str(root)],
    )
    assert robot.nq == 7
    samples = robot.sample_surface(0.1)
    assert samples.coverage_radius >= 0.1
    assert not samples.movable[samples.link == 0].any()
    q = np.clip(np.zeros(7), robot.q_min, robot.q_max)
    pos, jac = robot.kinematics(q, samples)
    step = 1e-6
    fd = np.stack([
        (robot.positions(q + step * e, samples) - robot.positions(q - step * e, samples))
        / (2 * step)
        for e in np.eye(7)
    ], axis=-1)
    np.testing.assert_allclose(jac, fd, atol=1e-7)
    np.testing.assert_allclose(pos, robot.positions(q, samples))
