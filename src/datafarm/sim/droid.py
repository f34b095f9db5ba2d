"""DROID's action interface on the simulated station: what a policy sends at 15 Hz and what the robot does.

Every demonstration is executed through this interface, and `datafarm replay` and
`datafarm evaluate` drive it the same way, so a recorded action is exactly the command that
produced the next observation.

Policy side (openpi `examples/droid/main.py`, read at commit 326195c): the policy returns an
action chunk of rows (8,) = 7 joint velocities + 1 gripper position; each row is post-processed
by binarising the gripper at 0.5 (`> 0.5` -> 1, else 0) and clipping to [-1, 1]
(`policy_action`), then sent with `RobotEnv(action_space="joint_velocity",
gripper_action_space="position").step` at DROID_CONTROL_FREQUENCY = 15 Hz, the first
`open_loop_horizon` (default 8) rows of each chunk open loop.

Robot side (DROID, `droid/robot_env.py`, `droid/franka/robot.py: create_action_dict`,
`droid/robot_ik/robot_ik_solver.py: joint_velocity_to_delta`, read at droid-dataset/droid
commits 0c45dae, 75aa4f4 and 3a26900):

* `RobotEnv.step` asserts that a velocity action lies in [-1, 1];
* a joint velocity v (7,) becomes a joint delta: if max_j |v_j| > 1 the whole vector is divided
  by it (its direction kept), then delta = 0.2 v rad (`max_joint_delta`, the same for every
  joint; `joint_velocity_to_delta`);
* the new joint-position target is the *measured* joint position plus that delta
  (`robot_state["joint_positions"]`), sent with `update_desired_joint_positions` to the
  impedance controller (`datafarm.sim.control`), which tracks it until the next command;
* the gripper position command is clipped to [0, 1] (0 open, 1 closed) and sent to the gripper.

DROID's trajectory writer stores that command (`create_action_dict`: `joint_velocity` is the
action, `joint_position` the target), not the motion the arm achieved; so do we
(`datafarm.sim.recorder`).

`run_frames` is the control loop: at every frame it records the observation, asks the policy
for an action, records the action and applies it for one control period (the physics steps
up to the next frame: frame k is observed at physics step `frame_step(k)`, the step nearest
k / 15 s; with a 2 ms step the periods are 33 or 34 steps).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from datafarm.errors import InputError
from datafarm.rates import F_HZ
from datafarm.sim.control import Controller, ImpedanceGains
from datafarm.sim.station import Station

MAX_JOINT_DELTA = 0.2  # rad per control period for a joint-velocity action of 1 (robot_ik_solver.py)
GRIPPER_THRESHOLD = 0.5  # openpi's DROID client binarises the gripper action here
ACTION_DIM = 8


def joint_velocity_to_delta(v: np.ndarray) -> np.ndarray:
    """DROID's joint delta (..., 7) rad for joint-velocity actions v (..., 7): v scaled down by
    max |v| where that exceeds 1 (direction kept), times 0.2."""
    v = np.asarray(v, dtype=float)
    peak = np.max(np.abs(v), axis=-1, keepdims=True)  # (..., 1)
    return MAX_JOINT_DELTA * v / np.maximum(peak, 1.0)


def joint_delta_to_velocity(delta: np.ndarray) -> np.ndarray:
    """The joint-velocity action (..., 7) that commands joint delta (..., 7) rad: delta / 0.2,
    scaled down by its largest entry where that exceeds 1 (so `joint_velocity_to_delta` of it is
    the delta, or the longest delta in its direction that one action can command)."""
    v = np.asarray(delta, dtype=float) / MAX_JOINT_DELTA
    peak = np.max(np.abs(v), axis=-1, keepdims=True)  # (..., 1)
    return v / np.maximum(peak, 1.0)


def binarize_gripper(g: np.ndarray | float) -> np.ndarray:
    """openpi's DROID client: gripper action 1 (closed) where g > 0.5, else 0 (open)."""
    return (np.asarray(g, dtype=float) > GRIPPER_THRESHOLD).astype(float)


def policy_action(raw: np.ndarray) -> np.ndarray:
    """One row (8,) of a policy's action chunk post-processed as openpi's DROID client does:
    gripper binarised at 0.5, everything clipped to [-1, 1]."""
    a = check_action(raw, "policy action", bounded=False).copy()
    a[7] = binarize_gripper(a[7])
    return np.clip(a, -1.0, 1.0)


def check_action(action: np.ndarray, where: str = "action", bounded: bool = True) -> np.ndarray:
    """The action as a float array (8,); InputError if its shape is wrong, it is not finite, or
    (bounded) a joint velocity lies outside [-1, 1] (DROID's `RobotEnv.step` asserts it)."""
    a = np.asarray(action, dtype=float)
    if a.shape != (ACTION_DIM,):
        raise InputError(f"{where}: expected 8 values (7 joint velocities + gripper), got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise InputError(f"{where}: entry {bad[0]} is not finite")
    if bounded and np.max(np.abs(a[:7])) > 1.0 + 1e-6:
        j = int(np.argmax(np.abs(a[:7])))
        raise InputError(f"{where}: joint velocity {j + 1} is {a[j]:.4f}, outside [-1, 1]")
    return a


def frame_step(k: int, dt: float, fps: float = F_HZ) -> int:
    """The physics step (counted from the recording's start) at which frame k is observed: the
    one nearest k / fps."""
    return round(k / (fps * dt))


class DroidRobot:
    """The robot side of DROID's `RobotEnv` on a station: each `command` re-bases a joint target
    on the measured configuration; `step` runs the impedance controller toward it."""

    def __init__(self, station: Station, gains: ImpedanceGains | None = None) -> None:
        self.station = station
        self.controller = Controller(station, gains)
        self.target = station.arm_q()

    def command(self, action: np.ndarray) -> None:
        """Apply a joint-velocity + gripper-position action (8,) as DROID's robot does."""
        a = check_action(action)
        self.set_target(self.station.arm_q() + joint_velocity_to_delta(a[:7]), float(a[7]))

    def set_target(self, q_target: np.ndarray, gripper: float) -> None:
        """Set the joint target (7,) and the gripper position command (clipped to [0, 1]) directly."""
        self.target = np.asarray(q_target, dtype=float)
        self.controller.gripper_command = float(np.clip(gripper, 0.0, 1.0))

    def step(self, n: int = 1) -> None:
        """`n` physics steps toward the current target."""
        self.controller.step(self.target, None, n)


class FrameRecorder(Protocol):
    """What `run_frames` records into (`datafarm.sim.recorder.Recorder`)."""

    def capture(self, sim_time: float) -> None: ...

    def record_action(self, action: np.ndarray) -> None: ...


Policy = Callable[[int], np.ndarray]  # frame index -> action (8,); reads the station's state itself
Monitor = Callable[[int], bool]  # called after every physics step with its index; True stops the run


def run_frames(
    robot: DroidRobot,
    recorder: FrameRecorder,
    policy: Policy,
    num_frames: int,
    monitor: Monitor | None = None,
    apply: Callable[[np.ndarray], None] | None = None,
    fps: float = F_HZ,
) -> int:
    """Run `num_frames` control periods (see the module docstring); returns the frames recorded.

    apply: how an action reaches the robot (default `robot.command`, DROID's convention).
    The recording starts at physics step 0; `monitor(i)` runs after physics step i (1-based).
    """
    dt = float(robot.station.model.opt.timestep)
    send = robot.command if apply is None else apply
    for k in range(num_frames):
        start, end = frame_step(k, dt, fps), frame_step(k + 1, dt, fps)
        recorder.capture(start * dt)
        action = np.asarray(policy(k), dtype=float)
        recorder.record_action(action)
        send(action)
        if monitor is None:  # the frame's steps in one call: the same steps, the target checked once
            if end > start:
                robot.step(end - start)
            continue
        for i in range(start + 1, end + 1):
            robot.step()
            if monitor(i):
                return k + 1
    return num_frames
