"""The plan a planner hands the executor: timed arm segments and gripper steps.

A `TimedPlan` is a sequence of steps, each either

* an `ArmSegment`: a timed joint trajectory, times t (K,) from 0 and positions q (K, 7)
  (optionally velocities qd (K, 7)), with a `label` ("approach", "grasp", "lift", "transit",
  "place", "retreat", ...) and `holding`, the object that must stay in the gripper throughout
  (None: nothing expected); or
* a `GripperStep`: a gripper position command (0 open .. 1 closed) held for at most `settle`
  seconds while the arm holds its last target; `holding` names the object that must be between
  the pads when the step ends (for a close), or None.

Consecutive arm segments must join (the end of one is the start of the next, within 1 mrad).
The reference between knots is a cubic Hermite spline through (t, q, qd); when qd is not given
it is estimated by finite differences (`np.gradient`), so a planner should sample its
trajectories densely (the control rate, or at least a few tens of Hz) and start and end every
segment at rest.

These types sit below both their producer (`datafarm.planning.tamp`, the alignment stage) and
their consumer (`datafarm.sim.execute`, which runs them in MuJoCo), so the planner does not
import the simulator.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from datafarm.errors import InputError
from datafarm.robot.limits import LIMITS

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
    """Command the gripper to `position` (0 open .. 1 closed) and wait at most `settle` s (until the
    gripper has stopped, with `ExecutionConfig.early_settle`), the arm holding still.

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


__all__ = ["JOIN_TOL", "LIMIT_TOL", "ArmSegment", "GripperStep", "Step", "TimedPlan"]
