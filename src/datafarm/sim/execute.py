"""Executing a timed plan in MuJoCo under joint impedance, recording it at 15 Hz, and detecting failures.

A `TimedPlan` is what a planner hands the executor: a sequence of steps, each either

* an `ArmSegment`: a timed joint trajectory, times t (K,) from 0 and positions q (K, 7)
  (optionally velocities qd (K, 7)), with a `label` ("approach", "grasp", "lift", "transit",
  "place", "retreat", ...) and `holding`, the object that must stay in the gripper throughout
  (None: nothing expected); or
* a `GripperStep`: a gripper position command (0 open .. 1 closed) held for `settle` seconds
  while the arm holds its last target; `holding` names the object that must be between the
  pads when the step ends (for a close), or None.

Consecutive arm segments must join (the end of one is the start of the next, within 1 mrad).
The reference between knots is a cubic Hermite spline through (t, q, qd); when qd is not given
it is estimated by finite differences (`np.gradient`), so a planner should sample its
trajectories densely (the control rate, or at least a few tens of Hz) and start and end every
segment at rest. `min_jerk_segment` builds such a segment between two configurations.

`execute` resets the station to the plan's start, holds still for `preroll` seconds (objects
settle, not recorded), then tracks the reference at the physics rate (2 ms) with the station's
joint-impedance `Controller` (the reference acceleration fed forward through the arm's
inertia unless `ExecutionConfig.inertia_feedforward` is off), records a frame every 1/15 s
(the physics step nearest k / 15 s; with a 2 ms step a frame is at most 1 ms off its nominal
time) and holds `final_hold` seconds at the end (recorded, so that placed objects come to rest
before the rubric reads the last frame). Every `check_every` physics steps it checks for
execution failures and stops at the first one:

* `tracking`: some joint is more than `tracking_error_max` from the reference;
* `collision`: a contact of the robot with the table or the floor pushes harder than
  `table_force_max`, or one of an arm link or the gripper base with a task object harder than
  `object_force_max` (the finger pads and finger links touching objects is grasping, not a
  collision; the higher object threshold lets a plush toy squash against the palm of a grasp,
  which pushes with ~15 N);
* `dropped`: the object a segment expects in the gripper has not been between both pads for
  `drop_checks` consecutive checks;
* `not_grasped`: after a `GripperStep` with `holding`, that object is not between both pads.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.interpolate import CubicHermiteSpline

from datafarm.errors import ConfigError, InputError
from datafarm.robot.limits import LIMITS
from datafarm.sim.control import Controller, ImpedanceGains, min_jerk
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

JOIN_TOL = 1e-3  # rad: consecutive arm segments must meet within this
LIMIT_TOL = 1e-3  # rad: reference positions may sit this far outside the joint limits


def _readonly(x: np.ndarray) -> np.ndarray:
    arr = np.array(x, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ArmSegment:
    """A timed joint trajectory: t (K,) s from 0, strictly increasing; q (K, 7) rad; qd (K, 7) rad/s or None.

    label: what the segment does ("approach", "lift", "transit", "place", "retreat", ...).
    holding: the object expected in the gripper during the whole segment, or None.
    """

    t: np.ndarray
    q: np.ndarray
    label: str = "move"
    holding: str | None = None
    qd: np.ndarray | None = None

    def __post_init__(self) -> None:
        t, q = _readonly(self.t), _readonly(self.q)
        where = f"ArmSegment {self.label!r}"
        if t.ndim != 1 or t.shape[0] < 2 or q.shape != (t.shape[0], 7):
            raise InputError(f"{where}: need t (K,) with K >= 2 and q (K, 7), got {t.shape} and {q.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise InputError(f"{where}: t and q must be finite")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0.0):
            raise InputError(f"{where}: t must start at 0 and increase strictly")
        outside = (q < LIMITS.q_min - LIMIT_TOL) | (q > LIMITS.q_max + LIMIT_TOL)
        if np.any(outside):
            k, j = (int(v) for v in np.argwhere(outside)[0])
            raise InputError(
                f"{where}: q[{k}, joint {j + 1}] = {q[k, j]:.4f} rad is outside the joint limits"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)
        if self.qd is not None:
            qd = _readonly(self.qd)
            if qd.shape != q.shape or not np.all(np.isfinite(qd)):
                raise InputError(f"{where}: qd must be finite with the shape of q {q.shape}, got {qd.shape}")
            object.__setattr__(self, "qd", qd)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def reference(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference positions, velocities and accelerations at `times` (N,) (clamped to
        [0, duration]; the acceleration is 0 where clamped): (N, 7) each."""
        qd = np.gradient(self.q, self.t, axis=0) if self.qd is None else self.qd  # (K, 7)
        spline = CubicHermiteSpline(self.t, self.q, qd, axis=0)
        s = np.clip(times, 0.0, self.duration)
        inside = ((times >= 0.0) & (times <= self.duration))[:, None]  # (N, 1)
        return spline(s), spline(s, 1), np.where(inside, spline(s, 2), 0.0)


@dataclass(frozen=True)
class GripperStep:
    """Command the gripper to `position` (0 open .. 1 closed) and wait `settle` s, the arm holding still.

    holding: the object that must be between the pads when the step ends (a grasp), or None.
    """

    position: float
    settle: float = 0.6
    label: str = "gripper"
    holding: str | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.position <= 1.0:
            raise InputError(f"GripperStep {self.label!r}: position must be in [0, 1], got {self.position}")
        if not self.settle >= 0.0:
            raise InputError(f"GripperStep {self.label!r}: settle must be >= 0 s, got {self.settle}")


Step = ArmSegment | GripperStep


@dataclass(frozen=True)
class TimedPlan:
    """A planner's output for the executor: steps in order (see the module docstring)."""

    steps: tuple[Step, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", tuple(self.steps))
        arms = [(i, s) for i, s in enumerate(self.steps) if isinstance(s, ArmSegment)]
        if not arms:
            raise InputError("TimedPlan needs at least one ArmSegment (it defines the start configuration)")
        for (i, a), (j, b) in itertools.pairwise(arms):
            gap = float(np.max(np.abs(a.q[-1] - b.q[0])))
            if gap > JOIN_TOL:
                raise InputError(
                    f"TimedPlan: step {j} ({b.label!r}) starts {gap:.4f} rad from the end of step {i}"
                )

    @property
    def q_start(self) -> np.ndarray:
        """The first arm segment's start configuration (7,)."""
        return next(s for s in self.steps if isinstance(s, ArmSegment)).q[0]

    @property
    def duration(self) -> float:
        """Planned duration, s (arm segments plus gripper settle times)."""
        return float(sum(s.duration if isinstance(s, ArmSegment) else s.settle for s in self.steps))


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
    """Executor settings (seconds, radians, newtons). inertia_feedforward: add M(q) qdd of the
    reference to the arm law (`datafarm.sim.control`); False gives Polymetis's law."""

    preroll: float = 0.5
    final_hold: float = 0.4
    tracking_error_max: float = 0.05
    table_force_max: float = 25.0
    object_force_max: float = 40.0
    check_every: int = 5
    drop_checks: int = 3
    reset: bool = True
    gains: ImpedanceGains = field(default_factory=ImpedanceGains)
    inertia_feedforward: bool = True

    def __post_init__(self) -> None:
        if self.preroll < 0.0 or self.final_hold < 0.0:
            raise ConfigError("ExecutionConfig: preroll and final_hold must be >= 0 s")
        if min(self.tracking_error_max, self.table_force_max, self.object_force_max) <= 0.0:
            raise ConfigError("ExecutionConfig: tracking_error_max and the force thresholds must be > 0")
        if self.check_every < 1 or self.drop_checks < 1:
            raise ConfigError("ExecutionConfig: check_every and drop_checks must be >= 1")


@dataclass(frozen=True)
class ExecutionFailure:
    """Why execution stopped: kind ("tracking", "collision", "dropped", "not_grasped"), a message,
    the plan step index and the time (s since the recording started)."""

    kind: str
    message: str
    step: int
    time: float

    @property
    def reason(self) -> str:
        return f"execution failure: {self.kind}: {self.message}"


@dataclass(frozen=True)
class ExecutionResult:
    """The recording, the failure (None if the plan ran to its end) and where the time went.

    tracking_error: (steps,) max |q_ref - q| (rad) per plan step (NaN for steps not reached).
    sim_seconds: simulated time recorded. wall_seconds: wall time of the recorded part;
    render_seconds and capture_seconds are parts of it (physics = wall - capture).
    """

    recording: Recording
    failure: ExecutionFailure | None
    tracking_error: np.ndarray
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


class _Run:
    """Mutable state of one execution: time, the current reference, checks and the recorder."""

    def __init__(self, station: Station, ctl: Controller, rec: Recorder, cfg: ExecutionConfig, n_steps: int):
        self.st, self.ctl, self.rec, self.cfg = station, ctl, rec, cfg
        self.dt = float(station.model.opt.timestep)
        self.n = 0  # physics steps since the recording started
        self.frame_dt = 1.0 / rec.config.fps
        self.q_hold = station.arm_q()
        self.failure: ExecutionFailure | None = None
        self.error = np.full(n_steps, np.nan)
        self._missing = 0

    @property
    def t(self) -> float:
        return self.n * self.dt

    def capture_due(self) -> None:
        if self.t >= self.rec.num_frames * self.frame_dt - self.dt / 2.0:
            self.rec.capture(self.t, self.ctl.gripper_command)

    def track(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        step: int,
        label: str,
        holding: str | None,
        qdd_ref: np.ndarray | None = None,
    ) -> None:
        """Follow the reference q_ref, qd_ref, qdd_ref (N, 7) (qdd_ref None: at rest), one physics
        step per row, checking as it goes."""
        self.error[step] = np.nan_to_num(self.error[step])
        for k in range(q_ref.shape[0]):
            self.ctl.step(q_ref[k], qd_ref[k], qdd_d=None if qdd_ref is None else qdd_ref[k])
            self.n += 1
            err = np.abs(q_ref[k] - self.st.arm_q())  # (7,)
            self.error[step] = max(self.error[step], float(err.max()))
            if self.n % self.cfg.check_every == 0:
                self._check(err, step, label, holding)
            self.capture_due()
            if self.failure is not None:
                return
        self.q_hold = q_ref[-1]

    def _fail(self, kind: str, message: str, step: int, label: str) -> None:
        self.failure = ExecutionFailure(
            kind, f"{message} (step {step} {label!r}, t = {self.t:.2f} s)", step, self.t
        )

    def _check(self, err: np.ndarray, step: int, label: str, holding: str | None) -> None:
        if err.max() > self.cfg.tracking_error_max:
            j = int(np.argmax(err))
            self._fail("tracking", f"joint {j + 1} is {err[j]:.3f} rad off the reference", step, label)
            return
        cfg = self.cfg
        what, force = unexpected_contact(
            self.rec.index, self.st.model, self.st.data, cfg.table_force_max, cfg.object_force_max
        )
        if force > 0.0:
            self._fail("collision", f"{what} with {force:.0f} N", step, label)
            return
        if holding is not None:
            self._missing = 0 if self.is_held(holding) else self._missing + 1
            if self._missing >= self.cfg.drop_checks:
                self._fail("dropped", f"{holding} is no longer in the gripper", step, label)

    def is_held(self, name: str) -> bool:
        return bool(frame_relations(self.rec.index, self.st.data)[2][self.rec.index.names.index(name)])

    def arm(self, step: int, seg: ArmSegment) -> None:
        N = max(1, int(np.ceil(seg.duration / self.dt - 1e-9)))
        q_ref, qd_ref, qdd_ref = seg.reference(self.dt * np.arange(1, N + 1))
        self._missing = 0
        self.track(q_ref, qd_ref, step, seg.label, seg.holding, qdd_ref)

    def hold(self, step: int, seconds: float, label: str, holding: str | None) -> None:
        N = round(seconds / self.dt)
        if N > 0:
            q_ref = np.broadcast_to(self.q_hold, (N, 7))
            self.track(q_ref, np.zeros((N, 7)), step, label, holding)

    def gripper(self, step: int, g: GripperStep) -> None:
        self.ctl.gripper_command = g.position
        self.hold(step, g.settle, g.label, None)
        if self.failure is None and g.holding is not None:
            mujoco.mj_forward(self.st.model, self.st.data)
            if not self.is_held(g.holding):
                self._fail("not_grasped", f"{g.holding} is not between the pads after closing", step, g.label)


def _validate_objects(plan: TimedPlan, station: Station) -> None:
    names = set(station.object_names)
    for i, s in enumerate(plan.steps):
        if s.holding is not None and s.holding not in names:
            raise InputError(
                f"TimedPlan step {i} ({s.label!r}) holds {s.holding!r}, not an object of the station"
            )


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
    if cfg.reset:
        station.reset(plan.q_start)
    ctl = Controller(station, cfg.gains, cfg.inertia_feedforward)
    ctl.hold(plan.q_start, cfg.preroll)
    with Recorder(station, instruction, source, recorder) as rec:
        run = _Run(station, ctl, rec, cfg, len(plan.steps) + 1)
        run.q_hold = plan.q_start
        t0 = time.perf_counter()
        rec.capture(0.0, ctl.gripper_command)
        for i, step in enumerate(plan.steps):
            if isinstance(step, ArmSegment):
                run.arm(i, step)
            else:
                run.gripper(i, step)
            if run.failure is not None:
                break
        if run.failure is None:
            run.hold(len(plan.steps), cfg.final_hold, "final_hold", None)
        wall = time.perf_counter() - t0
        recording = rec.finish()
        return ExecutionResult(
            recording=recording,
            failure=run.failure,
            tracking_error=run.error[:-1].copy(),
            sim_seconds=run.t,
            wall_seconds=wall,
            render_seconds=rec.render_seconds,
            capture_seconds=rec.capture_seconds,
        )
