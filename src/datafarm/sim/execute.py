"""Executing a timed plan in MuJoCo through DROID's action interface, recording at 15 Hz, checking it.

A `TimedPlan` (`datafarm.trajectory.plan`: arm segments and gripper steps) is what a planner
hands the executor. `min_jerk_segment` builds a rest-to-rest `ArmSegment` between two
configurations.

`execute` lays the plan out at the physics rate (`plan_reference`: the reference position,
velocity and gripper command at every 2 ms step; a gripper command goes out at the last frame at
or before the start of its step, since actions change only at frames, so that the fingers start
while the arm still moves into the event at the plan's boundary speed), resets the station
to the plan's start and holds still for `preroll` seconds (objects settle, not recorded). Then it
drives the robot exactly as a policy would (`datafarm.sim.droid.run_frames`): at every 1/15 s
frame it records the observation, chooses the joint-velocity action whose target the
impedance controller carries to the plan's next frame (`datafarm.sim.tracking.lead_target`),
rounds it to float32 (the dataset's precision, so the label is bit for bit what was sent),
records it and applies it for one control period. It runs on for `final_hold` seconds after
the plan (recorded, so that placed objects come to rest before the rubric reads the last frame).
The recorded action of a frame is the command sent at that frame, the last frame's included.

A gripper step ends as soon as the gripper has stopped (`ExecutionConfig.early_settle`: its
measured speed under `gripper_still`, at least one control period after its command; at most
the step's `settle`), and the plan goes on from there, as a teleoperator lifts once the fingers
have closed: the rest of the settle is skipped (`_Clock`), so the arm does not stand still
through gripper events. Measured on plate datafarm seed 0 (v_grip 0.077 rad/s): the 2F-85
closes on a plush within one frame and opens in about six, and with the whole settle held the
speeds at the frame after each event were 0.001-0.013 rad/s.

While it runs it checks for execution failures and stops at the first one:

* `limits`: a measured joint position outside the joint range (physics rate), a measured joint
  velocity over the Franka's limit (physics rate), or a joint acceleration over its limit,
  measured as the change of the measured velocity over a control period. Within a period the
  held target and the contacts of a grasp give the arm torque transients that the torque
  limits bound (their peak acceleration is recorded, `ExecutedLimits.peak_acceleration_ratio`);
  the datasheet's acceleration limits are for the motion itself, which is what the recorded data
  shows a policy;
* `tracking`: some joint is more than `tracking_error_max` from the reference;
* `collision`: a contact of the robot with the table or the floor pushes harder than
  `table_force_max`, or one of an arm link or the gripper base with a task object harder than
  `object_force_max` (the finger pads and finger links touching objects is grasping, not a
  collision; the higher object threshold lets a plush toy squash against the palm of a grasp,
  which pushes with ~15 N);
* `dropped`: the object a segment expects in the gripper has not been between both pads for
  `drop_checks` consecutive checks;
* `not_grasped`: after a `GripperStep` with `holding`, that object is not between both pads.

The tracking, collision and drop checks run every `check_every` physics steps. The tracking
error of the recorded frames (max and median per joint) is part of the result (`TrackingStats`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from datafarm.errors import ConfigError, InputError
from datafarm.rates import F_HZ
from datafarm.robot.limits import LIMITS
from datafarm.sim.control import ImpedanceGains, gripper_speed, min_jerk
from datafarm.sim.droid import DroidRobot, frame_step, joint_delta_to_velocity, run_frames
from datafarm.sim.recorder import (
    ARM,
    FLOOR,
    GRIPPER_BASE,
    ROBOT_CODES,
    TABLE,
    ContactIndex,
    Recorder,
    RecorderConfig,
    Recording,
    contact_owners,
    frame_relations,
)
from datafarm.sim.station import Station
from datafarm.sim.tracking import check_velocity_weight, lead_target, period_response
from datafarm.trajectory.plan import LIMIT_TOL, ArmSegment, GripperStep, TimedPlan


def min_jerk_segment(
    q0: np.ndarray, q1: np.ndarray, duration: float, label: str = "move", holding: str | None = None,
    rate: float = 100.0,
) -> ArmSegment:  # fmt: skip
    """A rest-to-rest straight joint-space segment q0 -> q1 (7,) with a minimum-jerk time law,
    sampled at `rate` Hz (positions and exact velocities)."""
    if not duration > 0.0 or not rate > 0.0:
        raise InputError(f"min_jerk_segment {label!r}: duration and rate must be > 0")
    n = max(2, int(np.ceil(duration * rate)) + 1)
    t = np.linspace(0.0, duration, n)  # (K,)
    u = t / duration
    s, ds_du, _ = min_jerk(u)
    ds = ds_du / duration
    dq = np.asarray(q1, dtype=float) - np.asarray(q0, dtype=float)
    return ArmSegment(t, q0 + s[:, None] * dq, label, holding, ds[:, None] * dq)


@dataclass(frozen=True)
class ExecutionConfig:
    """Executor settings (seconds, radians, newtons). gains: the robot's impedance controller
    (Polymetis' defaults). velocity_weight: how much the command choice weighs the plan's
    velocity at the next frame against its position; correction: the share of the arm's
    deviation from the plan that one command corrects (both `datafarm.sim.tracking`).
    gripper_lead: a gripper command goes out at the last frame at or before this long ahead of
    its step's start (0: at or before the start; measured on plate datafarm seed 0, median speed
    into the events 0.034 rad/s for the nearest frame, 0.066 for 0, 0.11 for one frame ahead,
    against v_grip 0.077). early_settle / gripper_still: a gripper step ends once the gripper's
    speed is under gripper_still (1/s of its travel; 0.15 = 0.01 per 15 Hz frame, the gripper
    events' threshold) (module docstring)."""

    preroll: float = 0.5
    final_hold: float = 0.4
    tracking_error_max: float = 0.05
    table_force_max: float = 25.0
    object_force_max: float = 40.0
    check_every: int = 5
    drop_checks: int = 3
    reset: bool = True
    gains: ImpedanceGains = field(default_factory=ImpedanceGains)
    velocity_weight: float = 0.1
    correction: float = 0.7
    gripper_lead: float = 0.0
    early_settle: bool = True
    gripper_still: float = 0.15

    def __post_init__(self) -> None:
        if self.preroll < 0.0 or self.final_hold < 0.0:
            raise ConfigError("ExecutionConfig: preroll and final_hold must be >= 0 s")
        if min(self.tracking_error_max, self.table_force_max, self.object_force_max) <= 0.0:
            raise ConfigError("ExecutionConfig: tracking_error_max and the force thresholds must be > 0")
        if self.check_every < 1 or self.drop_checks < 1:
            raise ConfigError("ExecutionConfig: check_every and drop_checks must be >= 1")
        check_velocity_weight(self.velocity_weight)
        if not 0.0 < self.correction <= 1.0:
            raise ConfigError(f"ExecutionConfig.correction must be in (0, 1], got {self.correction}")
        if not 0.0 <= self.gripper_lead <= 1.0:
            raise ConfigError(f"ExecutionConfig.gripper_lead must be in [0, 1] s, got {self.gripper_lead}")
        if not self.gripper_still > 0.0:
            raise ConfigError(f"ExecutionConfig.gripper_still must be > 0, got {self.gripper_still}")


@dataclass(frozen=True)
class ExecutionFailure:
    """Why execution stopped: kind ("limits", "tracking", "collision", "dropped", "not_grasped"),
    a message, the plan step index and the time (s since the recording started)."""

    kind: str
    message: str
    step: int
    time: float

    @property
    def reason(self) -> str:
        return f"execution failure: {self.kind}: {self.message}"


@dataclass(frozen=True)
class TrackingStats:
    """How far the measured joints were from the plan's reference, rad, per joint (7,) each:
    at the recorded frames (max and median) and at every physics step (max)."""

    frame_max: np.ndarray
    frame_median: np.ndarray
    physics_max: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in ("frame_max", "frame_median", "physics_max")}


@dataclass(frozen=True)
class ExecutedLimits:
    """The executed motion against the Franka's limits, as ratios to them per joint (7,) each:
    measured velocity (physics rate), acceleration over each control period (checked), and the
    peak of MuJoCo's joint acceleration within periods (contacts and target steps; recorded only)."""

    velocity_ratio: np.ndarray
    acceleration_ratio: np.ndarray
    peak_acceleration_ratio: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        keys = ("velocity_ratio", "acceleration_ratio", "peak_acceleration_ratio")
        return {k: [float(v) for v in getattr(self, k)] for k in keys}


@dataclass(frozen=True)
class ExecutionResult:
    """The recording, the failure (None if the plan ran to its end) and where the time went.

    q_start: (7,) the configuration the station was reset to (the plan's start in float32; a
    replay starts there). tracking_error: (steps,) max |q_ref - q| (rad) per plan step (NaN for
    steps not reached). tracking: `TrackingStats`; limits: `ExecutedLimits`; saturated_frames:
    frames whose action reached |v| = 1 on some joint (one action could not command enough).
    settle_skipped: {plan step: seconds} of each gripper step's settle skipped once the gripper
    had stopped (`ExecutionConfig.early_settle`).
    sim_seconds: simulated time recorded. wall_seconds: wall time of the recorded part;
    render_seconds and capture_seconds are parts of it (physics = wall - capture).
    """

    recording: Recording
    failure: ExecutionFailure | None
    q_start: np.ndarray
    tracking_error: np.ndarray
    tracking: TrackingStats
    limits: ExecutedLimits
    saturated_frames: int
    settle_skipped: dict[int, float]
    sim_seconds: float
    wall_seconds: float
    render_seconds: float
    capture_seconds: float

    @property
    def ok(self) -> bool:
        return self.failure is None

    @property
    def physics_seconds(self) -> float:
        return self.wall_seconds - self.capture_seconds

    def record(self) -> dict[str, Any]:
        """The execution's part of an episode's alignment record (JSON-ready)."""
        return {
            "q_start": [float(v) for v in self.q_start],
            "tracking_error": self.tracking.to_dict(),
            "executed_limits": self.limits.to_dict(),
            "saturated_frames": self.saturated_frames,
            "settle_skipped_s": [self.settle_skipped[k] for k in sorted(self.settle_skipped)],
        }


def _geom_owner_name(index: ContactIndex, model: mujoco.MjModel, geom: int) -> str:
    code = int(index.geom_owner[geom])
    return {TABLE: "table", FLOOR: "floor"}.get(code, model.body(model.geom_bodyid[geom]).name)


def unexpected_contact(
    index: ContactIndex,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    table_force_max: float,
    object_force_max: float,
) -> tuple[str, float]:
    """The contact that is a collision pushing hardest beyond its threshold: robot vs table/floor
    (over `table_force_max`), arm link or gripper base vs an object (over `object_force_max`).

    Returns (description, normal force N), or ("", 0.0) when there is none.
    """
    own = contact_owners(index, data)  # (ncon, 2)
    # The owner codes are consecutive negative integers, so each class is a range (np.isin is
    # ~10x slower for these tiny arrays, and this runs every few physics steps).
    robot = (own >= min(ROBOT_CODES)) & (own <= max(ROBOT_CODES))  # (ncon, 2)
    env = (own >= FLOOR) & (own <= TABLE)
    body = (own >= ARM) & (own <= GRIPPER_BASE)
    obj = own >= 0
    on_env = (robot[:, 0] & env[:, 1]) | (env[:, 0] & robot[:, 1])  # (ncon,)
    on_obj = (body[:, 0] & obj[:, 1]) | (obj[:, 0] & body[:, 1])
    best, force6 = ("", 0.0), np.zeros(6)
    for c in np.flatnonzero(on_env | on_obj):
        mujoco.mj_contactForce(model, data, int(c), force6)
        limit = table_force_max if on_env[c] else object_force_max
        if force6[0] > limit and force6[0] > best[1]:
            g1, g2 = (int(g) for g in data.contact.geom[c])
            best = (
                f"{_geom_owner_name(index, model, g1)} against {_geom_owner_name(index, model, g2)}",
                float(force6[0]),
            )
    return best


@dataclass(frozen=True)
class PlanReference:
    """A plan laid out at the physics rate; entry i is the reference after physics step i of the
    recording (i = 0: its start).

    q, qd: (N + 1, 7) reference positions and velocities. gripper: (N + 1,) the gripper command
    to send at a frame observed at step i. step: (N + 1,) the plan step that physics step i
    belongs to (len(plan.steps) for the final hold). step_end: (len(plan.steps),) the physics
    step at which each plan step ends. num_frames: the frames to record.
    """

    q: np.ndarray
    qd: np.ndarray
    gripper: np.ndarray
    step: np.ndarray
    step_end: np.ndarray
    num_frames: int


def _frame_step_at_or_before(n: int, dt: float, fps: float) -> int:
    """The physics step of the last frame at or before physics step n (the first frame for n < 0)."""
    k = int(np.floor(max(n, 0) * dt * fps + 1e-9))
    return frame_step(k + 1, dt, fps) if frame_step(k + 1, dt, fps) <= n else frame_step(k, dt, fps)


def plan_reference(
    plan: TimedPlan, dt: float, final_hold: float, fps: float = F_HZ, gripper_lead: float = 0.0
) -> PlanReference:
    """Lay `plan` out at physics step dt (see the module docstring) with `final_hold` s at the end.

    An arm segment of duration D takes ceil(D / dt) steps of its spline; a gripper step
    round(settle / dt) steps, its command in force from the last frame at or before
    `gripper_lead` s ahead of its start (actions change only at frames; never before the
    previous gripper command), so that the fingers start while the arm still moves into the
    event. The arrays run on, holding, to the last frame's control period.
    """
    q_parts, qd_parts = [plan.q_start[None]], [np.zeros((1, 7))]
    step_of: list[np.ndarray] = [np.zeros(1, dtype=int)]
    events: list[tuple[int, float]] = [(0, 0.0)]  # (first physics step, gripper command)
    ends: list[int] = []
    n, q_hold = 0, plan.q_start

    def hold(count: int, step: int) -> None:
        q_parts.append(np.broadcast_to(q_hold, (count, 7)))
        qd_parts.append(np.zeros((count, 7)))
        step_of.append(np.full(count, step))

    for i, s in enumerate(plan.steps):
        if isinstance(s, ArmSegment):
            count = max(1, int(np.ceil(s.duration / dt - 1e-9)))
            q, qd, _ = s.reference(dt * np.arange(1, count + 1))
            q_parts.append(q)
            qd_parts.append(qd)
            step_of.append(np.full(count, i))
            q_hold = q[-1]
        else:
            count = round(s.settle / dt)
            hold(count, i)
            start = _frame_step_at_or_before(n - round(gripper_lead / dt), dt, fps)
            events.append((max(start, events[-1][0]), s.position))
        n += count
        ends.append(n)
    n_hold = round(final_hold / dt)
    num_frames = int(np.floor((n + n_hold) * dt * fps + 1e-9)) + 1
    hold(frame_step(num_frames, dt, fps) - n + 1, len(plan.steps))
    step = np.concatenate(step_of)
    starts = np.array([e[0] for e in events])
    commands = np.array([e[1] for e in events])
    gripper = commands[np.searchsorted(starts, np.arange(step.shape[0]), side="right") - 1]
    return PlanReference(
        np.concatenate(q_parts), np.concatenate(qd_parts), gripper, step, np.array(ends), num_frames
    )


@dataclass
class _Clock:
    """Where the run is in the plan's reference: physics step i of the recording is reference
    entry ``i + offset`` (clamped to the last), offset the reference steps skipped by gripper
    steps that ended early, and the gripper command in force. Shared by the tracker (which sets
    both) and the monitor."""

    last: int
    offset: int = 0
    gripper: float = 0.0  # the gripper command sent last

    def index(self, i: int) -> int:
        return min(i + self.offset, self.last)


class PlanTracker:
    """The policy that executes a plan: at frame k, the lead-compensated joint-velocity action
    toward the reference one control period ahead (less the share 1 - correction of the arm's
    deviation now) and the gripper command in force at the period's middle, rounded to float32
    (`datafarm.sim.tracking`). With ``early_settle`` it ends a gripper step at the first frame
    at which the gripper has stopped (module docstring). frame_ref: the reference entry of each
    frame so far."""

    def __init__(
        self, robot: DroidRobot, ref: PlanReference, cfg: ExecutionConfig, fps: float = F_HZ,
        plan: TimedPlan | None = None, clock: _Clock | None = None,
        is_held: Callable[[str], bool] | None = None,
    ) -> None:  # fmt: skip
        self.robot, self.ref, self.fps = robot, ref, fps
        self.velocity_weight, self.correction = cfg.velocity_weight, cfg.correction
        self.dt = float(robot.station.model.opt.timestep)
        self.clock = clock or _Clock(len(ref.q) - 1)
        self.gripper_steps: dict[int, GripperStep] = (
            {i: s for i, s in enumerate(plan.steps) if isinstance(s, GripperStep)}
            if plan is not None and cfg.early_settle
            else {}
        )
        self.is_held = is_held
        self.gripper_still = cfg.gripper_still
        self.saturated = 0
        self.frame_ref: list[int] = []
        self.skipped_s: dict[int, float] = {}  # plan step -> settle seconds skipped
        self._sent, self._sent_frame = 0.0, 0

    def _gripper_stopped(self, k: int, step: int) -> bool:
        """Whether gripper step `step` can end at frame k: its own command went out at an earlier
        frame (after a skip a command can fall due only once its step has begun), the gripper now
        moves slower than gripper_still, and the object a grasp closes on is between the pads (a
        soft toy can stop the fingers before both pads touch)."""
        s = self.gripper_steps[step]
        if np.float32(s.position) != np.float32(self._sent) or k <= self._sent_frame:
            return False
        if gripper_speed(self.robot.station) >= self.gripper_still:
            return False
        return s.holding is None or self.is_held is None or self.is_held(s.holding)

    def __call__(self, k: int) -> np.ndarray:
        st, ctl = self.robot.station, self.robot.controller
        i0, i1 = frame_step(k, self.dt, self.fps), frame_step(k + 1, self.dt, self.fps)
        r0 = self.clock.index(i0)
        step = int(self.ref.step[r0])
        if step in self.gripper_steps and step not in self.skipped_s and self._gripper_stopped(k, step):
            end = int(self.ref.step_end[step])
            self.skipped_s[step] = max(end - r0, 0) * self.dt
            self.clock.offset += max(end - r0, 0)
            r0 = self.clock.index(i0)
        r1 = self.clock.index(i1)
        self.frame_ref.append(r0)
        T = (i1 - i0) * self.dt
        Kp, Kd = ctl.joint_gains()
        response = period_response(ctl.arm_inertia(), Kp, Kd, T)
        q0 = st.arm_q()
        aim = self.ref.q[r1] + (1.0 - self.correction) * (q0 - self.ref.q[r0])
        x_d = lead_target(q0, st.arm_qd(), aim, self.ref.qd[r1], response, T, self.velocity_weight)
        v = joint_delta_to_velocity(x_d - q0).astype(np.float32)
        self.saturated += bool(np.max(np.abs(v)) >= 1.0)
        # The command in force at the middle of this period: without skips the gripper events
        # sit on frames and this is the one in force at r0; after a skip, the nearest frame's.
        grip = np.float32(self.ref.gripper[(r0 + r1) // 2])
        if grip != self._sent:
            self._sent, self._sent_frame = float(grip), k
        self.clock.gripper = float(grip)
        return np.concatenate([v, [grip]]).astype(np.float64)


class _Run:
    """Mutable state of one execution: the checks run after every physics step (`monitor`)."""

    def __init__(
        self,
        station: Station,
        rec: Recorder,
        cfg: ExecutionConfig,
        plan: TimedPlan,
        ref: PlanReference,
        clock: _Clock | None = None,
    ) -> None:
        self.st, self.rec, self.cfg, self.plan, self.ref = station, rec, cfg, plan, ref
        self.clock = clock or _Clock(len(ref.q) - 1)
        self.dt = float(station.model.opt.timestep)
        self.fps = rec.config.fps
        self.n = 0  # physics steps since the recording started
        self.failure: ExecutionFailure | None = None
        self.error = np.full(len(plan.steps) + 1, np.nan)
        self.physics_max = np.zeros(7)
        self.velocity_ratio = np.zeros(7)
        self.acceleration_ratio = np.zeros(7)
        self.peak_acceleration_ratio = np.zeros(7)
        self._missing = 0
        self._step = -1
        self._frame, self._frame_qd = 0, station.arm_qd()

    @property
    def t(self) -> float:
        return self.n * self.dt

    def label(self, step: int) -> str:
        return self.plan.steps[step].label if step < len(self.plan.steps) else "final_hold"

    def _grasp(self, step: int) -> str | None:
        """The object a gripper step `step` must leave between the pads, or None."""
        s = self.plan.steps[step] if 0 <= step < len(self.plan.steps) else None
        return s.holding if isinstance(s, GripperStep) else None

    def monitor(self, i: int) -> bool:
        """Checks after physics step i; True when the run must stop (a failure, or the end of
        the reference reached at the end of a control period)."""
        self.n = i
        r = self.clock.index(i)
        step = int(self.ref.step[r])
        if step != self._step:
            grasped = self._grasp(self._step)  # a grasp that has just ended, early or not
            if self.failure is None and grasped is not None and not self.is_held(grasped):
                self._fail("not_grasped", f"{grasped} is not between the pads after closing", self._step)
            self._step, self._missing = step, 0
        q, qd = self.st.arm_q(), self.st.arm_qd()
        err = np.abs(self.ref.q[r] - q)  # (7,)
        self.error[step] = max(np.nan_to_num(self.error[step]), float(err.max()))
        np.maximum(self.physics_max, err, out=self.physics_max)
        period_end = i == frame_step(self._frame + 1, self.dt, self.fps)
        self._check_limits(i, step, q, qd)
        holding = getattr(self.plan.steps[step], "holding", None) if step < len(self.plan.steps) else None
        if self.clock.gripper < 0.5:
            holding = None  # the release has gone out: nothing is held any more
        is_gripper = step < len(self.plan.steps) and isinstance(self.plan.steps[step], GripperStep)
        if self.failure is None and i % self.cfg.check_every == 0:
            self._check(err, step, None if is_gripper else holding)
        return self.failure is not None or (period_end and i + self.clock.offset >= self.clock.last)

    def _check_limits(self, i: int, step: int, q: np.ndarray, qd: np.ndarray) -> None:
        v_ratio = np.abs(qd) / LIMITS.v_max
        np.maximum(self.velocity_ratio, v_ratio, out=self.velocity_ratio)
        a_peak = np.abs(self.st.data.qacc[self.st.arm_dof]) / LIMITS.a_max
        np.maximum(self.peak_acceleration_ratio, a_peak, out=self.peak_acceleration_ratio)
        outside = (q < LIMITS.q_min - LIMIT_TOL) | (q > LIMITS.q_max + LIMIT_TOL)
        if np.any(outside):
            j = int(np.argmax(outside))
            self._fail("limits", f"joint {j + 1} at {q[j]:.4f} rad is outside its range", step)
        elif v_ratio.max() > 1.0:
            j = int(np.argmax(v_ratio))
            self._fail("limits", f"joint {j + 1} moves at {v_ratio[j]:.2f} x its velocity limit", step)
        if i == frame_step(self._frame + 1, self.dt, self.fps):
            period = (i - frame_step(self._frame, self.dt, self.fps)) * self.dt
            a_ratio = np.abs(qd - self._frame_qd) / period / LIMITS.a_max
            np.maximum(self.acceleration_ratio, a_ratio, out=self.acceleration_ratio)
            self._frame, self._frame_qd = self._frame + 1, qd
            if self.failure is None and a_ratio.max() > 1.0:
                j = int(np.argmax(a_ratio))
                self._fail("limits", f"joint {j + 1} accelerates at {a_ratio[j]:.2f} x its limit", step)

    def _fail(self, kind: str, message: str, step: int) -> None:
        self.failure = ExecutionFailure(
            kind, f"{message} (step {step} {self.label(step)!r}, t = {self.t:.2f} s)", step, self.t
        )

    def _check(self, err: np.ndarray, step: int, holding: str | None) -> None:
        if err.max() > self.cfg.tracking_error_max:
            j = int(np.argmax(err))
            self._fail("tracking", f"joint {j + 1} is {err[j]:.3f} rad off the reference", step)
            return
        cfg = self.cfg
        what, force = unexpected_contact(
            self.rec.index, self.st.model, self.st.data, cfg.table_force_max, cfg.object_force_max
        )
        if force > 0.0:
            self._fail("collision", f"{what} with {force:.0f} N", step)
            return
        if holding is not None:
            self._missing = 0 if self.is_held(holding) else self._missing + 1
            if self._missing >= self.cfg.drop_checks:
                self._fail("dropped", f"{holding} is no longer in the gripper", step)

    def is_held(self, name: str) -> bool:
        return bool(frame_relations(self.rec.index, self.st.data)[2][self.rec.index.names.index(name)])


def _validate_objects(plan: TimedPlan, station: Station) -> None:
    names = set(station.object_names)
    for i, s in enumerate(plan.steps):
        if s.holding is not None and s.holding not in names:
            raise InputError(
                f"TimedPlan step {i} ({s.label!r}) holds {s.holding!r}, not an object of the station"
            )


def start_configuration(q: np.ndarray) -> np.ndarray:
    """The configuration (7,) a rollout that should start at q is reset to: q in float32 (a
    dataset's precision), so that the replay of a recording starts from the same state."""
    return np.asarray(q, dtype=np.float32).astype(np.float64)


def start_robot(station: Station, q0: np.ndarray, cfg: ExecutionConfig) -> DroidRobot:
    """Reset the station (when `cfg.reset`) to q0 (7,), hold it for `cfg.preroll` s (objects
    settle; the gripper's linkage moves the arm by up to 3e-7 rad), and return the robot,
    gripper open."""
    q0 = np.asarray(q0, dtype=np.float64)
    if cfg.reset:
        station.reset(q0)
    robot = DroidRobot(station, cfg.gains)
    robot.set_target(q0, 0.0)
    robot.controller.hold(q0, cfg.preroll)
    return robot


def frame_tracking(
    recording: Recording, ref: PlanReference, frame_ref: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Max and median (7,) over the recorded frames of |q - q_ref| at each frame's reference
    entry frame_ref (T,) (the frame's physics step plus the settle skipped before it)."""
    q = recording.episode.joint_position  # (T, 7)
    err = np.abs(q - ref.q[np.asarray(frame_ref[: q.shape[0]], dtype=np.int64)])  # (T, 7)
    return err.max(axis=0), np.median(err, axis=0)


def execute(
    station: Station,
    plan: TimedPlan,
    instruction: str = "",
    source: str = "",
    config: ExecutionConfig | None = None,
    recorder: RecorderConfig | None = None,
) -> ExecutionResult:
    """Run `plan` on `station` (see the module docstring) and return its recording and outcome."""
    cfg = config or ExecutionConfig()
    _validate_objects(plan, station)
    dt = float(station.model.opt.timestep)
    rec_cfg = recorder or RecorderConfig()
    ref = plan_reference(plan, dt, cfg.final_hold, rec_cfg.fps, cfg.gripper_lead)
    q0 = start_configuration(plan.q_start)
    robot = start_robot(station, q0, cfg)
    clock = _Clock(len(ref.q) - 1)
    with Recorder(station, instruction, source, rec_cfg) as rec:
        run = _Run(station, rec, cfg, plan, ref, clock)
        tracker = PlanTracker(robot, ref, cfg, rec_cfg.fps, plan, clock, run.is_held)
        t0 = time.perf_counter()
        run_frames(robot, rec, tracker, ref.num_frames, run.monitor, fps=rec_cfg.fps)
        wall = time.perf_counter() - t0
        recording = rec.finish()
    frame_max, frame_median = frame_tracking(recording, ref, tracker.frame_ref)
    return ExecutionResult(
        recording=recording,
        failure=run.failure,
        q_start=q0,
        tracking_error=run.error[:-1].copy(),
        tracking=TrackingStats(frame_max, frame_median, run.physics_max.copy()),
        limits=ExecutedLimits(
            run.velocity_ratio.copy(), run.acceleration_ratio.copy(), run.peak_acceleration_ratio.copy()
        ),
        saturated_frames=tracker.saturated,
        settle_skipped={int(k): float(v) for k, v in tracker.skipped_s.items()},
        sim_seconds=run.t,
        wall_seconds=wall,
        render_seconds=rec.render_seconds,
        capture_seconds=rec.capture_seconds,
    )
