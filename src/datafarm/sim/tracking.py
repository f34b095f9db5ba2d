"""Choosing each 15 Hz command so that the arm follows a planned trajectory: lead compensation.

Under DROID's interface (`datafarm.sim.droid`) a command is a joint target held for one control
period T = 1/15 s, and the impedance controller (`datafarm.sim.control`) only goes part of the
way toward it in that time: from rest at HOME, 15-41 % of a step per joint with Polymetis'
hybrid gains and 5-36 % with its joint gains alone (`tests/sim/test_droid.py` measures it). Commanding the
plan's next position therefore leaves the arm lagging, so we command the target that the
controller's own dynamics carry to the plan.

Over one period, with gravity and Coriolis compensated and the friction fed forward, the arm
obeys M x'' = Kp (x_d - x) - Kd x' with the target x_d held fixed. Taking M, Kp and Kd as
constant over the period (their values at the start), the state s = (x - x_d, x') evolves as
s(T) = expm(A T) s(0), A = [[0, I], [-M^-1 Kp, -M^-1 Kd]], so the position and velocity at
the end of the period are affine in x_d:

    x(T) = (I - P11) x_d + P11 x0 + P12 v0,    v(T) = -P21 x_d + P21 x0 + P22 v0.

`lead_target` picks the x_d whose predicted end state is closest, in least squares, to the
plan's position and velocity at the next frame (the velocity error times T, the travel it
makes in a period, weighted by sqrt(velocity_weight)). The position alone could be matched
exactly, but that leaves the end velocity free and the commands chatter. Measured on tray
seed 0's raw plan (`velocity_weight` 0 / 0.1 / 1, correcting all of the deviation): frame
error median 3e-5 / 8e-5 / 5e-4 rad and max 0.019 / 0.027 / 0.049 rad (where a placed object
pushes back); the action's second difference changes sign on 23 / 15 / 13 % of frames; the
executed acceleration per period peaks at 0.76 / 0.50 / 0.44 of the joint limit; 0.1 is the
default. The prediction starts from the measured state, so its error does not accumulate:
each command aims at the plan again.

Where the arm is off the plan because something pushes it (a placed object pressed into its
support), aiming at the plan in one period commands offsets several times the deviation (the
inverse of the share of a step the controller covers); when the contact lets go, the arm
springs back. So the executor aims at the plan's next position plus the share
1 - `correction` of the deviation now, correcting 70 % of it per period by default. Measured
(raw plans; correction 1 / 0.7 / 0.5): tray seed 8, where the brown plush is pressed into the
tray and released, the executed acceleration per period peaks at 1.04 / 0.63 / 0.47 of joint
2's limit (1.04 fails the limit check); tray seed 0, frame error max 0.028 / 0.037 / 0.050 rad
(0.05 is the executor's tracking limit) and median 8e-5 / 1.2e-4 / 1.6e-4 rad.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from datafarm.errors import ConfigError


def period_response(M: np.ndarray, Kp: np.ndarray, Kd: np.ndarray, T: float) -> np.ndarray:
    """expm(A T) (14, 14) of the arm under impedance with a fixed target over a period T s:
    A = [[0, I], [-M^-1 Kp, -M^-1 Kd]] for M, Kp, Kd (7, 7)."""
    Minv = np.linalg.inv(M)
    A = np.zeros((14, 14))
    A[:7, 7:] = np.eye(7)
    A[7:, :7] = -Minv @ Kp
    A[7:, 7:] = -Minv @ Kd
    return expm(A * T)


def lead_target(
    q0: np.ndarray,
    v0: np.ndarray,
    q_next: np.ndarray,
    qd_next: np.ndarray,
    response: np.ndarray,
    T: float,
    velocity_weight: float,
) -> np.ndarray:
    """The joint target x_d (7,) to hold for one period so that the arm, now at q0 with velocity
    v0 (7,), ends it nearest q_next with velocity qd_next (7,) (module docstring).
    response: `period_response` for this period (14, 14)."""
    P11, P12 = response[:7, :7], response[:7, 7:]
    P21, P22 = response[7:, :7], response[7:, 7:]
    w = np.sqrt(velocity_weight)
    A = np.concatenate([np.eye(7) - P11, -w * T * P21], axis=0)  # (14, 7)
    b = np.concatenate([q_next - P11 @ q0 - P12 @ v0, w * T * (qd_next - P21 @ q0 - P22 @ v0)])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def check_velocity_weight(velocity_weight: float) -> None:
    if not (np.isfinite(velocity_weight) and velocity_weight >= 0.0):
        raise ConfigError(f"velocity_weight must be finite and >= 0, got {velocity_weight}")
