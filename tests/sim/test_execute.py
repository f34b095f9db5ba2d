"""Executing timed plans in MuJoCo: tracking, 15 Hz recording, a real pick scored by the rubric,
and the execution failures (not grasped, dropped, collision, tracking)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from datafarm.errors import InputError
from datafarm.export.lerobot import IMAGE_KEYS, DatasetSpec, LeRobotWriter
from datafarm.robot import HOME, fk, ik
from datafarm.sim.execute import (
    ExecutionConfig,
    execute,
    min_jerk_segment,
    plan_reference,
)
from datafarm.sim.recorder import RecorderConfig
from datafarm.sim.station import PAD_LENGTH, Station, pad_tip_depth
from datafarm.tasks.objects import ObjectPlacement, PlushToy, get_kind
from datafarm.tasks.rubric import score
from datafarm.tasks.scenes import sample_scene
from datafarm.trajectory.plan import ArmSegment, GripperStep, TimedPlan

NO_IMAGES = RecorderConfig(images=False)
Q_NEAR = HOME + np.array([0.25, 0.15, -0.2, 0.25, 0.2, -0.15, 0.4])
PICK = "pink_plush"
LIFT = 0.12


def _nearest_ik(T_base_tcp: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    q, valid = ik(torch.as_tensor(T_base_tcp, dtype=torch.float64), num=12)
    q, valid = q.numpy(), valid.numpy()
    assert valid.any(), f"no IK solution at {T_base_tcp[:3, 3]}"
    return q[int(np.argmin(np.linalg.norm(q - q_ref, axis=1) + np.where(valid, 0.0, np.inf)))]


def _top_down_grasp(station: Station, name: str) -> np.ndarray:
    """T_world_tcp (4, 4) pinching toy `name` across its body from above (closing axis = its y)."""
    kind = get_kind(name)
    assert isinstance(kind, PlushToy)
    T_obj = station.T_world_object(name)
    y = T_obj[:3, 1] * np.array([1.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    tip = max(0.003, kind.grasp_z - PAD_LENGTH / 2.0)  # pad tips 3 mm or more above the table
    T[:3, 3] = T_obj[:3, 3] + np.array([0.0, 0.0, tip + pad_tip_depth(kind.grasp_width)])
    return T


@pytest.fixture(scope="module")
def plate_station() -> Station:
    return Station(sample_scene("plate", 3).objects)


@pytest.fixture(scope="module")
def pick_configs(plate_station: Station) -> tuple[np.ndarray, np.ndarray]:
    """(q_above, q_grasp) for a top-down grasp of PICK, LIFT above and at the grasp."""
    torch.set_num_threads(1)
    plate_station.reset()
    T_grasp = _top_down_grasp(plate_station, PICK)
    # The grasp or its twin about the approach axis, whichever keeps joint 7 nearer HOME: DROID's
    # interface moves joint 7 at about 1.7 rad/s at most (0.2 rad of command, Polymetis' gains).
    T_twin = T_grasp @ np.diag([-1.0, -1.0, 1.0, 1.0])
    candidates = []
    for T in (T_grasp, T_twin):
        T_above = T.copy()
        T_above[2, 3] += LIFT
        q_above = _nearest_ik(T_above, HOME)
        candidates.append((q_above, _nearest_ik(T, q_above)))
    return min(candidates, key=lambda c: float(np.abs(c[0] - HOME).max()))


def test_short_plan_tracks_and_records_at_15hz() -> None:
    station = Station([ObjectPlacement.on_table("brown_plush", 0.55, 0.30, 0.0)])
    plan = TimedPlan(
        (
            min_jerk_segment(HOME, Q_NEAR, 1.5, "approach"),
            GripperStep(1.0, 0.6, "close"),
            GripperStep(0.0, 0.6, "open"),
            min_jerk_segment(Q_NEAR, HOME, 1.5, "retreat"),
        )
    )
    cfg = ExecutionConfig(final_hold=0.4, early_settle=False)  # the planned settles, whole
    result = execute(station, plan, "wave", "test:ep0", cfg, NO_IMAGES)
    assert result.ok, result.failure
    assert result.tracking_error.shape == (4,) and np.all(result.tracking_error < 0.01)
    assert np.all(result.tracking.frame_median < 1e-3) and np.all(result.tracking.frame_max < 5e-3)
    assert result.saturated_frames == 0 and result.settle_skipped == {}
    # The close goes out at the last frame at or before the approach's end (1.5 s: frame 22,
    # 1.467 s), the open at frame 31 (2.067 s, the last at or before 2.1 s); 4.6 s in all with
    # the hold, so 70 frames, the last frame's command applied for its whole period (to
    # physics step 2333, 4.666 s).
    assert result.sim_seconds == pytest.approx(4.666, abs=1e-9)
    rec = result.recording
    ep = rec.episode
    T = 70
    assert rec.num_frames == T and rec.images is None
    assert ep.joint_position.shape == (T, 7) and ep.gripper_position.shape == (T,)
    assert ep.cartesian_position is not None and ep.cartesian_position.shape == (T, 6)
    assert ep.actions is not None and ep.actions.shape == (T, 8)
    assert ep.joint_position.dtype == np.float64 and ep.instruction == "wave" and ep.source == "test:ep0"
    np.testing.assert_allclose(ep.timestamp, np.arange(T) / 15.0)
    assert np.max(np.abs(rec.sim_time - ep.timestamp)) <= station.model.opt.timestep / 2 + 1e-9
    # The arm went to Q_NEAR and came back.
    np.testing.assert_allclose(ep.joint_position[0], HOME, atol=1e-6)
    np.testing.assert_allclose(ep.joint_position[-1], HOME, atol=2e-3)
    assert np.max(np.abs(ep.joint_position - HOME).max(axis=1)) == pytest.approx(0.4, abs=0.01)
    # Gripper: commanded 0 -> 1 -> 0 at frames 22 and 31; the measured position follows.
    k = np.arange(T)
    np.testing.assert_array_equal(ep.actions[:, 7], ((k >= 22) & (k < 31)) * 1.0)
    np.testing.assert_array_equal(rec.gripper_command, ep.actions[:, 7])
    assert ep.gripper_position[30] > 0.9  # the last frame before the open command
    assert ep.gripper_position[0] < 0.02 and ep.gripper_position[-1] < 0.05
    # Executed motion within the limits, and the record says so.
    assert np.all(result.limits.velocity_ratio < 0.5) and np.all(result.limits.acceleration_ratio < 0.5)
    record = result.record()
    assert set(record) == {
        "q_start",
        "tracking_error",
        "executed_limits",
        "saturated_frames",
        "settle_skipped_s",
    }
    assert len(record["tracking_error"]["frame_median"]) == 7


def test_a_gripper_step_ends_once_the_gripper_has_stopped() -> None:
    """With early_settle (the default) the plan goes on as soon as the gripper has stopped: the
    open goes out right after the fingers have closed and the retreat starts right after they
    have opened, instead of after the planned 0.6 s each; the skipped settle is recorded."""
    plan = TimedPlan(
        (
            min_jerk_segment(HOME, Q_NEAR, 1.5, "approach"),
            GripperStep(1.0, 0.6, "close"),
            GripperStep(0.0, 0.6, "open"),
            min_jerk_segment(Q_NEAR, HOME, 1.5, "retreat"),
        )
    )
    full = execute(Station(), plan, config=ExecutionConfig(early_settle=False), recorder=NO_IMAGES)
    early = execute(Station(), plan, recorder=NO_IMAGES)
    assert full.ok and early.ok, (full.failure, early.failure)
    assert set(early.settle_skipped) == {1, 2}
    assert all(0.1 < s < 0.6 for s in early.settle_skipped.values()), early.settle_skipped
    skipped_frames = sum(early.settle_skipped.values()) * 15
    assert early.recording.num_frames == pytest.approx(full.recording.num_frames - skipped_frames, abs=1.5)
    g, cmd = early.recording.episode.gripper_position, early.recording.gripper_command
    close, open_ = int(np.argmax(cmd > 0.5)), int(np.argmax((cmd < 0.5) & (np.arange(len(cmd)) > 22)))
    assert close == 22 and g[open_] > 0.9 and g[open_ - 1] > 0.9  # closed, and then opened at once
    # The arm starts back within two frames of the gripper's last moving frame.
    q = early.recording.episode.joint_position
    moving = np.flatnonzero(np.abs(np.diff(g)) > 0.01)
    still_after = int(moving[moving > open_].max()) + 1
    first_back = int(np.argmax((np.abs(q - Q_NEAR).max(axis=1) > 1e-3) & (np.arange(len(q)) > open_)))
    assert first_back - still_after <= 2, (still_after, first_back)
    # Both run the whole plan: the arm comes home, within the limits.
    np.testing.assert_allclose(q[-1], HOME, atol=2e-3)
    assert np.all(early.limits.acceleration_ratio < 0.5)
    assert early.record()["settle_skipped_s"] == [early.settle_skipped[1], early.settle_skipped[2]]


def test_actions_are_the_commands_sent() -> None:
    """The recorded action of a frame is the command that moved the arm: target = measured q +
    0.2 v, exactly (float32 values), and it leads the motion it produced (the controller only
    goes part of the way in a period), so it is not the achieved delta of the old labels."""
    station = Station()
    plan = TimedPlan(
        (min_jerk_segment(HOME, Q_NEAR, 1.0, "fast"), min_jerk_segment(Q_NEAR, HOME, 1.0, "back"))
    )
    rec = execute(station, plan, config=ExecutionConfig(final_hold=0.0), recorder=NO_IMAGES).recording
    q, actions = rec.episode.joint_position, rec.episode.actions
    assert actions is not None and np.all(np.abs(actions[:, :7]) <= 1.0)
    np.testing.assert_array_equal(actions, actions.astype(np.float32))  # what a dataset stores
    np.testing.assert_allclose(rec.action_joint_position, q + 0.2 * actions[:, :7], atol=1e-15)
    achieved = np.diff(q, axis=0)  # (T - 1, 7)
    commanded = 0.2 * actions[:-1, :7]
    assert np.abs(commanded - achieved).max() > 0.01  # rad: the command leads by a lot
    assert np.abs(q[1:] - q[-1]).max() > 0.3  # and the arm did move
    # Cartesian pose = forward kinematics of the measured joints (TCP xyz, extrinsic xyz Euler).
    cart = rec.episode.cartesian_position
    assert cart is not None
    T_fk = fk(torch.as_tensor(q.copy())).numpy()  # (T, 4, 4)
    np.testing.assert_allclose(cart[:, :3], T_fk[:, :3, 3], atol=1e-6)
    roll, pitch, yaw = cart[10, 3:]
    Rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    Ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(Rz @ Ry @ Rx, T_fk[10, :3, :3], atol=1e-6)


def test_a_motion_faster_than_the_arm_is_a_limits_failure() -> None:
    """0.4 rad in 0.15 s (peak 5 rad/s, 100 rad/s^2 as planned): the executed motion breaks the
    acceleration limit, which the executor checks on what ran (the tracking check, which would
    stop it first, is loosened)."""
    plan = TimedPlan((min_jerk_segment(HOME, Q_NEAR, 0.15, "dash"), min_jerk_segment(Q_NEAR, HOME, 1.0)))
    result = execute(Station(), plan, config=ExecutionConfig(tracking_error_max=1.0), recorder=NO_IMAGES)
    assert result.failure is not None and result.failure.kind == "limits", result.failure
    assert "limit" in result.failure.message and result.failure.step == 0
    assert result.limits.acceleration_ratio.max() > 1.0


def test_recording_with_images_writes_a_lerobot_episode(tmp_path: Path) -> None:
    station = Station([ObjectPlacement.on_table("banana", 0.5, 0.0, 0.3)])
    plan = TimedPlan((min_jerk_segment(HOME, Q_NEAR, 0.6, "approach"),))
    result = execute(station, plan, "look", "test:img", ExecutionConfig(final_hold=0.0))
    rec = result.recording
    assert rec.images is not None and set(rec.images) == set(IMAGE_KEYS)
    for key, img in rec.images.items():
        assert img.shape == (rec.num_frames, 180, 320, 3) and img.dtype == np.uint8, key
        assert img.std() > 5.0, f"{key} looks blank"
    wrist = rec.images["wrist_image_left"]
    assert np.abs(wrist[0].astype(int) - wrist[-1].astype(int)).mean() > 2.0, "the wrist view moved"
    assert 0.0 < result.render_seconds < result.capture_seconds < result.wall_seconds
    writer = LeRobotWriter(tmp_path / "ds", DatasetSpec(image_keys=IMAGE_KEYS, cartesian=True))
    writer.add_episode(rec.episode, rec.images)
    table = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "episode_000000.parquet")
    assert table.num_rows == rec.num_frames == 10
    assert {"exterior_image_1_left", "wrist_image_left", "actions", "cartesian_position"} <= set(
        table.column_names
    )


def _pick_plan(
    q_above: np.ndarray, q_grasp: np.ndarray, close_holding: str | None, lift_holding: str | None
) -> TimedPlan:
    return TimedPlan(
        (
            min_jerk_segment(HOME, q_above, 2.0, "approach"),
            min_jerk_segment(q_above, q_grasp, 1.2, "approach"),
            GripperStep(1.0, 0.8, "close", holding=close_holding),
            min_jerk_segment(q_grasp, q_above, 1.5, "lift", holding=lift_holding),
        )
    )


def test_scripted_pick_lifts_the_toy(
    plate_station: Station, pick_configs: tuple[np.ndarray, np.ndarray]
) -> None:
    q_above, q_grasp = pick_configs
    result = execute(plate_station, _pick_plan(q_above, q_grasp, PICK, PICK), "pick", recorder=NO_IMAGES)
    assert result.ok, result.failure
    tr = result.recording.trace
    i = tr.index(PICK)
    rise = tr.lowest_z[-1, i] - tr.lowest_z[0, i]
    assert rise == pytest.approx(LIFT, abs=0.025), "the toy rose with the gripper"
    assert tr.held[-1, i] and not tr.held[0, i] and not tr.on_table[-1, i]
    assert result.recording.episode.gripper_position[-1] < 0.95, "the fingers stopped on the toy"
    subgoals = score("plate", tr).subgoals
    assert subgoals["pink_toy_lifted"]
    assert not subgoals["blue_toy_lifted"] and not subgoals["brown_toy_lifted"]
    assert not subgoals["pink_toy_on_plate"]


def test_closing_on_nothing_is_detected(
    plate_station: Station, pick_configs: tuple[np.ndarray, np.ndarray]
) -> None:
    q_above, _ = pick_configs
    # Close LIFT above the toy, expecting to hold it.
    plan = TimedPlan(
        (min_jerk_segment(HOME, q_above, 2.0, "approach"), GripperStep(1.0, 0.8, "close", holding=PICK))
    )
    result = execute(plate_station, plan, recorder=NO_IMAGES)
    assert result.failure is not None and result.failure.kind == "not_grasped"
    assert result.failure.reason.startswith("execution failure: not_grasped: pink_plush")
    assert result.failure.step == 1
    assert result.recording.episode.gripper_position[-1] > 0.95, "the fingers closed all the way"


def test_lifting_an_object_that_is_not_held_is_a_drop(
    plate_station: Station, pick_configs: tuple[np.ndarray, np.ndarray]
) -> None:
    q_above, q_grasp = pick_configs
    # The grasp pose 6 cm to the side of the toy: the fingers close on air, then the lift expects the toy.
    T_miss = fk(torch.as_tensor(q_grasp)).numpy()
    T_miss[:3, 3] += np.array([0.0, 0.0, 0.06])
    q_miss = _nearest_ik(T_miss, q_grasp)
    plan = TimedPlan(
        (
            min_jerk_segment(HOME, q_above, 2.0, "approach"),
            min_jerk_segment(q_above, q_miss, 1.0, "approach"),
            GripperStep(1.0, 0.8, "close"),
            min_jerk_segment(q_miss, q_above, 1.0, "lift", holding=PICK),
        )
    )
    result = execute(plate_station, plan, recorder=NO_IMAGES)
    assert result.failure is not None and result.failure.kind == "dropped", result.failure
    assert result.failure.step == 3 and "pink_plush is no longer in the gripper" in result.failure.reason
    assert result.failure.time < 3.8 + 0.1, "detected at the start of the lift (t = 3.8 s)"


def test_pushing_into_the_table_is_a_collision(pick_configs: tuple[np.ndarray, np.ndarray]) -> None:
    station = Station()
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.5, -0.1, 0.10]
    q_above = _nearest_ik(T, HOME)
    T[2, 3] = -0.03  # the TCP 3 cm below the table top: the pads hit the table
    q_below = _nearest_ik(T, q_above)
    plan = TimedPlan(
        (min_jerk_segment(HOME, q_above, 1.5, "approach"), min_jerk_segment(q_above, q_below, 1.5, "place"))
    )
    result = execute(station, plan, recorder=NO_IMAGES)
    assert result.failure is not None and result.failure.kind == "collision", result.failure
    assert "table" in result.failure.message and result.failure.step == 1
    # A tight tracking threshold turns the same plan's first segment into a tracking failure.
    tight = execute(station, plan, config=ExecutionConfig(tracking_error_max=1e-4), recorder=NO_IMAGES)
    assert tight.failure is not None and tight.failure.kind == "tracking" and tight.failure.step == 0


def test_plan_validation() -> None:
    seg = min_jerk_segment(HOME, Q_NEAR, 1.0)
    with pytest.raises(InputError, match=r"starts 0\.4000 rad from the end of step 0"):
        TimedPlan((seg, GripperStep(1.0), min_jerk_segment(HOME, Q_NEAR, 1.0, "again")))
    with pytest.raises(InputError, match="at least one ArmSegment"):
        TimedPlan((GripperStep(1.0),))
    with pytest.raises(InputError, match="t must start at 0"):
        ArmSegment(np.array([0.1, 0.5]), np.stack([HOME, HOME]))
    bad = np.stack([HOME, HOME])
    bad[1, 3] = 0.5
    with pytest.raises(InputError, match=r"q\[1, joint 4\]"):
        ArmSegment(np.array([0.0, 0.5]), bad)
    with pytest.raises(InputError, match="position must be in"):
        GripperStep(1.5)
    with pytest.raises(InputError, match="'ghost', not an object"):
        execute(
            Station(), TimedPlan((ArmSegment(np.array([0.0, 0.5]), np.stack([HOME, HOME]), holding="ghost"),))
        )
    # The Hermite reference passes through the knots with the given velocities.
    q, qd, _ = seg.reference(seg.t[[0, 50, -1]])
    np.testing.assert_allclose(q, seg.q[[0, 50, -1]], atol=1e-12)
    assert seg.qd is not None
    np.testing.assert_allclose(qd, seg.qd[[0, 50, -1]], atol=1e-9)
    # Without velocities they are finite differences: two knots give the straight line.
    line = ArmSegment(np.array([0.0, 2.0]), np.stack([HOME, Q_NEAR]))
    q_mid, qd_mid, qdd_mid = line.reference(np.array([1.0, 5.0]))
    np.testing.assert_allclose(qdd_mid, 0.0, atol=1e-12)  # a straight line at constant speed; clamped
    np.testing.assert_allclose(q_mid[0], (HOME + Q_NEAR) / 2, atol=1e-12)
    np.testing.assert_allclose(q_mid[1], Q_NEAR, atol=1e-12)  # clamped to the end
    np.testing.assert_allclose(qd_mid[0], (Q_NEAR - HOME) / 2, atol=1e-12)


@pytest.mark.parametrize(
    ("duration", "lead", "frame"),
    [(1.49, 0.0, 22), (1.5, 0.0, 22), (1.51, 0.0, 22), (1.55, 0.0, 23), (1.57, 0.0, 23), (1.55, 1 / 15, 22)],
)
def test_a_gripper_command_goes_out_at_the_last_frame_at_or_before_its_step(
    duration: float, lead: float, frame: int
) -> None:
    """Actions change only at frames (1/15 s): a gripper step starting at `duration` s goes out
    at the last frame at or before `lead` s ahead of it (frame 22 at 1.467 s, 23 at 1.533 s),
    so the fingers start while the arm still moves into the event; the plan's timing is kept."""
    plan = TimedPlan((min_jerk_segment(HOME, Q_NEAR, duration), GripperStep(1.0, 0.6)))
    ref = plan_reference(plan, 0.002, final_hold=0.0, gripper_lead=lead)
    first_closed = int(np.argmax(ref.gripper > 0.5))
    assert first_closed == round(frame / 15 / 0.002)
    assert ref.step_end[0] == math.ceil(duration / 0.002 - 1e-9)  # the arm segment, unchanged
    assert ref.step_end[1] - ref.step_end[0] == 300  # the settle, whole
    assert ref.num_frames == math.floor(ref.step_end[1] * 0.002 * 15 + 1e-9) + 1
