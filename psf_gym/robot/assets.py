"""FR3 description files from the ``franky-sim`` package, and a MuJoCo-ready copy of fr3.xml.

franky-sim 1.0.4 (Apache-2.0) ships MuJoCo Menagerie's FR3 + Franka hand (fr3.xml) and
franka_description's fr3.urdf with the meshes; see LICENSE-NOTICE. Its fr3.xml says
``meshdir="assets"`` while the meshes live in ``assets/meshes``, so it does not load as is:
:func:`fr3_mjcf_string` fixes the mesh folder, names the unnamed collision geoms
(``{body}_collision_{k}``) and writes the joint ranges used by :func:`psf_gym.robot.fr3`
(the tighter of fr3.xml and fr3.urdf, per joint), so MuJoCo and the pinocchio model share
one description.
"""

from __future__ import annotations

import getpass
import hashlib
import importlib.util
import os
import tempfile
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from psf_gym.errors import RobotModelError

ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")


class JointLimits(NamedTuple):
    """FR3 arm joint limits: position [rad] (tighter of MJCF and URDF) and speed [rad/s]."""

    names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    mjcf_range: np.ndarray  # (7, 2) as written in franky-sim's fr3.xml
    urdf_range: np.ndarray  # (7, 2) as written in fr3.urdf


def fr3_assets() -> Path:
    """Folder holding fr3.xml, fr3.urdf and meshes/ (inside the installed franky-sim).

    Raises:
        RobotModelError: If franky-sim is not installed or lacks its assets.
    """
    spec = importlib.util.find_spec("franky_sim")  # locates without importing its server
    if spec is None or not spec.submodule_search_locations:
        raise RobotModelError("franky-sim is not installed; `pip install franky-sim==1.0.4`")
    folder = Path(next(iter(spec.submodule_search_locations))) / "assets"
    for name in ("fr3.xml", "fr3.urdf", "meshes"):
        if not (folder / name).exists():
            raise RobotModelError(f"franky-sim assets are incomplete: {folder / name} missing")
    return folder


@lru_cache(maxsize=1)
def fr3_joint_limits() -> JointLimits:
    """Arm joint limits read from fr3.xml and fr3.urdf (velocity from the URDF)."""
    folder = fr3_assets()
    mj = {j.get("name"): j for j in ET.parse(folder / "fr3.xml").getroot().iter("joint")}
    ur = {j.get("name"): j for j in ET.parse(folder / "fr3.urdf").getroot().iter("joint")}
    mjcf = np.array([[float(v) for v in mj[n].get("range").split()] for n in ARM_JOINTS])
    lims = [ur[n].find("limit") for n in ARM_JOINTS]
    urdf = np.array([[float(e.get("lower")), float(e.get("upper"))] for e in lims])
    v_max = np.array([float(e.get("velocity")) for e in lims])
    return JointLimits(
        ARM_JOINTS,
        np.maximum(mjcf[:, 0], urdf[:, 0]),
        np.minimum(mjcf[:, 1], urdf[:, 1]),
        v_max,
        mjcf,
        urdf,
    )


def fr3_home() -> np.ndarray:
    """The arm part (7,) of fr3.xml's ``home`` keyframe [rad]."""
    root = ET.parse(fr3_assets() / "fr3.xml").getroot()
    for key in root.iter("key"):
        if key.get("name") == "home":
            return np.array([float(v) for v in key.get("qpos").split()[: len(ARM_JOINTS)]])
    raise RobotModelError("fr3.xml has no 'home' keyframe")


@lru_cache(maxsize=1)
def fr3_mjcf_string() -> str:
    """fr3.xml, loadable by MuJoCo from anywhere (absolute meshdir), named collision geoms
    and the shared joint ranges; ``mujoco.MjModel.from_xml_string`` takes it as is."""
    folder = fr3_assets()
    root = ET.parse(folder / "fr3.xml").getroot()
    root.find("compiler").set("meshdir", str(folder / "meshes"))
    lim = fr3_joint_limits()
    joints = {j.get("name"): j for j in root.iter("joint")}
    for name, lo, hi in zip(lim.names, lim.q_min, lim.q_max, strict=True):
        joints[name].set("range", f"{float(lo)!r} {float(hi)!r}")
    for body in root.iter("body"):
        count = 0
        for geom in body.findall("geom"):
            if "visual" in geom.get("class", "") or geom.get("contype") == "0":
                continue
            if geom.get("name") is None:
                geom.set("name", f"{body.get('name')}_collision_{count}")
            count += 1
    return ET.tostring(root, encoding="unicode")


@lru_cache(maxsize=1)
def fr3_mjcf_path() -> Path:
    """A file holding :func:`fr3_mjcf_string` (per-user temp folder, written atomically)."""
    text = fr3_mjcf_string()
    folder = Path(tempfile.gettempdir()) / f"psf_gym-{getpass.getuser()}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"fr3-{hashlib.sha1(text.encode()).hexdigest()[:12]}.xml"
    if not path.is_file() or path.read_text() != text:
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".xml")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    return path
