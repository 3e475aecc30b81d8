"""robosuite's UR5e as an obstacle arm: asset loading without robosuite, and its speed bound."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym.integrations.robosuite._compat import robosuite_root

try:
    robosuite_root()
except ImportError:
    pytest.skip("robosuite extra not installed", allow_module_level=True)

import mujoco

from psf_gym.errors import InvalidInputError
from psf_gym.integrations.ur5e import ur5e_geometry, ur5e_spec, ur5e_speed_bound

pytestmark = pytest.mark.robosuite
GEOMETRY = ur5e_geometry()
MODEL = ur5e_spec().compile()


def test_spec_holds_only_collision_geometry_and_imports_no_robosuite():
    assert MODEL.njnt == 6 and MODEL.nu == 0 and MODEL.ncam == 0
    assert MODEL.ngeom >= 7
    assert np.all((MODEL.geom_contype != 0) | (MODEL.geom_conaffinity != 0))
    code = ("import sys; from psf_gym.integrations.ur5e import ur5e_spec; ur5e_spec().compile();"
            "assert 'robosuite' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_spec_attaches_to_a_scene_like_the_obstacle_arm():
    scene = mujoco.MjSpec()
    mount = scene.worldbody.add_body(name="arm_mount", pos=[1.1, 0, 0])
    mount.add_frame().attach_body(ur5e_spec().body("base"), "obstacle_arm_", "")
    m = scene.compile()
    assert m.njnt == 6 and m.joint(0).name == "obstacle_arm_shoulder_pan_joint"


def _vertices(model, data):
    pts = []
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mid = model.geom_dataid[g]
        adr, num = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        v = model.mesh_vert[adr:adr + num]
        pts.append(v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.concatenate(pts)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_every_point_moves_no_faster_than_the_bound(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, 6)
    qdot = rng.uniform(-1.0, 1.0, 6)
    data = mujoco.MjData(MODEL)
    h = 1e-6
    pts = []
    for sign in (-1.0, 1.0):
        data.qpos[:] = q + sign * h * qdot
        mujoco.mj_kinematics(MODEL, data)
        pts.append(_vertices(MODEL, data))
    speed = np.linalg.norm(pts[1] - pts[0], axis=1) / (2 * h)
    assert speed.max() <= ur5e_speed_bound(GEOMETRY, qdot) + 1e-6
    data.qpos[:] = q
    mujoco.mj_kinematics(MODEL, data)
    assert np.linalg.norm(_vertices(MODEL, data), axis=1).max() <= GEOMETRY.extent + 1e-9


def test_speed_bound_rejects_bad_rates():
    with pytest.raises(InvalidInputError):
        ur5e_speed_bound(GEOMETRY, np.ones(5))
    with pytest.raises(InvalidInputError):
        ur5e_speed_bound(GEOMETRY, [np.nan] * 6)
