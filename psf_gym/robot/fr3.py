"""The Franka Research 3 with the Franka hand, fingers held open, as a `RobotModel`.

Kinematics and collision geometry come from the same (patched) fr3.xml that the MuJoCo
environments load, so every sample point agrees with MuJoCo to rounding (tested < 1e-6 m).
franka_description's fr3.urdf has the same link frames (to 3.5e-8, from menagerie's
rounded quaternions) but different finger collision boxes, so it only contributes the
tighter joint ranges and the velocity limits.
"""

from __future__ import annotations

from functools import lru_cache

from psf_gym.robot.assets import FINGER_JOINTS, fr3_home, fr3_joint_limits, fr3_mjcf_path
from psf_gym.robot.model import RobotModel

#: Finger slide position [m] at which both fingers are locked (fully open, fr3.xml "home").
FINGER_OPENING = 0.04

#: Tool centre point in the hand frame [m] (franka_description's fr3_hand_tcp).
TCP_OFFSET = (0.0, 0.0, 0.1034)


@lru_cache(maxsize=1)
def fr3() -> RobotModel:
    """The FR3 + hand (7 DOF), fingers locked at :data:`FINGER_OPENING` (cached).

    Links are ``fr3_link0`` (the base, not movable) to ``fr3_link7``; the hand and both
    fingers belong to ``fr3_link7``. ``robot.mujoco_collision_geoms[link]`` lists the geom
    names of that link in :func:`psf_gym.robot.fr3_mjcf_string` and
    ``robot.link_bodies[link]`` the MuJoCo bodies; joint names equal fr3.xml's.
    """
    lim = fr3_joint_limits()
    return RobotModel.from_mjcf(
        fr3_mjcf_path(),
        ee_frame="hand",
        ee_offset=TCP_OFFSET,
        fixed_joints=dict.fromkeys(FINGER_JOINTS, FINGER_OPENING),
        q_min=lim.q_min,
        q_max=lim.q_max,
        v_max=lim.v_max,
        q_home=fr3_home(),
        name="fr3",
    )
