"""Retiming: the paper's time scaling of fixed paths, optimised against c_traj (paper, "Retiming"
and appendix "Retiming").

The operator is planner-agnostic: it takes the geometric paths of a plan's strokes as plain
arrays (a stroke runs from one gripper event to the next) and any object with a
``c_traj(q (B, T, 7), t (B, T)) -> (B,)`` method (`CostModel`: a `TrajectoryCost` or a
reference-model bundle), and returns timed trajectories as plain arrays.

**The path** gamma: [0, 1] -> C of one stroke is the polyline through its waypoints in joint
space, parameterised by normalised arc length: s_i = (cumulative Euclidean joint-space distance
to waypoint i) / L, with L the total length in rad. Consecutive duplicate waypoints are dropped.
Then ||gamma'(s)|| = L everywhere, and gamma(s) for any s lies on the polyline. Give dense
waypoints (e.g. the planner's control-rate samples): a coarse polyline has corners whose
finite-difference accelerations at the control timestep are large.

**The time scaling** s: [0, tau] -> [0, 1] divides the path into M = 64 equal arc-length
intervals and gives interval m the duration dt_m = tau alpha_m(theta), with
alpha = softmax(tanh(theta)) (so the ratio of any two durations is at most e^2). Writing
tau_0 = 0, tau_m = dt_1 + ... + dt_m, s is the monotone piecewise-cubic Hermite interpolant
(PCHIP) through the knots (tau_m, m / M). torch has no PCHIP, so it is written here: the knot
slopes are Fritsch-Carlson's shape-preserving estimates as in scipy's `PchipInterpolator` (a
weighted harmonic mean of the neighbouring secants inside, a one-sided three-point estimate
clipped at zero at the ends), and everything is differentiable with respect to theta and tau.

**The objective** of a candidate (theta, tau) is

    c_traj(xi) + lambda_boundary ((v_start - v_grip)^2 + (v_end - v_grip)^2),

where xi samples gamma(s(t)) at the 15 Hz frames t = k / 15 (k = 0 .. floor(15 tau)) and at
the end tau, and the boundary speeds are the joint-space speed v(t) = ||gamma'(s(t))|| s_dot(t)
averaged over the first and the last 15 Hz frame interval:
v_start = 15 L s(1/15), v_end = 15 L (1 - s(tau - 1/15)). That is what a speed measured from
15 Hz frames next to a gripper event sees (how v_grip = 0.07 rad/s was measured on the
reference). A stroke that joins several planner segments (a transit and the approach after it)
also gets lambda_boundary (v_j - v_grip)^2 at each junction j, v_j the mean speed of the timing
interval holding it (`junction_speeds`): the paper retimes every segment with the penalty at
both of its ends. Without it the short approach at the end of a stroke was crossed at transit
speed and braked only in the last frame; on plate seed 0 the plush under the palm was then
squashed with 52 N at the grasp (over the executor's 40 N) against 31 N with it (raw: 30 N).

**Limit penalty** (not in the paper, which only rejects candidates after optimisation):
lambda_limit sum_k relu(r_k - margin)^2 is added to the optimised objective, r_k being the peak
ratio over joints of |v| / v_max at control sample k and of |a| / a_max of the executor's cubic
spline through the samples (`limit_penalty`, `spline_accelerations`). Without it c_traj drives
the time fractions of neighbouring intervals apart (adjacent ratios near e^2): the speed
jitters between 15 Hz frames, which the encoder cannot see but the limits can. Measured on the
6 strokes of bench/bench_retime.py with the demo model (150 iterations): 91 % of the
candidates broke the acceleration limit (median peak ratio 1.7 by finite differences at the
control step) and the uniform slow-down fallback then pulled boundary speeds far under v_grip;
with the penalty all 96 passed the executed check, median c_traj 3.4 -> 4.3, boundary speeds
0.08 rad/s. Set lambda_limit = 0 for the paper's objective alone.

**Optimisation**: Adam from `n_candidates` = 16 initial durations per stroke, log-spaced over
[T0 / spread, T0 spread] around the nominal duration T0 = L / `nominal_speed`, theta = 0
(constant path speed). The learning rate for tau applies to log tau (so a step changes tau by
about 3.75 % at most, and tau stays positive); log tau is also clipped to
[min_duration, max_duration]. All strokes and all candidates form one batch (B = strokes x 16).
Each iteration scores the batch's 15 Hz frames directly (``c_traj_resampled`` when the model
has it: the frames are already on the encoder's grid) in a few groups of rows of similar
duration (`frame_groups`), so that a short candidate is not padded to the longest one; group
widths and row counts are rounded (`group_width`, `group_rows`), so that shapes repeat between
iterations and the convolution kernels prepared for them are reused.

**Candidate selection**: each candidate's duration is rounded up to whole control steps (a
uniform slow-down, which only lowers speeds and accelerations), it is sampled at `control_dt`
and checked the way it will be executed and re-checked by the planner: a cubic spline through
the control samples, velocities and accelerations by finite differences on a 2 ms grid
(`executed_limit_ratios`; the finite differences of the 0.01 s samples themselves read the
spline's acceleration peaks up to ~1.5x too low), piece by piece between the control samples
nearest the stroke's junctions (`junction_samples`; the planner splits the stroke there and
fits each piece a spline of its own, which differs from the whole stroke's near its ends). It
is rejected over `accept_ratio` (0.95) of a limit. Survivors are sampled at exactly 15 Hz and
ranked by c_traj; the lowest is returned with its junction samples. If none survives, the
candidate of lowest c_traj is slowed down uniformly (tau multiplied by max(velocity ratio,
sqrt(acceleration ratio)) / accept_ratio times `fallback_growth`) until it passes, so a
limit-violating trajectory is never returned.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor, nn

from datafarm.errors import ConfigError, InputError, PlanningError
from datafarm.planning.feasibility import derivative_grid
from datafarm.planning.timing import TimedTrajectory
from datafarm.rates import F_HZ
from datafarm.robot.limits import LIMITS, JointLimits

SCHEDULES = ("paper", "halving")
INITIAL_PROFILES = ("constant", "min_jerk")
DEFAULT_V_GRIP = 0.07  # rad/s, the paper's mean joint speed next to gripper events in DROID
TIME_TOL = 1e-9  # s; a duration within this of k / F or k dt counts as exactly on the grid
MIN_STEP = 1e-9  # rad; consecutive waypoints closer than this are duplicates
# A c_traj call costs about as much as this many extra padded frame slots (encoder forward and
# backward on the CPU): the trade-off `frame_groups` makes between padding and more calls.
GROUP_OVERHEAD_FRAMES = 768
GROUP_WIDTH_QUANTUM = 8  # frames; the finest step of group widths


@runtime_checkable
class CostModel(Protocol):
    """Anything with a differentiable c_traj of timed trajectories (q (B, T, 7), t (B, T)) -> (B,).

    It may also carry ``v_grip`` (rad/s), the reference's speed at gripper events.
    """

    def c_traj(self, q: Tensor, t: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class RetimeConfig:
    """Retiming settings; the defaults are the paper's where it gives them.

    n_intervals (M), n_candidates, iterations, lr_theta, lr_tau (applied to log tau),
    lambda_boundary: the paper's. v_grip: the boundary-speed target (rad/s); None takes the
    cost model's ``v_grip`` if it has one, else 0.07 rad/s (the paper's).
    nominal_speed (rad/s of joint-space path speed; the reference's median interior speed is
    about 0.3), duration_spread, min_duration, max_duration (s): the initial durations and the
    range of tau. control_dt (s): the control timestep the limits are checked at (this
    project's planner samples at 0.01 s). velocity_scale, acceleration_scale: fractions of the
    Franka limits to check against. lambda_limit, limit_margin: the limit penalty added to the
    optimised objective (not the paper's; see the module docstring, "Limit penalty"); 0
    switches it off. fallback_growth, max_fallback_steps: the slow-down used when no
    candidate satisfies the limits. fs: the encoder rate F.

    schedule: "paper" (all n_candidates for `iterations` Adam steps) or "halving" (successive
    halving with early stopping, `optimise_halving`): stage k runs stage_iterations[k] steps
    on the best stage_keep[k] candidates of each stroke by the optimised objective (the first
    stage keeps all), and the last stage stops once every surviving candidate's objective has
    improved by less than plateau_tol (relative) over plateau_window steps.

    initial_profile: the time fractions every candidate starts from: "constant" (theta = 0,
    constant path speed: the paper's) or "min_jerk" (`initial_theta`: a minimum-jerk pace, slow
    near both gripper events and fastest mid-stroke, within the e^2 ratio the parameterisation
    allows). `RetimeConfig.fast()` is the measured fast preset (see its docstring).
    """

    n_intervals: int = 64
    n_candidates: int = 16
    iterations: int = 500
    lr_theta: float = 0.08
    lr_tau: float = 0.0375
    lambda_boundary: float = 50.0
    v_grip: float | None = None
    nominal_speed: float = 0.3
    duration_spread: float = 2.0
    min_duration: float = 0.5
    max_duration: float = 30.0
    control_dt: float = 0.01
    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    lambda_limit: float = 100.0
    limit_margin: float = 0.85
    check_dt: float = 0.002
    accept_ratio: float = 0.95
    fallback_growth: float = 1.05
    max_fallback_steps: int = 60
    fs: float = F_HZ
    schedule: str = "paper"
    stage_iterations: tuple[int, ...] = (60, 60, 180)
    stage_keep: tuple[int, ...] = (16, 4, 1)
    plateau_window: int = 20
    plateau_tol: float = 1e-3
    initial_profile: str = "constant"

    @classmethod
    def fast(cls) -> RetimeConfig:
        """The fast preset: successive halving 16 -> 4 -> 1 candidates per stroke over 30 / 50 /
        100 Adam steps, twice the paper's learning rates, minimum-jerk start. About 10x fewer
        candidate-steps than the paper's 16 x 500 (8.2x less wall time on bench_retime's 6
        strokes with the demo's Fisher-trained model, 1 thread); the selected c_traj was 6.9 %
        higher on average (22 % on the worst stroke), boundary speeds within 0.05 rad/s of
        v_grip (the paper's schedule: 0.04), no limit violations. For comparison, the paper's
        schedule started from "min_jerk" instead of "constant" changed its own selected c_traj
        by -6 % on average (-21 % to +16 % per stroke): differences of this size are within
        the optimisation's sensitivity to where it starts. On the 7 strokes of a real `plate`
        plan (seed 0, the same model) the trade is worse: retiming took 47 s against 187 s
        (3.9x, both on contended cores), the selected c_traj was 1.5x the paper schedule's on
        average (1.08-1.97x; all of them under 2, far under the model's p90), and two strokes
        ended 0.06-0.075 rad/s off v_grip (the paper's: at most 0.034). It is an option, not
        the default.
        """
        return cls(
            schedule="halving", stage_iterations=(30, 50, 100), stage_keep=(16, 4, 1),
            lr_theta=0.16, lr_tau=0.075, initial_profile="min_jerk",
        )  # fmt: skip

    def __post_init__(self) -> None:
        for name, low in (
            ("n_intervals", 2),
            ("n_candidates", 1),
            ("iterations", 0),
            ("max_fallback_steps", 1),
        ):
            if getattr(self, name) < low:
                raise ConfigError(f"RetimeConfig.{name} must be >= {low}, got {getattr(self, name)}")
        for name in ("lr_theta", "lr_tau", "nominal_speed", "fs"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RetimeConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.check_dt <= self.control_dt or not 0.0 < self.accept_ratio <= 1.0:
            raise ConfigError(
                f"RetimeConfig needs 0 < check_dt <= control_dt and accept_ratio in (0, 1], got "
                f"{self.check_dt}, {self.accept_ratio}"
            )
        if not self.lambda_limit >= 0 or not 0.0 < self.limit_margin <= 1.0:
            raise ConfigError(
                f"RetimeConfig needs lambda_limit >= 0 and limit_margin in (0, 1], got "
                f"{self.lambda_limit}, {self.limit_margin}"
            )
        if not self.lambda_boundary >= 0 or (self.v_grip is not None and not self.v_grip >= 0):
            raise ConfigError("RetimeConfig: lambda_boundary and v_grip must be >= 0")
        if not self.duration_spread >= 1 or not self.fallback_growth > 1:
            raise ConfigError("RetimeConfig: duration_spread must be >= 1 and fallback_growth > 1")
        if not 2.0 / self.fs <= self.min_duration < self.max_duration:
            raise ConfigError(
                f"RetimeConfig needs 2 / fs <= min_duration < max_duration, got {self.min_duration}, "
                f"{self.max_duration} (fs = {self.fs})"
            )
        if not 0.0 < self.control_dt <= 0.1:
            raise ConfigError(f"RetimeConfig.control_dt must be in (0, 0.1] s, got {self.control_dt}")
        for name in ("velocity_scale", "acceleration_scale"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"RetimeConfig.{name} must be in (0, 1], got {getattr(self, name)}")
        if self.schedule not in SCHEDULES:
            raise ConfigError(f"RetimeConfig.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        its, keep = tuple(self.stage_iterations), tuple(self.stage_keep)
        if self.schedule == "halving" and (
            not its or len(its) != len(keep) or min(its) < 1 or keep[0] != self.n_candidates
            or any(b > a for a, b in itertools.pairwise(keep)) or keep[-1] < 1
        ):  # fmt: skip
            raise ConfigError(
                "RetimeConfig: the halving schedule needs stage_iterations >= 1 and stage_keep of the same "
                f"length, non-increasing from n_candidates to >= 1; got {its} and {keep}"
            )
        if self.initial_profile not in INITIAL_PROFILES:
            raise ConfigError(
                f"RetimeConfig.initial_profile must be one of {INITIAL_PROFILES}, "
                f"got {self.initial_profile!r}"
            )
        if self.plateau_window < 1 or not self.plateau_tol >= 0:
            raise ConfigError("RetimeConfig: plateau_window must be >= 1 and plateau_tol >= 0")


PRESETS = ("paper", "fast")


def retime_preset(name: str) -> RetimeConfig:
    """The RetimeConfig of a named preset: "paper" (the defaults) or "fast" (`RetimeConfig.fast`)."""
    if name not in PRESETS:
        raise ConfigError(f"--retime must be one of {list(PRESETS)}, got {name!r}")
    return RetimeConfig.fast() if name == "fast" else RetimeConfig()


# ---------------------------------------------------------------- the time scaling


def time_fractions(theta: Tensor) -> Tensor:
    """alpha = softmax(tanh(theta)) along the last axis: theta (..., M) -> (..., M), sums to 1."""
    return torch.softmax(torch.tanh(theta), dim=-1)


def timing_knots(alpha: Tensor, tau: Tensor) -> Tensor:
    """Knot times (tau_0 = 0, ..., tau_M = tau): alpha (B, M), tau (B,) -> (B, M + 1).

    The last knot is set to tau itself (not the rounded cumulative sum), so s(tau) = 1 exactly.
    """
    inner = torch.cumsum(alpha[:, :-1], dim=-1)  # (B, M - 1)
    ends = torch.ones_like(alpha[:, :2])
    frac = torch.cat([ends[:, :1] * 0.0, inner, ends[:, 1:]], dim=-1)  # (B, M + 1)
    return tau[:, None] * frac


def _edge_slope(h0: Tensor, h1: Tensor, d0: Tensor, d1: Tensor) -> Tensor:
    """One-sided three-point end slope, set to 0 where its sign differs from the end secant d0.

    (scipy's other clip, to 3 d0 where the secants change sign, cannot happen for increasing data.)
    """
    d = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
    return d.clamp_min(0.0)


def pchip_slopes(x: Tensor, y: Tensor) -> Tensor:
    """Fritsch-Carlson monotone knot slopes for strictly increasing x and y (B, K + 1), K >= 2.

    Inside: the weighted harmonic mean of the two neighbouring secants (weights 2h_k + h_{k-1}
    and h_k + 2h_{k-1}), as scipy's `PchipInterpolator`; at the ends `_edge_slope`.
    Returns (B, K + 1).
    """
    h = x[:, 1:] - x[:, :-1]  # (B, K)
    delta = (y[:, 1:] - y[:, :-1]) / h  # (B, K) secants, all > 0
    w1 = 2.0 * h[:, 1:] + h[:, :-1]
    w2 = h[:, 1:] + 2.0 * h[:, :-1]
    inner = (w1 + w2) / (w1 / delta[:, :-1] + w2 / delta[:, 1:])  # (B, K - 1)
    first = _edge_slope(h[:, 0], h[:, 1], delta[:, 0], delta[:, 1])
    last = _edge_slope(h[:, -1], h[:, -2], delta[:, -1], delta[:, -2])
    return torch.cat([first[:, None], inner, last[:, None]], dim=-1)


def pchip_eval(x: Tensor, y: Tensor, d: Tensor, t: Tensor) -> Tensor:
    """The cubic Hermite interpolant through knots (x, y) with slopes d (B, K + 1) at t (B, N).

    Times outside [x_0, x_K] are clamped to it. Differentiable in x, y, d (the interval index of
    each t is piecewise constant and not differentiated). Returns (B, N).
    """
    K = x.shape[-1] - 1
    j = torch.searchsorted(x.detach().contiguous(), t.detach().contiguous(), right=True) - 1
    j = j.clamp(0, K - 1)  # (B, N) interval of each t
    x0, x1 = torch.gather(x, 1, j), torch.gather(x, 1, j + 1)
    y0, y1 = torch.gather(y, 1, j), torch.gather(y, 1, j + 1)
    d0, d1 = torch.gather(d, 1, j), torch.gather(d, 1, j + 1)
    h = x1 - x0
    u = ((t - x0) / h).clamp(0.0, 1.0)
    u2 = u * u
    u3 = u2 * u
    return (
        (2 * u3 - 3 * u2 + 1) * y0 + (u3 - 2 * u2 + u) * h * d0 + (3 * u2 - 2 * u3) * y1 + (u3 - u2) * h * d1
    )


def time_scaling(theta: Tensor, tau: Tensor, t: Tensor) -> Tensor:
    """s_{theta, tau}(t) in [0, 1]: theta (B, M), tau (B,), t (B, N) seconds -> (B, N)."""
    x = timing_knots(time_fractions(theta), tau)  # (B, M + 1)
    M = theta.shape[-1]
    y = (torch.arange(M + 1, dtype=x.dtype, device=x.device) / M).expand_as(x)
    return pchip_eval(x, y, pchip_slopes(x, y), t)


# ---------------------------------------------------------------- the path


@dataclass(frozen=True, eq=False)
class ArcLengthPath:
    """Polylines gamma_b in joint space parameterised by normalised arc length, one per row.

    q: (B, n, 7) waypoints, rows padded by repeating their last waypoint; s: (B, n) normalised
    arc length of each waypoint (0 .. 1, padded with 1); n: (B,) int64 valid waypoints (>= 2);
    length: (B,) total joint-space length L (rad), so ||gamma_b'(s)|| = L_b; junctions: (B, J)
    normalised arc length of the junctions between the planner segments a stroke joins (NaN
    where a row has fewer; J may be 0).
    """

    q: Tensor
    s: Tensor
    n: Tensor
    length: Tensor
    junctions: Tensor

    def rows(self, index: Tensor) -> ArcLengthPath:
        """The paths of rows `index` (R,) -> a path of R rows."""
        return ArcLengthPath(
            self.q[index], self.s[index], self.n[index], self.length[index], self.junctions[index]
        )

    def __call__(self, s: Tensor) -> Tensor:
        """gamma(s) for s (B, N) in [0, 1] -> (B, N, 7); linear in s between waypoints."""
        B, N = s.shape
        idx = torch.searchsorted(self.s, s.detach().contiguous(), right=True) - 1
        idx = torch.minimum(idx.clamp_min(0), (self.n - 2)[:, None])  # (B, N) segment of each s
        s0, s1 = torch.gather(self.s, 1, idx), torch.gather(self.s, 1, idx + 1)
        w = ((s - s0) / (s1 - s0)).clamp(0.0, 1.0)  # (B, N)
        # Whole waypoint rows of the flattened (B n, 7) table: faster than a gather per joint.
        flat = (idx + self.q.shape[1] * torch.arange(B, device=idx.device)[:, None]).reshape(-1)  # (B N,)
        q_flat = self.q.reshape(-1, 7)
        q0 = q_flat.index_select(0, flat).view(B, N, 7)
        q1 = q_flat.index_select(0, flat + 1).view(B, N, 7)
        return q0 + w[..., None] * (q1 - q0)


def _clean_stroke(index: int, q: np.ndarray) -> np.ndarray:
    """Waypoints (n, 7) of stroke `index`, checked, without consecutive duplicates (last kept)."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 7 or q.shape[0] < 2:
        raise InputError(f"stroke {index}: expected waypoints (n >= 2, 7), got {q.shape}")
    if not np.isfinite(q).all():
        raise InputError(
            f"stroke {index}: waypoint {int(np.argmax(~np.isfinite(q).all(axis=1)))} is not finite"
        )
    with np.errstate(over="ignore"):
        steps = np.linalg.norm(np.diff(q, axis=0), axis=1)  # (n - 1,)
    if not np.isfinite(steps.sum()):
        raise InputError(
            f"stroke {index}: joint-space length overflows (waypoints up to {np.abs(q).max():.3g} rad)"
        )
    keep = np.concatenate([[True], steps > MIN_STEP])
    out = q[keep]
    out[-1] = q[-1]  # the end configuration (a gripper event) is kept exactly
    if len(out) < 2:
        raise InputError(f"stroke {index} does not move (joint-space length < {MIN_STEP} rad)")
    return out


def junction_fractions(q: np.ndarray, junctions: Sequence[int]) -> np.ndarray:
    """Normalised arc length (J,) of waypoint indices `junctions` of a stroke q (n, 7)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    k = np.asarray(junctions, dtype=np.int64)
    if k.size and (k.min() <= 0 or k.max() >= len(q) - 1):
        raise InputError(f"junction indices must lie inside the stroke (0, {len(q) - 1}), got {list(k)}")
    return arc[k] / arc[-1]


def arc_length_path(
    strokes: Sequence[np.ndarray],
    dtype: torch.dtype = torch.float64,
    device: torch.device | None = None,
    junctions: Sequence[Sequence[int]] | None = None,
) -> ArcLengthPath:
    """Arc-length polylines of strokes, each (n_i, 7) waypoints -> `ArcLengthPath` of len(strokes)
    rows. junctions: per stroke, the waypoint indices where one planner segment ends and the next
    begins (none by default)."""
    if len(strokes) == 0:
        raise InputError("retime needs at least one stroke")
    if junctions is not None and len(junctions) != len(strokes):
        raise InputError(f"got junctions for {len(junctions)} strokes, expected {len(strokes)}")
    clean = [_clean_stroke(i, q) for i, q in enumerate(strokes)]  # checks every stroke first
    # Indices refer to the strokes as given; arc fractions do not change when duplicates go.
    fracs = [
        junction_fractions(np.asarray(q, dtype=np.float64), junctions[i] if junctions else [])
        for i, q in enumerate(strokes)
    ]
    J = max((len(f) for f in fracs), default=0)
    junction_s = np.full((len(strokes), J), np.nan)
    for i, f in enumerate(fracs):
        junction_s[i, : len(f)] = f
    n_max = max(len(q) for q in clean)
    q_pad = np.stack([np.concatenate([q, np.repeat(q[-1:], n_max - len(q), axis=0)]) for q in clean])
    step = np.linalg.norm(np.diff(q_pad, axis=1), axis=2)  # (S, n - 1); 0 on padding
    arc = np.concatenate([np.zeros((len(clean), 1)), np.cumsum(step, axis=1)], axis=1)  # (S, n)
    length = arc[:, -1]
    s = arc / length[:, None]
    for b, q in enumerate(clean):
        s[b, len(q) - 1 :] = 1.0  # exactly 1 at the end and on the padding

    def tensor(a: np.ndarray, dt: torch.dtype = dtype) -> Tensor:
        return torch.as_tensor(a, dtype=dt, device=device)

    n = tensor(np.array([len(q) for q in clean]), torch.int64)
    return ArcLengthPath(tensor(q_pad), tensor(s), n, tensor(length), tensor(junction_s))


def split_strokes(q: np.ndarray, events: Sequence[int]) -> list[np.ndarray]:
    """Split a plan's waypoints q (T, 7) at gripper-event waypoint indices into strokes.

    The waypoint of an event ends one stroke and starts the next. Events must be strictly
    increasing and inside (0, T - 1); returns len(events) + 1 arrays.
    """
    q = np.asarray(q, dtype=np.float64)
    cuts = [0, *[int(e) for e in events], len(q) - 1]
    for i, (a, b) in enumerate(itertools.pairwise(cuts)):
        if not a < b:
            raise InputError(f"split_strokes: cut {i + 1} at index {b} is not after index {a} (T = {len(q)})")
    return [q[a : b + 1] for a, b in itertools.pairwise(cuts)]


# ---------------------------------------------------------------- the objective


class ObjectiveTerms(NamedTuple):
    """Per-row terms of the retiming objective, each (B,)."""

    total: Tensor
    c_traj: Tensor
    v_start: Tensor
    v_end: Tensor


def frame_counts(tau: Tensor, fs: float = F_HZ) -> Tensor:
    """Number of 15 Hz frames k / fs in [0, tau] of each row: floor(fs tau) + 1, tau (B,) -> (B,) int64."""
    return torch.floor(tau.detach() * fs + TIME_TOL).to(torch.int64) + 1


def frame_times(tau: Tensor, fs: float = F_HZ) -> Tensor:
    """The 15 Hz sample times of each row: k / fs for k = 0 .. floor(fs tau), then tau.

    tau: (B,) (detached). Rows are padded by repeating tau. Returns (B, N).
    """
    tau = tau.detach()
    n = frame_counts(tau, fs)  # (B,) frames in [0, tau]
    k = torch.arange(int(n.max()) + 1, dtype=tau.dtype, device=tau.device)
    return torch.minimum(k[None, :] / fs, tau[:, None])  # (B, N)


def group_width(n: int) -> int:
    """The padded width (frames) of a group whose longest row has n frames: n rounded up to a
    multiple of max(8, 2^(floor(log2 n) - 2)) (8 up to 64 frames, then steps of 12.5-25 %)."""
    step = max(GROUP_WIDTH_QUANTUM, 2 ** (max(int(n), 1).bit_length() - 3))
    return -(-int(n) // step) * step


def group_rows(rows: np.ndarray) -> np.ndarray:
    """Rows a group is padded to (with copies of its last row): 1, or rows rounded up to even."""
    return np.where(rows == 1, 1, rows + rows % 2)


class FrameGroup(NamedTuple):
    """Rows scored in one c_traj call: their indices (R,), the padded width (frames) and the
    padded number of rows (`group_rows`)."""

    rows: np.ndarray
    width: int
    padded_rows: int


def frame_groups(n: np.ndarray, overhead: int = GROUP_OVERHEAD_FRAMES) -> list[FrameGroup]:
    """Rows grouped by frame count for separate c_traj calls, covering 0 .. B - 1 once each.

    n: (B,) frames per row. Groups are runs of the rows sorted by n, padded to `group_width`
    of their longest row and to `group_rows` rows; the runs minimise the sum over groups of
    (overhead + padded rows * width) frame slots (dynamic programming), i.e. padding against
    the fixed cost of a call. The coarse widths and even row counts make group shapes repeat
    from one Adam iteration to the next, so the convolution kernels prepared for a shape are
    reused (preparing one costs about as much as 5,000 frame slots).
    """
    order = np.argsort(n, kind="stable")
    width = np.array([group_width(x) for x in n[order]])  # (B,) width if the group ended here
    B = len(order)
    best = np.zeros(B + 1)  # best[j]: cheapest cover of the first j sorted rows
    start = np.zeros(B + 1, dtype=np.int64)
    first = np.arange(B)
    for j in range(1, B + 1):  # the last group is sorted rows i .. j - 1
        total = best[:j] + overhead + group_rows(j - first[:j]) * width[j - 1]
        start[j] = int(np.argmin(total))
        best[j] = total[start[j]]
    groups, j = [], B
    while j > 0:
        i = int(start[j])
        groups.append(FrameGroup(order[i:j], int(width[j - 1]), int(group_rows(np.array(j - i)))))
        j = i
    return groups[::-1]


def c_traj_of_frames(model: CostModel, q: Tensor, t: Tensor, n: Tensor) -> Tensor:
    """c_traj (B,) of rows sampled at their 15 Hz frames, in groups of similar length.

    q: (B, N, 7) at t: (B, N) = `frame_times` (frames k / fs, then the end tau, padded with tau);
    n: (B,) frames per row (`frame_counts`). A model with ``c_traj_resampled`` (on the 15 Hz
    grid) gets the n frames and their mask: the same value as ``c_traj(q, t)``, whose
    resampling would return those frames (up to rounding), without it. Rows are scored in the
    groups of `frame_groups`, each cut to its own width, so short candidates carry little
    padding of long ones; the copies that pad a group's rows are scored and dropped.
    """
    on_grid = getattr(model, "c_traj_resampled", None)
    groups = frame_groups(n.cpu().numpy())
    extra = max(g.width for g in groups) + 1 - q.shape[1]
    if extra > 0:  # padded widths may pass the last column: repeat it (masked padding, or at tau)
        q = torch.cat([q, q[:, -1:].expand(-1, extra, -1)], dim=1)
        t = torch.cat([t, t[:, -1:].expand(-1, extra)], dim=1)
    parts = []
    for g in groups:
        rows = np.concatenate([g.rows, np.repeat(g.rows[-1:], g.padded_rows - len(g.rows))])
        index = torch.as_tensor(rows, device=q.device)
        if on_grid is not None:
            mask = torch.arange(g.width, device=q.device)[None, :] < n[index][:, None]  # (R, width)
            c = on_grid(q[index, : g.width], mask)
        else:
            c = model.c_traj(q[index, : g.width + 1], t[index, : g.width + 1])
        parts.append(c[: len(g.rows)])
    order = torch.as_tensor(np.concatenate([g.rows for g in groups]), device=q.device)
    return torch.cat(parts)[torch.argsort(order)]


def retiming_objective(
    theta: Tensor,
    tau: Tensor,
    path: ArcLengthPath,
    model: CostModel,
    lambda_boundary: float = 50.0,
    v_grip: float = DEFAULT_V_GRIP,
    fs: float = F_HZ,
) -> ObjectiveTerms:
    """c_traj(xi_{theta, tau}) + lambda_boundary ((v_start - v_grip)^2 + (v_end - v_grip)^2
    + sum_j (v_j - v_grip)^2).

    theta: (B, M); tau: (B,) seconds (> 2 / fs); path: B rows. xi samples gamma(s(t)) at
    `frame_times`; v_start / v_end are the joint-space speeds averaged over the first / last
    1 / fs seconds; v_j those at the junctions of the planner segments the stroke joins
    (`junction_speeds`: the paper retimes each segment with the boundary penalty at both of its
    ends). Differentiable with respect to theta and tau.
    """
    t = frame_times(tau, fs)  # (B, N)
    # The start of the last frame interval moves with tau (a differentiated sample time).
    t_end = (tau - 1.0 / fs)[:, None]  # (B, 1)
    s = time_scaling(theta, tau, torch.cat([t.to(tau.dtype), t_end], dim=1))  # (B, N + 1)
    q = path(s[:, :-1])  # (B, N, 7)
    c = c_traj_of_frames(model, q, t, frame_counts(tau, fs))  # (B,)
    v_start = path.length * fs * s[:, 1]
    v_end = path.length * fs * (1.0 - s[:, -1])
    boundary = (v_start - v_grip) ** 2 + (v_end - v_grip) ** 2
    if path.junctions.shape[1]:
        boundary = boundary + ((junction_speeds(theta, tau, path) - v_grip) ** 2).nansum(-1)
    return ObjectiveTerms(c + lambda_boundary * boundary, c, v_start, v_end)


def junction_speeds(theta: Tensor, tau: Tensor, path: ArcLengthPath) -> Tensor:
    """Joint-space speed (B, J) at each junction of a stroke's planner segments: the mean speed
    L / (M tau alpha_m) of the timing interval m holding it (NaN where a row has no junction)."""
    M = theta.shape[-1]
    m = torch.nan_to_num(path.junctions * M, nan=0.0).floor().clamp(0, M - 1).to(torch.int64)
    alpha = torch.gather(time_fractions(theta), 1, m)  # (B, J)
    v = path.length[:, None] / (M * tau[:, None] * alpha)
    return torch.where(torch.isnan(path.junctions), torch.nan, v)


# ---------------------------------------------------------------- optimisation


# The second derivatives M of an interpolating cubic spline through uniform samples solve
# (M[i-1] + 4 M[i] + M[i+1]) / 6 = (second difference / h^2)[i] inside; the inverse of that
# Toeplitz system is a convolution with sqrt(3) (sqrt(3) - 2)^|k|, which falls by 3.7x per
# sample, so 9 taps give the spline's knot accelerations (its peaks: M is linear between
# knots) from the finite-difference ones to 0.1 %.
_SPLINE_TAPS = 4
_SPLINE_KERNEL = tuple(
    math.sqrt(3.0) * (math.sqrt(3.0) - 2.0) ** abs(k) for k in range(-_SPLINE_TAPS, _SPLINE_TAPS + 1)
)


def spline_accelerations(a: Tensor, valid: Tensor) -> Tensor:
    """Knot accelerations of the cubic spline through uniform samples from their second
    differences a (B, K, 7) (K = N - 2, valid (B, K) bool): the convolution above, ends and
    padding treated as zero. Returns (B, K, 7).

    Written as a weighted sum of 9 shifted copies: torch's conv1d on a single channel of
    B x 7 long rows is several times slower on the CPU, forward and backward.
    """
    K = a.shape[1]
    x = torch.nn.functional.pad(a * valid[..., None], (0, 0, _SPLINE_TAPS, _SPLINE_TAPS))  # (B, K + 8, 7)
    y = torch.zeros_like(a)
    for k, w in enumerate(_SPLINE_KERNEL):
        y = y + w * x[:, k : k + K]
    return y * valid[..., None]


# A limit-penalty call costs about as much as this many extra padded control samples per row.
PENALTY_OVERHEAD_SAMPLES = 2000


def executed_sample_count(tau: Tensor, dt: float) -> Tensor:
    """Control samples (B,) int64 of each row once its tau (B,) is rounded up to whole steps of dt."""
    return torch.round(round_up_duration(tau.detach(), dt) / dt).to(torch.int64) + 1


def limit_ratio_samples(
    theta: Tensor, tau: Tensor, path: ArcLengthPath, config: RetimeConfig, width: int
) -> tuple[Tensor, Tensor]:
    """Peak ratios over joints of |v| / v_max (B, width - 1) and of the executor's spline |a| /
    a_max (B, width - 2) at the executed control samples of rows that have at most `width` of
    them (padding: zeros). Differentiable in theta and tau."""
    n = executed_sample_count(tau, config.control_dt)  # (B,)
    k = torch.arange(width, dtype=tau.dtype, device=tau.device)
    # The samples `check_candidates` executes: phases k / (n - 1) of the rounded-up duration,
    # here at spacing h = tau / (n - 1) (a little under control_dt, and differentiable in tau).
    # Sampling at k dt of the unrounded tau instead puts the samples at other phases of the
    # C1 time scaling, whose second derivative jumps at the knots: the accelerations the
    # penalty saw could then be 24 % under the executed ones.
    u = torch.clamp(k[None, :] / (n - 1)[:, None].to(tau.dtype), max=1.0)  # (B, N); padding repeats 1
    h = (tau / (n - 1).to(tau.dtype))[:, None, None]  # (B, 1, 1)
    q = path(time_scaling(theta, tau, u * tau[:, None]))  # (B, N, 7)
    limits = _scaled_limits(config)
    v_max = torch.tensor(limits.v_max, dtype=q.dtype, device=q.device)
    a_max = torch.tensor(limits.a_max, dtype=q.dtype, device=q.device)
    v = (q[:, 1:] - q[:, :-1]) / h  # (B, N - 1, 7)
    valid_a = k[None, :-2] < (n - 2)[:, None]  # padding's zero steps would fake a stop
    a = spline_accelerations((v[:, 1:] - v[:, :-1]) / h, valid_a)  # (B, N - 2, 7)
    return (v.abs() / v_max).amax(-1), (a.abs() / a_max).amax(-1)


def _limit_penalty_rows(
    theta: Tensor, tau: Tensor, path: ArcLengthPath, config: RetimeConfig, width: int
) -> Tensor:
    """`limit_penalty` of rows that have at most `width` executed control samples each: (B,)."""
    r_v, r_a = limit_ratio_samples(theta, tau, path, config, width)
    margin = config.limit_margin
    return (torch.relu(r_v - margin) ** 2).sum(-1) + (torch.relu(r_a - margin) ** 2).sum(-1)


def _penalty_groups(n: Tensor, rows: Tensor) -> list[tuple[Tensor, int]]:
    """`frame_groups` of the given rows (R,) int64 by executed sample count n (B,): (row indices, width)."""
    groups = frame_groups(n[rows].cpu().numpy(), PENALTY_OVERHEAD_SAMPLES)
    out = []
    for g in groups:
        index = rows[torch.as_tensor(g.rows, device=rows.device)]
        out.append((index, int(n[index].max())))
    return out


def limit_penalty(theta: Tensor, tau: Tensor, path: ArcLengthPath, config: RetimeConfig) -> Tensor:
    """sum_k relu(r_k - margin)^2 over the control-rate samples of each row, r_k being the peak
    ratio over joints of |v| / v_max (finite differences) and of |a| / a_max of the executor's
    cubic spline through the samples (`spline_accelerations`), at the samples `check_candidates`
    executes (tau rounded up to control steps; what it measures, up to the spline's end
    conditions): theta (B, M), tau (B,) -> (B,). Differentiable in theta and tau (the number of
    samples is not).

    Rows are evaluated in groups of similar sample count (`frame_groups`), so that the short
    strokes of a batch are not padded to the longest one. A first pass without autograd finds
    the rows that reach the margin anywhere; only those are evaluated again with the graph.
    The others' penalty and gradient are exactly zero, so the result is the same as evaluating
    every row with the graph, at the cost of a forward pass (most candidates stay under the
    margin for most iterations).
    """
    n = executed_sample_count(tau, config.control_dt)  # (B,)
    every = torch.arange(len(tau), device=tau.device)
    active = torch.zeros(len(tau), dtype=torch.bool, device=tau.device)
    with torch.no_grad():
        for index, width in _penalty_groups(n, every):
            r_v, r_a = limit_ratio_samples(theta[index], tau[index], path.rows(index), config, width)
            active[index] = torch.maximum(r_v.amax(-1), r_a.amax(-1)) > config.limit_margin
    out = torch.zeros(len(tau), dtype=tau.dtype, device=tau.device)
    rows = torch.nonzero(active)[:, 0]
    if len(rows) == 0:
        return out
    parts, order = [], []
    for index, width in _penalty_groups(n, rows):
        parts.append(_limit_penalty_rows(theta[index], tau[index], path.rows(index), config, width))
        order.append(index)
    return out.index_put((torch.cat(order),), torch.cat(parts))


def initial_durations(length: Tensor, config: RetimeConfig) -> Tensor:
    """Initial durations (S, C): C log-spaced values in [T0 / spread, T0 spread], T0 = L / nominal_speed.

    length: (S,) path lengths (rad). Clipped to [min_duration, max_duration].
    """
    expo = torch.linspace(-1.0, 1.0, config.n_candidates, dtype=length.dtype, device=length.device)
    if config.n_candidates == 1:
        expo = expo * 0.0
    tau = (length / config.nominal_speed)[:, None] * config.duration_spread ** expo[None, :]
    return tau.clamp(config.min_duration, config.max_duration)


class _Adam:
    """Adam on (theta (B, M), log tau (B,)) of B independent candidates, whose rows can be
    dropped between steps (`keep`) with their moment estimates, as if they had never shared a
    batch (the objective is a sum of per-row terms)."""

    def __init__(self, theta: Tensor, log_tau: Tensor, config: RetimeConfig) -> None:
        self.config = config
        self.bounds = math.log(config.min_duration), math.log(config.max_duration)
        self._start(theta, log_tau)

    def _start(self, theta: Tensor, log_tau: Tensor) -> None:
        self.theta = theta.detach().clone().requires_grad_(True)
        self.log_tau = log_tau.detach().clone().requires_grad_(True)
        self.opt = torch.optim.Adam(
            [
                {"params": [self.theta], "lr": self.config.lr_theta},
                {"params": [self.log_tau], "lr": self.config.lr_tau},
            ]
        )

    def step(self, path: ArcLengthPath, model: CostModel, v_grip: float) -> Tensor:
        """One Adam step on every row; returns each row's objective (B,) before the step."""
        cfg = self.config
        self.opt.zero_grad(set_to_none=True)
        tau = self.log_tau.exp()
        total = retiming_objective(self.theta, tau, path, model, cfg.lambda_boundary, v_grip, cfg.fs).total
        if cfg.lambda_limit > 0:
            total = total + cfg.lambda_limit * limit_penalty(self.theta, tau, path, cfg)
        # Rows are independent, so the gradient of the sum is each row's own gradient.
        total.sum().backward()
        self.opt.step()
        with torch.no_grad():
            self.log_tau.clamp_(*self.bounds)
        return total.detach()

    def keep(self, index: Tensor) -> None:
        """Continue with rows `index` (R,) only, their Adam moments and step count kept."""
        old = [self.theta, self.log_tau]
        state = [self.opt.state.get(p, {}) for p in old]
        self._start(self.theta[index], self.log_tau[index])
        for p, st in zip((self.theta, self.log_tau), state, strict=True):
            if st:
                self.opt.state[p] = {
                    "step": st["step"].clone(), "exp_avg": st["exp_avg"][index].clone(),
                    "exp_avg_sq": st["exp_avg_sq"][index].clone(),
                }  # fmt: skip

    def values(self) -> tuple[Tensor, Tensor]:
        return self.theta.detach(), self.log_tau.detach().exp()


def initial_theta(n_intervals: int, profile: str, dtype: torch.dtype = torch.float64) -> Tensor:
    """The starting theta (M,) of `RetimeConfig.initial_profile`.

    "constant": zeros (equal time fractions). "min_jerk": the time fractions of arc-length
    intervals m / M under the minimum-jerk pace s(u) = 10u^3 - 15u^4 + 6u^5 (u = t / tau), as
    log-fractions about their median clipped to tanh's (-0.95, 0.95): the pace is bell-shaped but
    stays within the ratio e^2 that alpha = softmax(tanh(theta)) allows, so the strokes' ends are
    slow, not stopped.
    """
    if profile == "constant":
        return torch.zeros(n_intervals, dtype=dtype)
    s = np.linspace(0.0, 1.0, n_intervals + 1)
    u = np.linspace(0.0, 1.0, 20001)
    t = np.interp(s, u * u * u * (10.0 + u * (-15.0 + 6.0 * u)), u)  # the inverse pace t(s) / tau
    log_alpha = np.log(np.diff(t))
    return torch.as_tensor(np.arctanh(np.clip(log_alpha - np.median(log_alpha), -0.95, 0.95)), dtype=dtype)


def optimise_timing(
    path: ArcLengthPath, tau0: Tensor, model: CostModel, config: RetimeConfig, v_grip: float
) -> tuple[Tensor, Tensor]:
    """Adam on (theta, log tau) of B candidates at once from theta = `initial_theta` (the paper's:
    0), tau = tau0 (B,), on the config's schedule (the paper's: `iterations` steps for all; or
    `optimise_halving`).

    Returns the final (theta (B, M), tau (B,)), detached.
    """
    start = initial_theta(config.n_intervals, config.initial_profile, tau0.dtype).to(tau0.device)
    theta0 = start[None, :].expand(len(tau0), -1).clone()
    if config.schedule == "halving":
        return optimise_halving(path, theta0, tau0, model, config, v_grip)
    adam = _Adam(theta0, tau0.log(), config)
    for _ in range(config.iterations):
        adam.step(path, model, v_grip)
    return adam.values()


def optimise_halving(
    path: ArcLengthPath, theta0: Tensor, tau0: Tensor, model: CostModel, config: RetimeConfig, v_grip: float
) -> tuple[Tensor, Tensor]:
    """Successive halving of the candidates with early stopping (`RetimeConfig.schedule`).

    The B = strokes x n_candidates rows (row = stroke * C + c) all start as in the paper's
    schedule. After each stage but the last, each stroke keeps its stage_keep[k + 1] rows of
    lowest optimised objective (the one Adam minimises, limit penalty included). The last stage
    stops early once every surviving row's objective has improved by less than plateau_tol
    (relative) over the last plateau_window steps. A dropped row is frozen where it is: every
    row stays a candidate for the final check and selection. Returns (theta (B, M), tau (B,)).

    Stopping rows one by one as each plateaus was measured and rejected: on the benchmark's 6
    strokes a row's objective often stalls for 20 steps and then descends again, and freezing
    rows at their first stall raised the selected c_traj by 13 % on average (47 % on one).
    """
    C = config.n_candidates
    theta_out, tau_out = theta0.clone(), tau0.detach().clone()
    alive = torch.arange(len(tau0), device=tau0.device)  # rows still optimised, stroke-major
    adam = _Adam(theta0, tau0.log(), config)
    stages = list(zip(config.stage_iterations, (*config.stage_keep[1:], None), strict=True))
    for iterations, keep_next in stages:
        checkpoint: Tensor | None = None
        for it in range(1, iterations + 1):
            objective = adam.step(path.rows(alive), model, v_grip)
            if keep_next is not None or it % config.plateau_window:
                continue
            if checkpoint is not None:
                gain = (checkpoint - objective) / objective.abs().clamp_min(1e-9)
                if bool((torch.nan_to_num(gain, nan=0.0) < config.plateau_tol).all()):
                    break  # every surviving row has plateaued
            checkpoint = objective
        theta, tau = adam.values()
        theta_out[alive], tau_out[alive] = theta, tau
        if keep_next is None:
            break
        # Each row's objective after the stage's last step, ranked within its stroke.
        sub = path.rows(alive)
        with torch.no_grad():
            objective = retiming_objective(
                theta, tau, sub, model, config.lambda_boundary, v_grip, config.fs
            ).total
            if config.lambda_limit > 0:
                objective = objective + config.lambda_limit * limit_penalty(theta, tau, sub, config)
        per = len(alive) // (len(tau0) // C)  # rows per stroke now
        order = torch.nan_to_num(objective, nan=torch.inf).reshape(-1, per).argsort(dim=1)[:, :keep_next]
        local = (
            (order + per * torch.arange(order.shape[0], device=order.device)[:, None])
            .reshape(-1)
            .sort()
            .values
        )
        alive = alive[local]
        adam.keep(local)
    return theta_out, tau_out


# ---------------------------------------------------------------- candidate selection


def round_up_duration(tau: Tensor, dt: float) -> Tensor:
    """tau (B,) rounded up to whole control steps of dt seconds."""
    return torch.ceil(tau / dt - TIME_TOL / dt) * dt


def control_samples(
    theta: Tensor, tau: Tensor, path: ArcLengthPath, dt: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Samples at t = k dt, k = 0 .. tau / dt, of rows whose tau is a whole number of steps.

    Returns (t (B, N), q (B, N, 7), n (B,) valid samples); rows are padded by repeating tau.
    """
    n = torch.round(tau / dt).to(torch.int64) + 1  # (B,)
    k = torch.arange(int(n.max()), dtype=tau.dtype, device=tau.device)
    t = torch.minimum(k[None, :] * dt, tau[:, None])  # (B, N)
    return t, path(time_scaling(theta, tau, t)), n


class CandidateCheck(NamedTuple):
    """Candidates with durations rounded to control steps, their limit ratios and 15 Hz c_traj,
    each (B,), and the control sample at each junction, cuts (B, J) int64 (-1: no junction)."""

    tau: Tensor
    v_ratio: Tensor
    a_ratio: Tensor
    c_traj: Tensor
    v_start: Tensor
    v_end: Tensor
    cuts: Tensor
    accept: float = 1.0

    @property
    def feasible(self) -> Tensor:
        ok = (self.v_ratio <= self.accept) & (self.a_ratio <= self.accept)
        return ok & torch.isfinite(self.c_traj)


def junction_samples(theta: Tensor, tau: Tensor, t: Tensor, n: Tensor, path: ArcLengthPath) -> Tensor:
    """Control sample (B, J) int64 nearest each junction's arc length (`path.junctions`), of the
    control samples t (B, N), n (B,) valid (`control_samples`); -1 where a row has no junction.
    A cut is kept off the ends (1 .. n - 2), so each piece between cuts has at least two samples."""
    s = time_scaling(theta, tau, t)  # (B, N), padding repeats s = 1
    gap = (s[:, :, None] - path.junctions[:, None, :]).abs()  # (B, N, J)
    k = torch.nan_to_num(gap, nan=0.0).argmin(dim=1)  # (B, J)
    k = torch.minimum(k.clamp_min(1), (n - 2).clamp_min(1)[:, None])
    return torch.where(torch.isnan(path.junctions), -1, k)


def spline_limit_ratios(
    q: np.ndarray, dt: float, limits: JointLimits, check_dt: float
) -> tuple[float, float]:
    """Peak |v| / v_max and |a| / a_max of control samples q (K, 7), spaced dt, as the planner's
    checker reads them: a cubic spline through the samples and finite differences on its uniform
    grid of spacing <= check_dt (`datafarm.planning.feasibility.derivative_grid`)."""
    _, qs, h = derivative_grid(TimedTrajectory(np.arange(len(q)) * dt, q), check_dt, "cubic")
    v = np.diff(qs, axis=0) / h
    a = np.diff(v, axis=0) / h
    v_ratio = float((np.abs(v) / limits.v_max).max()) if len(v) else 0.0
    a_ratio = float((np.abs(a) / limits.a_max).max()) if len(a) else 0.0
    return v_ratio, a_ratio


def executed_limit_ratios(
    q: Tensor, n: Tensor, dt: float, limits: JointLimits, check_dt: float, cuts: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Peak |v| / v_max and |a| / a_max (B,) of rows of control samples q (B, N, 7) (n (B,)
    valid, spaced dt), over the pieces between a row's cuts (B, J) (control sample indices,
    -1: none; `junction_samples`), or over the whole row where it has none.

    The planner splits a retimed stroke at its junctions and checks (and the executor runs) each
    piece with a spline of its own (`spline_limit_ratios`), whose not-a-knot ends can read the
    acceleration at a junction well above the whole stroke's spline; so the pieces are what is
    checked.
    """
    q_np, n_np = q.detach().cpu().double().numpy(), n.cpu().numpy()
    cuts_np = cuts.cpu().numpy() if cuts is not None else np.full((len(q_np), 0), -1)
    v_out, a_out = np.zeros(len(q_np)), np.zeros(len(q_np))
    for b, (rows, k, c) in enumerate(zip(q_np, n_np, cuts_np, strict=True)):
        bounds = [0, *sorted(int(x) for x in c if x >= 0), int(k) - 1]
        runs = [rows[lo : hi + 1] for lo, hi in itertools.pairwise(bounds)]
        ratios = np.array([spline_limit_ratios(r, dt, limits, check_dt) for r in runs if len(r) >= 2])
        v_out[b], a_out[b] = ratios.max(axis=0) if len(ratios) else (0.0, 0.0)
    return torch.from_numpy(v_out).to(q.dtype), torch.from_numpy(a_out).to(q.dtype)


@torch.no_grad()
def check_candidates(
    theta: Tensor, tau: Tensor, path: ArcLengthPath, model: CostModel, config: RetimeConfig, v_grip: float
) -> CandidateCheck:
    """Round each candidate's tau up to control steps, check its limits as executed, piece by
    piece between its junction samples (`executed_limit_ratios`), score c_traj at 15 Hz."""
    tau_r = round_up_duration(tau, config.control_dt)
    t, q, n = control_samples(theta, tau_r, path, config.control_dt)
    cuts = junction_samples(theta, tau_r, t, n, path)
    v_ratio, a_ratio = executed_limit_ratios(
        q, n, config.control_dt, _scaled_limits(config), config.check_dt, cuts
    )
    terms = retiming_objective(theta, tau_r, path, model, config.lambda_boundary, v_grip, config.fs)
    return CandidateCheck(
        tau_r, v_ratio.to(tau.device), a_ratio.to(tau.device), terms.c_traj, terms.v_start, terms.v_end,
        cuts, config.accept_ratio,
    )  # fmt: skip


def _scaled_limits(config: RetimeConfig) -> JointLimits:
    return JointLimits(
        q_min=LIMITS.q_min,
        q_max=LIMITS.q_max,
        v_max=LIMITS.v_max * config.velocity_scale,
        a_max=LIMITS.a_max * config.acceleration_scale,
        j_max=LIMITS.j_max,
    )


def slow_down_until_feasible(
    theta: Tensor, tau: Tensor, path: ArcLengthPath, model: CostModel, config: RetimeConfig, v_grip: float
) -> CandidateCheck:
    """Uniformly slow one candidate (theta (1, M), tau (1,)) down until it satisfies the limits.

    Each step multiplies tau by max(v ratio, sqrt(a ratio), 1) * fallback_growth (velocities
    scale with 1 / tau, smooth accelerations with 1 / tau^2). Raises `PlanningError` after
    `max_fallback_steps` steps.
    """
    for _ in range(config.max_fallback_steps):
        check = check_candidates(theta, tau, path, model, config, v_grip)
        if bool(check.feasible.all()):
            return check
        over = torch.maximum(check.v_ratio, check.a_ratio.sqrt()) / config.accept_ratio
        factor = over.clamp_min(1.0)
        tau = check.tau * factor * config.fallback_growth
    raise PlanningError(
        f"retime: no duration up to {float(tau[0]):.1f} s satisfies the velocity/acceleration limits"
    )


# ---------------------------------------------------------------- the operator


@dataclass(frozen=True)
class RetimeRecord:
    """What retiming did to one stroke (for the alignment record).

    tau: chosen duration (s); c_traj_before: of the stroke's given timing, or of constant path
    speed at the nominal duration when none was given; c_traj_after: of the result at 15 Hz;
    v_start, v_end: boundary speeds (rad/s, over the first / last 15 Hz frame interval);
    v_ratio, a_ratio: peak fractions of the (scaled) limits as checked (`executed_limit_ratios`);
    n_rejected: candidates over a limit; fallback: whether the slow-down fallback was used;
    seconds: this stroke's share (1 / number of strokes) of the batch's wall time; schedule:
    the optimisation schedule that ran (`RetimeConfig.schedule`); initial_profile: where its
    candidates started (`RetimeConfig.initial_profile`).
    """

    tau: float
    c_traj_before: float
    c_traj_after: float
    v_start: float
    v_end: float
    v_ratio: float
    a_ratio: float
    n_rejected: int
    n_candidates: int
    fallback: bool
    seconds: float
    schedule: str = "paper"
    initial_profile: str = "constant"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class RetimedStroke:
    """A retimed stroke: t (T,) from 0 at control_dt and q (T, 7); t15 (N,), q15 (N, 7) at the
    15 Hz frames k / 15 (plus the end when it falls between); alpha (M,) the chosen time
    fractions; record: `RetimeRecord`; junction_samples: the index into t of each junction
    passed to `retime`, in order (the samples where the stroke splits into its planner segments,
    each piece within the limits on its own)."""

    t: np.ndarray
    q: np.ndarray
    t15: np.ndarray
    q15: np.ndarray
    alpha: np.ndarray
    record: RetimeRecord
    junction_samples: tuple[int, ...] = ()

    @property
    def duration(self) -> float:
        return float(self.t[-1])


def resolve_v_grip(model: CostModel, config: RetimeConfig) -> float:
    """The config's v_grip, else the model's ``v_grip`` attribute, else 0.07 rad/s."""
    if config.v_grip is not None:
        return float(config.v_grip)
    value = getattr(model, "v_grip", None)
    return DEFAULT_V_GRIP if value is None else float(value)


def _model_device(model: CostModel) -> torch.device:
    """Where the cost lives: the first tensor of the model, or of its ``cost`` attribute (a bundle's
    `TrajectoryCost`), if either is an nn.Module; else a ``device`` attribute; else CPU."""
    for module in (model, getattr(model, "cost", None)):
        if isinstance(module, nn.Module):
            for tensor in (*module.parameters(), *module.buffers()):
                return tensor.device
    device = getattr(model, "device", None)
    return torch.device(device) if device is not None else torch.device("cpu")


def _check_times(index: int, t: np.ndarray, n: int) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (n,) or not np.isfinite(t).all():
        raise InputError(f"times[{index}]: expected finite times ({n},) for stroke {index}, got {t.shape}")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise InputError(f"times[{index}]: times must be strictly increasing; t[{bad[0] + 1}] <= t[{bad[0]}]")
    return t - t[0]


@torch.no_grad()
def c_traj_before(
    strokes: Sequence[np.ndarray],
    times: Sequence[np.ndarray | None] | None,
    path: ArcLengthPath,
    model: CostModel,
    config: RetimeConfig,
) -> np.ndarray:
    """c_traj (S,) of each stroke's given timing, or of constant path speed at the nominal
    duration L / nominal_speed (clipped to the duration range) where none is given."""
    if times is not None and len(times) != len(strokes):
        raise InputError(f"times has {len(times)} entries for {len(strokes)} strokes")
    tau = (path.length / config.nominal_speed).clamp(config.min_duration, config.max_duration)
    theta = torch.zeros(len(tau), config.n_intervals, dtype=tau.dtype, device=tau.device)
    out = retiming_objective(theta, tau, path, model, 0.0, 0.0, config.fs).c_traj.double().cpu().numpy()
    for i, t in enumerate(times or []):
        if t is not None:
            t_i = torch.as_tensor(_check_times(i, t, len(strokes[i])), dtype=tau.dtype, device=tau.device)
            q_i = torch.as_tensor(np.asarray(strokes[i], dtype=np.float64), device=tau.device)
            out[i] = float(model.c_traj(q_i[None], t_i[None])[0])
    return out


class Choice(NamedTuple):
    """The candidate kept for one stroke: its theta (1, M) and check (rows of length 1)."""

    theta: Tensor
    check: CandidateCheck
    n_rejected: int
    fallback: bool


def _row(check: CandidateCheck, r: int) -> CandidateCheck:
    c, k = check, slice(r, r + 1)
    rows = (c.tau[k], c.v_ratio[k], c.a_ratio[k], c.c_traj[k], c.v_start[k], c.v_end[k], c.cuts[k])
    return CandidateCheck(*rows, accept=c.accept)


def choose_candidate(
    stroke: int, theta: Tensor, check: CandidateCheck, path: ArcLengthPath, model: CostModel,
    config: RetimeConfig, v_grip: float,
) -> Choice:  # fmt: skip
    """Lowest-c_traj survivor of stroke `stroke`'s candidates (rows stroke*C .. stroke*C + C - 1),
    else the slowed-down lowest-c_traj candidate (`slow_down_until_feasible`)."""
    C = config.n_candidates
    rows = slice(stroke * C, (stroke + 1) * C)
    feasible, c = check.feasible[rows], check.c_traj[rows]
    n_rejected = int((~feasible).sum())
    if bool(feasible.any()):
        r = stroke * C + int(torch.where(feasible, c, torch.inf).argmin())
        return Choice(theta[r : r + 1], _row(check, r), n_rejected, False)
    finite = torch.isfinite(c)
    r = stroke * C + (int(torch.where(finite, c, torch.inf).argmin()) if bool(finite.any()) else 0)
    # A candidate whose optimisation diverged restarts from constant speed at its duration.
    th = theta[r : r + 1] if bool(torch.isfinite(theta[r]).all()) else torch.zeros_like(theta[r : r + 1])
    tau = check.tau[r : r + 1].nan_to_num(config.max_duration)
    slow = slow_down_until_feasible(
        th, tau, path.rows(torch.tensor([r], device=tau.device)), model, config, v_grip
    )
    return Choice(th, slow, n_rejected, True)


@torch.no_grad()
def _timed_arrays(
    theta: Tensor, tau: Tensor, path: ArcLengthPath, config: RetimeConfig
) -> tuple[np.ndarray, ...]:
    """Control-rate (t, q) and 15 Hz (t15, q15) samples of one row (theta (1, M), tau (1,))."""
    t, q, n = control_samples(theta, tau, path, config.control_dt)
    t15 = frame_times(tau, config.fs)[:, :-1]  # (1, K + 1) frames k / F
    if float(tau[0] - t15[0, -1]) > TIME_TOL:
        t15 = torch.cat([t15, tau[:, None]], dim=1)  # plus the end
    q15 = path(time_scaling(theta, tau, t15))
    k = int(n[0])
    return tuple(x[0].double().cpu().numpy() for x in (t[:, :k], q[:, :k], t15, q15))


def retime(
    strokes: Sequence[np.ndarray],
    model: CostModel,
    config: RetimeConfig | None = None,
    times: Sequence[np.ndarray | None] | None = None,
    device: torch.device | str | None = None,
    junctions: Sequence[Sequence[int]] | None = None,
) -> list[RetimedStroke]:
    """Retime the strokes of a plan (each (n_i, 7) waypoints, gripper event to gripper event).

    model: the cost (`CostModel`); times: optional original times (n_i,) per stroke, used only
    for ``record.c_traj_before``; device: where to compute (default: the model's); junctions:
    per stroke, the waypoint indices where the planner segments it joins meet (their speeds get
    the boundary penalty too). All strokes and candidates are optimised as one batch. Returns
    one `RetimedStroke` per stroke, each within the velocity and acceleration limits as executed.
    """
    cfg = config or RetimeConfig()
    start = time.perf_counter()
    dev = torch.device(device) if device is not None else _model_device(model)
    v_grip = resolve_v_grip(model, cfg)
    path = arc_length_path(strokes, torch.float64, dev, junctions)
    S = len(strokes)
    batch = path.rows(torch.arange(S, device=dev).repeat_interleave(cfg.n_candidates))  # row = stroke * C + c
    before = c_traj_before(strokes, times, path, model, cfg)
    theta, tau = optimise_timing(batch, initial_durations(path.length, cfg).reshape(-1), model, cfg, v_grip)
    check = check_candidates(theta, tau, batch, model, cfg, v_grip)
    choices = [choose_candidate(i, theta, check, batch, model, cfg, v_grip) for i in range(S)]
    seconds = (time.perf_counter() - start) / S
    return [
        _finish(ch, path.rows(torch.tensor([i], device=dev)), before[i], seconds, cfg)
        for i, ch in enumerate(choices)
    ]


def _finish(
    choice: Choice, path: ArcLengthPath, before: float, seconds: float, config: RetimeConfig
) -> RetimedStroke:
    check = choice.check
    t, q, t15, q15 = _timed_arrays(choice.theta, check.tau, path, config)
    record = RetimeRecord(
        tau=float(check.tau[0]), c_traj_before=float(before), c_traj_after=float(check.c_traj[0]),
        v_start=float(check.v_start[0]), v_end=float(check.v_end[0]), v_ratio=float(check.v_ratio[0]),
        a_ratio=float(check.a_ratio[0]), n_rejected=choice.n_rejected, n_candidates=config.n_candidates,
        fallback=choice.fallback, seconds=seconds, schedule=config.schedule,
        initial_profile=config.initial_profile,
    )  # fmt: skip
    alpha = time_fractions(choice.theta)[0].double().cpu().numpy()
    cuts = tuple(int(k) for k in check.cuts[0].tolist() if k >= 0)
    return RetimedStroke(t=t, q=q, t15=t15, q15=q15, alpha=alpha, record=record, junction_samples=cuts)
