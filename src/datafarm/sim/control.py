"""Joint-impedance control of the simulated Panda and position control of the 2F-85.

The arm law is DROID's (Polymetis joint impedance) with an inertial feed-forward: per joint

    tau = Kp (q_d - q) + Kd (qd_d - qd) + c(q, qd) + g(q) [+ M(q) qdd_d],

where the Coriolis and gravity terms come from MuJoCo's `qfrc_bias`, clipped to the Franka
torque limits (87 Nm joints 1-4, 12 Nm joints 5-7) and written to the torque motors
`actuator1..7`. It is evaluated at every physics step (the model timestep, 2 ms). The model's
viscous joint damping (1 Nm s/rad, standing in for joint friction, which the real Franka
compensates internally) is fed forward at the target velocity, d * qd_d; without it joint 7
(Kp 50) lags 0.03 rad behind a 2 rad/s motion.

The bracketed term is the inertial feed-forward M(q) qdd_d of the reference acceleration (MuJoCo's
joint-space inertia, `mj_mulM`), so the law is the computed-torque form of joint impedance
around the reference. Polymetis leaves that term out, and then a fast stop lags: the arm keeps
going by about M qdd / Kp. Measured on sort seed 16 (datafarm mode), a retimed approach that
stops in 0.54 s left the TCP 8.9 mm under its grasp pose without it. The palm pressed the
plush with 105 N. With the feed-forward the error is 0.1 mm and the plan runs to its end.
`inertia_feedforward=False` gives Polymetis's law.

The default gains are those of franka_ros's joint impedance example (stiffer than
Polymetis's defaults): with exact gravity compensation in simulation they track planned
trajectories to a few milliradians, which is what an executor of planned motion wants.

Gripper position follows DROID: 0 = open, 1 = closed. The 2F-85 actuator takes 0..255.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import mujoco
import numpy as np

from datafarm.errors import InputError
from datafarm.robot.model import ARM_ACTUATORS, GRIPPER_ACTUATOR
from datafarm.sim.station import Station

ArrayOrFloat = TypeVar("ArrayOrFloat", float, np.ndarray)
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # (7,) Nm, Franka datasheet
GRIPPER_CTRL_MAX = 255.0
DRIVER_JOINT = "right_driver_joint"
DRIVER_CLOSED = 0.8  # rad: the driver joint's upper limit = fully closed


@dataclass(frozen=True)
class ImpedanceGains:
    """Joint stiffness `kp` (Nm/rad) and damping `kd` (Nm s/rad), each (7,)."""

    kp: tuple[float, ...] = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    kd: tuple[float, ...] = (50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0)

    def __post_init__(self) -> None:
        for name in ("kp", "kd"):
            value = getattr(self, name)
            if len(value) != 7 or not all(np.isfinite(v) and v >= 0.0 for v in value):
                raise InputError(f"ImpedanceGains.{name} must be 7 finite values >= 0, got {value}")


def impedance_torque(
    q: np.ndarray,
    qd: np.ndarray,
    q_d: np.ndarray,
    qd_d: np.ndarray,
    bias: np.ndarray,
    gains: ImpedanceGains,
) -> np.ndarray:
    """Joint-impedance torques (..., 7).

    q, qd: measured; q_d, qd_d: targets; bias: Coriolis + gravity (+ feed-forward); all (..., 7).
    """
    tau = np.asarray(gains.kp) * (q_d - q) + np.asarray(gains.kd) * (qd_d - qd) + bias
    return np.clip(tau, -TORQUE_LIMITS, TORQUE_LIMITS)


def gripper_ctrl(position: float) -> float:
    """Actuator command 0..255 for a DROID gripper position in [0 open, 1 closed]."""
    if not np.isfinite(position):
        raise InputError(f"gripper position must be finite, got {position}")
    return float(np.clip(position, 0.0, 1.0) * GRIPPER_CTRL_MAX)


def gripper_position(station: Station) -> float:
    """Measured gripper position in [0 open, 1 closed] from the 2F-85 driver joint."""
    q = station.data.qpos[station.model.joint(DRIVER_JOINT).qposadr[0]]
    return float(np.clip(q / DRIVER_CLOSED, 0.0, 1.0))


class Controller:
    """Steps one station's physics under joint impedance toward a target and a gripper command."""

    def __init__(
        self, station: Station, gains: ImpedanceGains | None = None, inertia_feedforward: bool = True
    ) -> None:
        self.station = station
        self.gains = gains or ImpedanceGains()
        self.inertia_feedforward = inertia_feedforward
        model = station.model
        self._arm_act = np.array([model.actuator(name).id for name in ARM_ACTUATORS])
        self._grip_act = model.actuator(GRIPPER_ACTUATOR).id
        self._damping = model.dof_damping[station.arm_dof].copy()  # (7,)
        self._acc = np.zeros(model.nv)  # (nv,) scratch: the reference acceleration, arm dofs only
        self._force = np.zeros(model.nv)  # (nv,) scratch: M(q) times it
        self.gripper_command = 0.0

    def inertial_torque(self, qdd_d: np.ndarray) -> np.ndarray:
        """M(q) qdd_d on the arm joints (7,): the torque that gives the arm the reference
        acceleration qdd_d (7,) with the rest of the model at rest. M is MuJoCo's joint-space
        inertia of the last physics step (the arm's block carries the gripper's inertia)."""
        st = self.station
        self._acc[st.arm_dof] = qdd_d
        mujoco.mj_mulM(st.model, st.data, self._force, self._acc)
        return self._force[st.arm_dof].copy()

    def step(
        self,
        q_d: np.ndarray,
        qd_d: np.ndarray | None = None,
        n: int = 1,
        qdd_d: np.ndarray | None = None,
    ) -> None:
        """`n` physics steps toward joint target q_d (7,) with velocity target qd_d (7,) and
        acceleration qdd_d (7,) (both default 0)."""
        st, m, d = self.station, self.station.model, self.station.data
        q_d = _check_q(q_d, "q_d")
        qd_d = np.zeros(7) if qd_d is None else _check_q(qd_d, "qd_d")
        qdd = None if qdd_d is None else _check_q(qdd_d, "qdd_d")
        if not self.inertia_feedforward:
            qdd = None
        d.ctrl[self._grip_act] = gripper_ctrl(self.gripper_command)
        for _ in range(n):
            bias = d.qfrc_bias[st.arm_dof] + self._damping * qd_d
            if qdd is not None:
                bias = bias + self.inertial_torque(qdd)
            d.ctrl[self._arm_act] = impedance_torque(st.arm_q(), st.arm_qd(), q_d, qd_d, bias, self.gains)
            mujoco.mj_step(m, d)

    def hold(self, q_d: np.ndarray, seconds: float) -> None:
        """Hold joint target q_d (7,) at rest for `seconds`."""
        self.step(q_d, None, n=self.steps_for(seconds))

    def move_to(self, q_target: np.ndarray, duration: float, settle: float = 0.2) -> None:
        """Track a minimum-jerk joint path from the current target to q_target (7,) over `duration` s.

        The path starts at the measured configuration; afterwards hold for `settle` s.
        """
        q0 = self.station.arm_q()
        q1 = _check_q(q_target, "q_target")
        dt = self.station.model.opt.timestep
        n = max(1, self.steps_for(duration))
        T = n * dt
        for i in range(1, n + 1):
            s, ds, dds = min_jerk(i / n)
            self.step(q0 + s * (q1 - q0), ds / T * (q1 - q0), qdd_d=dds / T**2 * (q1 - q0))
        self.hold(q1, settle)

    def set_gripper(self, position: float, seconds: float = 0.0, q_d: np.ndarray | None = None) -> None:
        """Command gripper `position` (0 open, 1 closed), then hold q_d (default: current q) for `seconds`."""
        self.gripper_command = float(np.clip(position, 0.0, 1.0))
        if seconds > 0.0:
            self.hold(self.station.arm_q() if q_d is None else q_d, seconds)

    def steps_for(self, seconds: float) -> int:
        """Number of physics steps in `seconds`."""
        return round(seconds / self.station.model.opt.timestep)


def min_jerk(u: ArrayOrFloat) -> tuple[ArrayOrFloat, ArrayOrFloat, ArrayOrFloat]:
    """Minimum-jerk profile s(u) = 10u^3 - 15u^4 + 6u^5 and its derivatives ds/du, d2s/du2, u in
    [0, 1] (a float or an array of any shape)."""
    return (
        10 * u**3 - 15 * u**4 + 6 * u**5,
        30 * u**2 - 60 * u**3 + 30 * u**4,
        60 * u - 180 * u**2 + 120 * u**3,
    )


def _check_q(q: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(q, dtype=float)
    if arr.shape != (7,):
        raise InputError(f"{name} must have shape (7,), got {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] is not finite")
    return arr
