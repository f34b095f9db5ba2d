"""The robot: Panda + Robotiq 2F-85 model, limits, kinematics, IK and collision spheres."""

from datafarm.robot.limits import HOME, LIMITS, JointLimits
from datafarm.robot.model import (
    ARM_JOINTS,
    BASE_BODY,
    TCP_SITE,
    mj_model,
    robot_spec,
)

__all__ = [
    "ARM_JOINTS",
    "BASE_BODY",
    "HOME",
    "LIMITS",
    "TCP_SITE",
    "JointLimits",
    "mj_model",
    "robot_spec",
]
