"""Robot side of the core: kinematics of surface points and certified surface sampling.

``fr3()`` is the Franka Research 3 with its hand; ``RobotModel`` loads any serial arm from
a URDF or MJCF file. Nothing here imports MuJoCo.
"""

from psf_gym.robot.assets import (
    fr3_assets,
    fr3_home,
    fr3_joint_limits,
    fr3_mjcf_path,
    fr3_mjcf_string,
)
from psf_gym.robot.fr3 import FINGER_OPENING, TCP_OFFSET, fr3
from psf_gym.robot.model import RobotModel
from psf_gym.robot.sampling import SurfaceSamples

__all__ = [
    "FINGER_OPENING",
    "TCP_OFFSET",
    "RobotModel",
    "SurfaceSamples",
    "fr3",
    "fr3_assets",
    "fr3_home",
    "fr3_joint_limits",
    "fr3_mjcf_path",
    "fr3_mjcf_string",
]
