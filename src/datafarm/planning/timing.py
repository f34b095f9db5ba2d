"""Raw timing of planned paths, the way cuRobo and TiPToP do it, and the timed-trajectory type.

cuRobo optimises a trajectory on a uniform time grid, then finds the smallest uniform time step
at which the finite-difference velocity, acceleration and jerk of the waypoints stay within the
robot's limits, and finally slows the result by a `time_dilation_factor` f in (0, 1]: the time
step is divided by f, so velocities scale by f, accelerations by f^2 and jerks by f^3.

Under a uniform time step dt the finite differences scale as v ~ 1/dt, a ~ 1/dt^2, j ~ 1/dt^3, so
the smallest admissible step has a closed form (`min_uniform_dt`):

    dt* = max( max|Dq| / v_max,  sqrt(max|D^2 q| / a_max),  cbrt(max|D^3 q| / j_max) )

(D^k = k-th forward difference of the waypoints, per joint, max over time and joints). At dt* the
binding limit is met exactly; after dilation the largest of (v ratio, sqrt a ratio, cbrt j ratio)
is exactly f. The segment is taken to be at rest before its first and after its last waypoint
(the waypoints are padded with three copies of each endpoint before differencing), as a planned
segment between two stops is.

Dilation factor: TiPToP's shipped configuration (`tiptop/config/tiptop.yml`, `robot:
time_dilation_factor: 0.2`, "Start with 0.2 for safety") passes 0.2 to cuTAMP/cuRobo for every
planned motion (`tiptop_run.py`: `build_tamp_config(time_dilation_factor=cfg.robot.
time_dilation_factor)`); cuTAMP's own `TAMPConfiguration.time_dilation_factor` defaults to None
(cuRobo's full speed) with the note "0.5 is safe on the real robot", and the TiPToP authors run
0.6 on their own rig. We use TiPToP's default, 0.2. With it, a typical tabletop segment lasts a
few seconds, which matches the paper's 50-95 frames at 15 Hz per planner segment.

The timed output is sampled at `control_dt` = 0.01 s (100 Hz, cuRobo's `interpolation_dt`) by a
cubic spline through the waypoints with zero velocity at both ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.interpolate import CubicSpline

from datafarm.errors import ConfigError, InputError
from datafarm.robot.limits import LIMITS, JointLimits
from datafarm.trajectory.resample import resample_episode

Interp = Literal["cubic", "linear"]
REST_PAD = 3  # copies of each endpoint prepended/appended before differencing (jerk needs 3)
TIPTOP_TIME_DILATION = 0.2  # tiptop/config/tiptop.yml, robot.time_dilation_factor


# ---------------------------------------------------------------- the timed trajectory


@dataclass(frozen=True, eq=False)
class TimedTrajectory:
    """Joint configurations q (T, 7) at strictly increasing times t (T,) in seconds (float64, read-only).

    Between samples the trajectory is interpolated by a cubic spline (not-a-knot ends; scipy's
    `CubicSpline`, C2) or linearly (the same as `datafarm.trajectory.resample_episode`).
    """

    t: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=np.float64)
        q = np.array(self.q, dtype=np.float64)
        if t.ndim != 1 or q.shape != (t.shape[0], 7) or t.shape[0] < 2:
            raise InputError(
                f"TimedTrajectory: expected t (T,) and q (T, 7), T >= 2; got {t.shape}, {q.shape}"
            )
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise InputError("TimedTrajectory: t and q must be finite")
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            raise InputError(
                f"TimedTrajectory: times must be strictly increasing; t[{bad[0] + 1}] <= t[{bad[0]}]"
            )
        for name, value in (("t", t), ("q", q)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def _spline(self) -> CubicSpline:
        return CubicSpline(self.t, self.q, axis=0, bc_type="not-a-knot")

    def sample(self, t_query: np.ndarray | float, interp: Interp = "cubic") -> np.ndarray:
        """Configurations at t_query (N,) -> (N, 7) (a scalar gives (7,)); times are clamped to [t0, tN]."""
        tq = np.clip(np.asarray(t_query, dtype=np.float64), self.t[0], self.t[-1])
        if interp == "cubic":
            return np.asarray(self._spline()(tq))
        if interp == "linear":
            cols = [np.interp(tq, self.t, self.q[:, j]) for j in range(7)]
            return np.stack(cols, axis=-1)
        raise InputError(f"interp must be 'cubic' or 'linear', got {interp!r}")

    def velocity(self, t_query: np.ndarray | float) -> np.ndarray:
        """Joint velocities of the cubic interpolant at t_query: (N,) -> (N, 7)."""
        tq = np.clip(np.asarray(t_query, dtype=np.float64), self.t[0], self.t[-1])
        return np.asarray(self._spline()(tq, 1))

    def resampled(self, dt: float, interp: Interp = "cubic") -> TimedTrajectory:
        """The trajectory at the uniform times t0 + k dt (k <= duration / dt), plus tN if it falls between."""
        if not dt > 0:
            raise InputError(f"dt must be positive, got {dt}")
        if interp == "linear":
            t_res, q_res = resample_episode(self.t, self.q, fs=1.0 / dt)
        else:
            t_res = self.t[0] + np.arange(math.floor(self.duration / dt + 1e-9) + 1) * dt
            q_res = self.sample(t_res)
        if self.t[-1] - t_res[-1] > 1e-9:
            t_res, q_res = np.append(t_res, self.t[-1]), np.vstack([q_res, self.q[-1:]])
        return TimedTrajectory(t_res, q_res)


# ---------------------------------------------------------------- limits under uniform time steps


@dataclass(frozen=True)
class LimitRatios:
    """Max over time and joints of |v| / v_max, |a| / a_max, |j| / j_max (finite differences)."""

    velocity: float
    acceleration: float
    jerk: float

    @property
    def binding(self) -> float:
        """max(v ratio, sqrt(a ratio), cbrt(j ratio)): the step's shortfall factor (1: at the limit)."""
        return max(self.velocity, math.sqrt(self.acceleration), self.jerk ** (1.0 / 3.0))


def _check_path(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] < 2:
        raise InputError(f"path: expected waypoints (n, 7) with n >= 2, got {q.shape}")
    if not np.isfinite(q).all():
        raise InputError(f"path: waypoint {int(np.argmax(~np.isfinite(q).all(axis=1)))} is not finite")
    return q


def rest_padded(q: np.ndarray, pad: int = REST_PAD) -> np.ndarray:
    """Waypoints (n, 7) with `pad` copies of the first and last one added: (n + 2 pad, 7)."""
    return np.concatenate([np.repeat(q[:1], pad, axis=0), q, np.repeat(q[-1:], pad, axis=0)])


def limit_ratios(
    q: np.ndarray, dt: float, limits: JointLimits = LIMITS, rest_ends: bool = True
) -> LimitRatios:
    """Finite-difference limit ratios of waypoints q (n, 7) at uniform spacing dt (s).

    rest_ends: the robot is at rest before the first and after the last waypoint (padded).
    """
    q = _check_path(q)
    if not dt > 0:
        raise InputError(f"dt must be positive, got {dt}")
    x = rest_padded(q) if rest_ends else q
    out = []
    for lim in (limits.v_max, limits.a_max, limits.j_max):
        x = np.diff(x, axis=0) / dt
        out.append(float((np.abs(x) / lim).max()) if len(x) else 0.0)
    return LimitRatios(*out)


def min_uniform_dt(q: np.ndarray, limits: JointLimits = LIMITS, rest_ends: bool = True) -> float:
    """Smallest uniform time step (s) keeping waypoints q (n, 7) within v/a/j limits (0 if q is constant)."""
    return limit_ratios(q, 1.0, limits, rest_ends).binding


# ---------------------------------------------------------------- raw timing


@dataclass(frozen=True)
class TimingConfig:
    """Raw (cuRobo / TiPToP) timing.

    time_dilation_factor: f in (0, 1]; the limit-saturating time step is divided by f (TiPToP: 0.2).
    control_dt: spacing of the output samples (s); the duration is rounded up to a multiple of it.
    velocity_scale, acceleration_scale, jerk_scale: fractions of the Franka limits to time against.
    """

    time_dilation_factor: float = TIPTOP_TIME_DILATION
    control_dt: float = 0.01
    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    jerk_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.time_dilation_factor <= 1.0:
            raise ConfigError(
                f"TimingConfig.time_dilation_factor must be in (0, 1], got {self.time_dilation_factor}"
            )
        if not 0.0 < self.control_dt <= 0.1:
            raise ConfigError(f"TimingConfig.control_dt must be in (0, 0.1] s, got {self.control_dt}")
        for name in ("velocity_scale", "acceleration_scale", "jerk_scale"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"TimingConfig.{name} must be in (0, 1], got {getattr(self, name)}")

    def limits(self, base: JointLimits = LIMITS) -> JointLimits:
        """The limits timing works against: `base` scaled by the three scales."""
        return JointLimits(
            q_min=base.q_min,
            q_max=base.q_max,
            v_max=base.v_max * self.velocity_scale,
            a_max=base.a_max * self.acceleration_scale,
            j_max=base.j_max * self.jerk_scale,
        )


def min_jerk_profile(q: np.ndarray) -> np.ndarray:
    """Re-space a geometric path (n, 7) so that uniform time steps follow a rest-to-rest quintic.

    The path is parameterised by joint-space arc length (piecewise linear between waypoints) and
    sampled at s(u) = 10u^3 - 15u^4 + 6u^5 for n uniform u in [0, 1]. Use for paths without a time
    profile (e.g. sampling-based planners); trajectory-optimiser output is already timed.
    """
    q = _check_path(q)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    if arc[-1] <= 0:
        return q.copy()
    u = np.linspace(0.0, 1.0, len(q))
    s = (10 * u**3 - 15 * u**4 + 6 * u**5) * arc[-1]
    return np.stack([np.interp(s, arc, q[:, j]) for j in range(7)], axis=1)


def waypoint_dt(q: np.ndarray, config: TimingConfig | None = None, limits: JointLimits = LIMITS) -> float:
    """The dilated uniform time step (s) of waypoints q (n, 7); the duration is a multiple of control_dt."""
    cfg = config or TimingConfig()
    dt_star = min_uniform_dt(q, cfg.limits(limits))
    steps = max(1, math.ceil((len(q) - 1) * dt_star / cfg.time_dilation_factor / cfg.control_dt - 1e-9))
    return steps * cfg.control_dt / (len(q) - 1)


def time_scale(
    q_path: np.ndarray,
    config: TimingConfig | None = None,
    limits: JointLimits = LIMITS,
    profile: Literal["as_is", "min_jerk"] = "as_is",
) -> TimedTrajectory:
    """Raw timing of waypoints q_path (n, 7): limit-saturating uniform step, dilated, sampled at control_dt.

    profile: "as_is" treats the waypoints as samples at uniform times (trajectory-optimiser
    output); "min_jerk" first re-spaces a geometric path with `min_jerk_profile`. Returns the
    timed trajectory from t = 0, at rest at both ends; a path that does not move gets one
    control step. The waypoints' finite-difference limit ratios at the chosen step are at most
    the dilation factor f (velocity), f^2 (acceleration) and f^3 (jerk), and one of them is at
    that bound up to the rounding of the duration to whole control steps.
    """
    cfg = config or TimingConfig()
    q = _check_path(q_path)
    if profile == "min_jerk":
        q = min_jerk_profile(q)
    elif profile != "as_is":
        raise InputError(f"profile must be 'as_is' or 'min_jerk', got {profile!r}")
    dt = waypoint_dt(q, cfg, limits)
    t_knots = dt * np.arange(len(q))
    spline = CubicSpline(t_knots, q, axis=0, bc_type=((1, np.zeros(7)), (1, np.zeros(7))))
    steps = round(t_knots[-1] / cfg.control_dt)
    t = np.arange(steps + 1) * cfg.control_dt
    q_t = np.asarray(spline(np.minimum(t, t_knots[-1])))
    q_t[0], q_t[-1] = q[0], q[-1]  # the endpoints exactly
    return TimedTrajectory(t, q_t)
