"""The robot: Panda + Robotiq 2F-85 model, limits, kinematics, IK and collision spheres."""

from datafarm.robot.ik import IKConfig, ik
from datafarm.robot.kinematics import LINK_BODIES, fk, fk_links, jacobian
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
    "LINK_BODIES",
    "TCP_SITE",
    "IKConfig",
    "JointLimits",
    "fk",
    "fk_links",
    "ik",
    "jacobian",
    "mj_model",
    "robot_spec",
]
