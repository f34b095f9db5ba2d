"""The MuJoCo robot model agrees with the Franka datasheet limits and places the TCP between the pads."""

from __future__ import annotations

import mujoco
import numpy as np

from datafarm.robot import ARM_JOINTS, HOME, LIMITS, TCP_SITE
from datafarm.robot.model import TABLE_TOP_Z, arm_qpos_indices


def test_joint_ranges_match_datasheet(robot_model: mujoco.MjModel) -> None:
    ranges = np.array([robot_model.joint(name).range for name in ARM_JOINTS])  # (7, 2)
    np.testing.assert_allclose(ranges[:, 0], LIMITS.q_min, atol=1e-6)
    np.testing.assert_allclose(ranges[:, 1], LIMITS.q_max, atol=1e-6)


def test_home_is_inside_limits_and_above_table(robot_model: mujoco.MjModel) -> None:
    assert np.all(LIMITS.q_min < HOME) and np.all(HOME < LIMITS.q_max)
    data = mujoco.MjData(robot_model)
    data.qpos[arm_qpos_indices(robot_model)] = HOME
    mujoco.mj_forward(robot_model, data)
    p_world_tcp = data.site(TCP_SITE).xpos
    # DROID's reset posture holds the gripper pointing down, ~0.35 m in front of the base.
    assert 0.3 < p_world_tcp[0] < 0.45 and abs(p_world_tcp[1]) < 1e-6
    assert p_world_tcp[2] > TABLE_TOP_Z + 0.2
    z_axis = data.site(TCP_SITE).xmat.reshape(3, 3)[:, 2]
    np.testing.assert_allclose(z_axis, [0.0, 0.0, -1.0], atol=1e-6)


def test_tcp_lies_between_the_finger_pads(robot_model: mujoco.MjModel) -> None:
    data = mujoco.MjData(robot_model)
    data.qpos[arm_qpos_indices(robot_model)] = HOME
    mujoco.mj_forward(robot_model, data)
    p_tcp = data.site(TCP_SITE).xpos
    pads = [data.geom(f"{side}_pad{k}").xpos for side in ("left", "right") for k in (1, 2)]
    centre = np.mean(pads, axis=0)
    assert np.linalg.norm(p_tcp - centre) < 0.01
