"""The time scaling of a fixed path (paper, appendix "Retiming") and the path itself.

**The time scaling** s: [0, tau] -> [0, 1] divides the path into M = 64 equal arc-length
intervals and gives interval m the duration dt_m = tau alpha_m(theta), with
alpha = softmax(tanh(theta)) (so the ratio of any two durations is at most e^2). Writing
tau_0 = 0, tau_m = dt_1 + ... + dt_m, s is the monotone piecewise-cubic Hermite interpolant
(PCHIP) through the knots (tau_m, m / M). torch has no PCHIP, so it is written here: the knot
slopes are Fritsch-Carlson's shape-preserving estimates as in scipy's `PchipInterpolator` (a
weighted harmonic mean of the neighbouring secants inside, a one-sided three-point estimate
clipped at zero at the ends), and everything is differentiable with respect to theta and tau.

**The path** gamma: [0, 1] -> C of one stroke is the polyline through its waypoints in joint
space, parameterised by normalised arc length: s_i = (cumulative Euclidean joint-space distance
to waypoint i) / L, with L the total length in rad. Consecutive duplicate waypoints are dropped.
Then ||gamma'(s)|| = L everywhere, and gamma(s) for any s lies on the polyline. Give dense
waypoints (e.g. the planner's control-rate samples): a coarse polyline has corners whose
finite-difference accelerations at the control timestep are large.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import InputError

TIME_TOL = 1e-9  # s; a duration within this of k / F or k dt counts as exactly on the grid
MIN_STEP = 1e-9  # rad; consecutive waypoints closer than this are duplicates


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
    # A step below the float resolution of the stroke's length would not advance the arc
    # fraction s (found by hypothesis: a 1e15 rad jump, then 0.125 rad, gave s = 0, 1, 1); on
    # real strokes (lengths of a few rad) the bound is MIN_STEP.
    keep = np.concatenate([[True], steps > max(MIN_STEP, 8 * np.finfo(np.float64).eps * steps.sum())])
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


def round_up_duration(tau: Tensor, dt: float) -> Tensor:
    """tau (B,) rounded up to whole control steps of dt seconds."""
    return torch.ceil(tau / dt - TIME_TOL / dt) * dt
