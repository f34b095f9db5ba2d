"""DROID's action interface: the velocity-to-delta conversion, the step response of the
controller with Polymetis' gains, and lead-compensated tracking of a plan through 15 Hz commands."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from datafarm.errors import InputError
from datafarm.robot import HOME
from datafarm.sim.control import ImpedanceGains
from datafarm.sim.droid import (
    DroidRobot,
    binarize_gripper,
    check_action,
    frame_step,
    joint_delta_to_velocity,
    joint_velocity_to_delta,
    policy_action,
    run_frames,
)
from datafarm.sim.execute import ExecutionConfig, execute, min_jerk_segment
from datafarm.sim.recorder import Recorder, RecorderConfig
from datafarm.sim.station import Station
from datafarm.sim.tracking import lead_target, period_response
from datafarm.trajectory.plan import TimedPlan

NO_IMAGES = RecorderConfig(images=False)
PERIOD_STEPS = 34  # physics steps of a 15 Hz period starting at frame 0 (33 or 34 at 2 ms)
JOINT_ONLY = ImpedanceGains(kx=(0.0,) * 6, kxd=(0.0,) * 6)


def test_joint_velocity_to_delta_follows_droid() -> None:
    v = np.array([0.5, -0.25, 0.0, 1.0, -1.0, 0.1, 0.0])
    np.testing.assert_allclose(joint_velocity_to_delta(v), 0.2 * v)
    over = np.array([2.0, -1.0, 0.5, 0.0, 0.0, 0.0, 0.0])  # max |v| = 2: the whole vector halves
    np.testing.assert_allclose(joint_velocity_to_delta(over), 0.2 * over / 2.0)
    delta = np.array([0.05, -0.4, 0.1, 0.0, 0.0, 0.0, 0.0])  # beyond one action: direction kept
    v_cmd = joint_delta_to_velocity(delta)
    assert np.abs(v_cmd).max() == pytest.approx(1.0)
    np.testing.assert_allclose(joint_velocity_to_delta(v_cmd), delta / 2.0)
    small = np.array([0.01, -0.02, 0.03, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(joint_velocity_to_delta(joint_delta_to_velocity(small)), small)


def test_policy_side_post_processing_is_openpis() -> None:
    np.testing.assert_array_equal(binarize_gripper(np.array([0.0, 0.5, 0.51, 1.0])), [0, 0, 1, 1])
    raw = np.array([1.5, -2.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.7])
    np.testing.assert_allclose(policy_action(raw), [1.0, -1.0, 0.3, 0.0, 0.0, 0.0, 0.0, 1.0])
    with pytest.raises(InputError, match="outside"):
        check_action(raw)
    with pytest.raises(InputError, match="shape"):
        check_action(np.zeros(7))
    with pytest.raises(InputError, match="entry 3"):
        check_action(np.array([0, 0, 0, np.nan, 0, 0, 0, 0.0]))


def test_command_rebases_on_the_measured_configuration() -> None:
    station = Station()
    robot = DroidRobot(station)
    robot.controller.hold(HOME, 0.1)
    station.data.qpos[station.arm_qpos[0]] += 0.01  # the arm is not where the last target was
    mujoco.mj_forward(station.model, station.data)
    robot.command(np.array([0.5, 0, 0, 0, 0, 0, 0, 1.0]))
    np.testing.assert_allclose(robot.target, station.arm_q() + np.array([0.1, 0, 0, 0, 0, 0, 0]))
    assert robot.controller.gripper_command == 1.0


def _step_share(gains: ImpedanceGains, joint: int) -> tuple[float, float]:
    """(measured, predicted) share of a 0.05 rad step on `joint` that the arm covers in one 15 Hz
    period, from rest at HOME."""
    station = Station()
    robot = DroidRobot(station, gains)
    Kp, Kd = robot.controller.joint_gains()
    response = period_response(robot.controller.arm_inertia(), Kp, Kd, PERIOD_STEPS * 0.002)
    action = np.zeros(8)
    action[joint] = 0.25  # 0.05 rad
    robot.command(action)
    robot.step(PERIOD_STEPS)
    measured = (station.arm_q()[joint] - HOME[joint]) / 0.05
    predicted = (np.eye(7) - response[:7, :7])[joint, joint]
    return float(measured), float(predicted)


@pytest.mark.parametrize(
    ("gains", "expected"),
    [
        # Polymetis' hybrid law, the one DROID starts (start_cartesian_impedance), at HOME.
        (ImpedanceGains(), (0.32, 0.15, 0.28, 0.29, 0.41, 0.40, 0.29)),
        # Kq, Kqd alone (JointImpedanceControl): 5-36 % of the step.
        (JOINT_ONLY, (0.18, 0.05, 0.17, 0.06, 0.36, 0.29, 0.18)),
    ],
)
def test_step_response_of_a_15hz_command(gains: ImpedanceGains, expected: tuple[float, ...]) -> None:
    """The share of a commanded step reached in one period: as documented, and as the linear
    model of the tracker predicts from the cited gains (within 4 % of the step)."""
    for j in range(7):
        measured, predicted = _step_share(gains, j)
        assert measured == pytest.approx(expected[j], abs=0.01), f"joint {j + 1}"
        assert measured == pytest.approx(predicted, abs=0.04 * max(measured, 0.1)), f"joint {j + 1}"


def test_hybrid_gains_are_the_jacobian_product() -> None:
    """Kp = Kq + J^T Kx J with J the flange Jacobian: checked against finite differences of the
    flange position (the translational rows)."""
    station = Station()
    robot = DroidRobot(station)
    J = robot.controller.flange_jacobian()  # (6, 7)
    flange = station.model.body("attachment").id
    p0 = station.data.xpos[flange].copy()
    eps = 1e-6
    for j in range(7):
        q = HOME.copy()
        q[j] += eps
        station.reset(q)
        np.testing.assert_allclose((station.data.xpos[flange] - p0) / eps, J[:3, j], atol=1e-5)
    station.reset(HOME)
    Kp, _ = robot.controller.joint_gains()
    assert np.all(np.linalg.eigvalsh(Kp) > 0.0) and np.allclose(Kp, Kp.T)
    assert Kp[0, 0] > 100.0  # the Cartesian part dominates the shoulder (Kq alone: 40)


def _naive_frame_error(plan: TimedPlan) -> float:
    """Max frame error when each command is the plan's position at the next frame (no lead)."""
    station = Station()
    robot = DroidRobot(station)
    dt = station.model.opt.timestep
    seg = plan.steps[0]
    frames = int(seg.duration * 15) + 1
    errors = []
    with Recorder(station, config=NO_IMAGES) as rec:

        def policy(k: int) -> np.ndarray:
            q_now, _, _ = seg.reference(np.array([frame_step(k, dt) * dt]))  # type: ignore[union-attr]
            errors.append(np.abs(station.arm_q() - q_now[0]).max())
            q_next, _, _ = seg.reference(np.array([frame_step(k + 1, dt) * dt]))  # type: ignore[union-attr]
            v = joint_delta_to_velocity(q_next[0] - station.arm_q())
            return np.concatenate([v, [0.0]])

        run_frames(robot, rec, policy, frames)
    return float(max(errors))


def test_lead_compensation_tracks_where_the_naive_command_lags() -> None:
    q1 = HOME + np.array([0.25, 0.15, -0.2, 0.25, 0.2, -0.15, 0.4])
    plan = TimedPlan((min_jerk_segment(HOME, q1, 1.0, "out"), min_jerk_segment(q1, HOME, 1.0, "back")))
    result = execute(Station(), plan, config=ExecutionConfig(final_hold=0.0), recorder=NO_IMAGES)
    assert result.ok, result.failure
    lead = float(result.tracking.frame_max.max())
    naive = _naive_frame_error(plan)
    assert lead < 2e-3 and naive > 20 * lead, (lead, naive)


def test_lead_target_hits_the_predicted_state() -> None:
    """With zero velocity weight the chosen target carries the linear model exactly to q_next."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(7, 7))
    M = A @ A.T + 7 * np.eye(7)
    Kp, Kd = np.diag(rng.uniform(50, 300, 7)), np.diag(rng.uniform(5, 30, 7))
    T = 1 / 15
    response = period_response(M, Kp, Kd, T)
    q0, v0, q_next = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7)
    x_d = lead_target(q0, v0, q_next, np.zeros(7), response, T, 0.0)
    s_end = response @ np.concatenate([q0 - x_d, v0])
    np.testing.assert_allclose(s_end[:7] + x_d, q_next, atol=1e-9)
