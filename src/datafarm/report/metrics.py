"""The alignment report's measurements, as small functions on arrays.

Definitions (the report's docstring and ``metrics.json["definitions"]`` repeat them):

- **Gripper events** are those of `datafarm.reference.fit.gripper_events`, the same events the
  ReferenceModel's ``v_grip`` is measured on: a maximal run of gripper motion (steps over 0.01
  per 15 Hz frame, total change >= 0.05), given as (the last frame before the gripper starts
  moving, the first frame after it stops). Not "g crosses 0.5": a gripper closing on a wide
  object stops below 0.5 (most grasps of the synthetic corpus do), and such events would be lost.
- **Endpoints** are the joint configurations at the first frame of each event (where the
  grasp or release begins): q[events[:, 0]], (E, 7).
- **Boundary speeds** are the joint speeds ||dq/dt||_2 at both frames of each event, (2 E,):
  exactly the frames whose mean is ``v_grip``.
- **Strokes** are the stretches between events: from the previous event's last frame (or
  frame 0) to the next event's first frame (or the last frame), inclusive.
- **Inside share**: the share of a source's 2-D points inside the reference's outer contour,
  the boundary of the highest-density region (HDR) of the reference KDE that holds ``mass``
  (0.95) of its probability: {x : p_ref(x) >= lambda} with lambda chosen so that
  P_ref(p_ref(X) >= lambda) = mass, estimated by Monte Carlo (`hdr_level`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from scipy.stats import gaussian_kde, mannwhitneyu

from datafarm.errors import InputError
from datafarm.rates import F_HZ
from datafarm.reference.fit import gripper_events
from datafarm.reference.gmm import joint_speed
from datafarm.reference.latent import TrajectoryCost
from datafarm.reference.train_encoder import gather_windows, prefix_mask

Scale = Literal["linear", "log", "symlog"]
PROFILE_POINTS = 50  # samples of a stroke's speed profile over normalised time [0, 1]


# ---------------------------------------------------------------- 2-D projection and density


@dataclass(frozen=True)
class Projection:
    """A PCA projection to 2-D: mean (D,), components (2, D) with orthonormal rows, and the
    share of the fitted data's variance along each, explained (2,)."""

    mean: np.ndarray
    components: np.ndarray
    explained: np.ndarray

    def project(self, x: np.ndarray) -> np.ndarray:
        """(N, D) -> (N, 2)."""
        return (np.asarray(x, dtype=np.float64) - self.mean) @ self.components.T

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.tolist(),
            "components": self.components.tolist(),
            "explained_variance_ratio": self.explained.tolist(),
        }


def fit_pca(x: np.ndarray, n_components: int = 2) -> Projection:
    """PCA of rows x (N, D) by SVD of the centred data. Each component's sign is fixed so that
    its largest-magnitude entry is positive (the same data always gives the same axes)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] <= n_components or x.shape[1] < n_components:
        raise InputError(
            f"PCA needs more than {n_components} rows of >= {n_components} values, got {x.shape}"
        )
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    comps = vt[:n_components]
    signs = np.sign(comps[np.arange(n_components), np.argmax(np.abs(comps), axis=1)])
    var = s**2
    explained = var[:n_components] / max(float(var.sum()), 1e-300)
    return Projection(mean, comps * signs[:, None], explained)


def fit_kde(points: np.ndarray) -> gaussian_kde:
    """Gaussian KDE (Scott's bandwidth) of 2-D points (N, 2); InputError if they span no area."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 3:
        raise InputError(f"a 2-D density needs at least 3 points (N, 2), got {points.shape}")
    try:
        return gaussian_kde(points.T)
    except (np.linalg.LinAlgError, ValueError):
        raise InputError(f"the {len(points)} points lie on a line or a point; no 2-D density") from None


def hdr_level(kde: gaussian_kde, mass: float, n_samples: int, seed: int) -> float:
    """The density level lambda whose region {x : p(x) >= lambda} holds ``mass`` of the KDE's
    probability: the (1 - mass) quantile of p at ``n_samples`` points drawn from the KDE."""
    if not 0 < mass < 1:
        raise InputError(f"mass must lie in (0, 1), got {mass}")
    draws = kde.resample(n_samples, seed=np.random.default_rng(seed))  # (2, n)
    return float(np.quantile(kde(draws), 1.0 - mass))


def inside_share(kde: gaussian_kde, level: float, points: np.ndarray) -> float:
    """Share of points (N, 2) with density p(x) >= level (NaN for no points)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return float("nan")
    return float(np.mean(kde(points.T) >= level))


def episode_halves(groups: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two disjoint sets of sample indices (sorted), split by group (the episode each sample
    comes from): the samples of a random half of the groups, and the rest. Samples of one
    episode are correlated, so a split by sample would check a density on near-copies of the
    points it was fitted on. With a single group the samples themselves are halved."""
    groups = np.asarray(groups).reshape(-1)
    unique = np.unique(groups)
    if len(unique) >= 2:
        in_a = np.isin(groups, rng.permutation(unique)[: len(unique) // 2])
    else:
        in_a = np.zeros(len(groups), dtype=bool)
        in_a[rng.permutation(len(groups))[: len(groups) // 2]] = True
    return np.flatnonzero(in_a), np.flatnonzero(~in_a)


def cross_checked_share(
    points: np.ndarray, groups: np.ndarray, mass: float, max_fit: int, n_samples: int, seed: int
) -> float:
    """Two-fold, episode-wise cross-check of a contour's inside share on points (N, 2) with
    their groups (N,): a KDE (at most max_fit points) and its ``mass`` contour fitted on one
    half's samples, the share of the other half's samples inside it, both ways round, averaged
    weighted by the checked samples. About ``mass`` when the halves are alike."""
    rng = np.random.default_rng(seed)
    a, b = episode_halves(groups, rng)
    if min(len(a), len(b)) < 3:
        raise InputError(f"a cross-check needs 3 or more samples in each half, got {len(a)} and {len(b)}")
    inside, checked = 0.0, 0
    for fit, check in ((a, b), (b, a)):
        kde = fit_kde(points[fit[subsample(len(fit), max_fit, rng)]])
        level = hdr_level(kde, mass, n_samples, seed)
        inside += inside_share(kde, level, points[check]) * len(check)
        checked += len(check)
    return inside / checked


def subsample(n: int, k: int | None, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of min(n, k) of n items drawn without replacement (all of them for k None)."""
    if k is None or n <= k:
        return np.arange(n)
    return np.sort(rng.choice(n, size=k, replace=False))


# ---------------------------------------------------------------- gripper events, endpoints, strokes


def event_frames(g: np.ndarray) -> np.ndarray:
    """Gripper events of one episode's gripper position g (T,) at 15 Hz -> (E, 2) int frames
    (last still frame before, first still frame after), as `datafarm.reference.fit.gripper_events`."""
    return gripper_events(np.asarray(g, dtype=np.float64))


def endpoint_configs(q: np.ndarray, events: np.ndarray) -> np.ndarray:
    """Joint configurations (E, 7) at the first frame of each event (E, 2) of q (T, 7)."""
    return np.asarray(q, dtype=np.float64)[np.asarray(events, dtype=np.int64)[:, 0]].reshape(-1, 7)


def boundary_speeds(q: np.ndarray, events: np.ndarray, fs: float = F_HZ) -> np.ndarray:
    """Joint speeds ||dq/dt|| (2 E,) at both frames of each event (E, 2) of q (T, 7) at fs."""
    events = np.asarray(events, dtype=np.int64).reshape(-1)
    if len(events) == 0:
        return np.zeros(0)
    return joint_speed(q, fs)[events]


def strokes(n_frames: int, events: np.ndarray, min_frames: int = 3) -> np.ndarray:
    """The strokes of an episode of n_frames with events (E, 2) -> (S, 2) inclusive (first,
    last) frames: 0 .. events[0, 0], events[e, 1] .. events[e + 1, 0], events[-1, 1] .. T - 1;
    strokes of fewer than min_frames frames are dropped."""
    events = np.asarray(events, dtype=np.int64).reshape(-1, 2)
    first = np.r_[0, events[:, 1]]
    last = np.r_[events[:, 0], n_frames - 1]
    keep = last - first + 1 >= min_frames
    return np.stack([first[keep], last[keep]], axis=1).astype(np.int64)


def speed_profile(
    q: np.ndarray, stroke: Sequence[int], fs: float = F_HZ, n_points: int = PROFILE_POINTS
) -> np.ndarray:
    """The joint speed of q (T, 7) over one stroke (first, last), on n_points of normalised
    time u in [0, 1] (linear interpolation) -> (n_points,)."""
    a, b = int(stroke[0]), int(stroke[1])
    v = joint_speed(np.asarray(q)[a : b + 1], fs)  # (b - a + 1,)
    u = np.linspace(0.0, 1.0, len(v))
    return np.interp(np.linspace(0.0, 1.0, n_points), u, v)


# ---------------------------------------------------------------- model scores


@torch.no_grad()
def embed_segments(
    cost: TrajectoryCost, episodes: list[np.ndarray], windows: np.ndarray, batch_size: int = 256
) -> np.ndarray:
    """E_phi (K, d) of windows (K, 3) = (episode, start, length) of 15 Hz episodes (T_i, 7),
    by ``cost.embed_resampled`` in length-sorted batches (little padding; masked anyway)."""
    device = cost.channel_mean.device
    order = np.argsort(windows[:, 2], kind="stable")
    out = np.empty((len(windows), int(cost.latent_mu.shape[0])))
    for lo in range(0, len(order), batch_size):
        idx = order[lo : lo + batch_size]
        q, lengths = gather_windows(episodes, windows[idx])  # (B, L_max, 7), (B,)
        mask = prefix_mask(lengths, q.shape[1], device)
        out[idx] = cost.embed_resampled(torch.from_numpy(q).to(device), mask).double().cpu().numpy()
    return out


def mahalanobis_sq(cost: TrajectoryCost, z: np.ndarray) -> np.ndarray:
    """c_traj of embeddings z (K, d): their squared Mahalanobis distance to N(mu, Sigma) -> (K,)."""
    with torch.no_grad():
        return cost.mahalanobis_sq(torch.from_numpy(np.asarray(z, dtype=np.float64))).numpy()


# ---------------------------------------------------------------- summaries


def share_above(x: np.ndarray, threshold: float) -> float:
    """Share of x strictly above threshold (NaN for an empty x)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    return float(np.mean(x > threshold)) if len(x) else float("nan")


def roc_auc(reference: np.ndarray, source: np.ndarray) -> float:
    """ROC AUC of a score that should be higher for `source` than for `reference` (each (n,)):
    the probability that a random source sample scores above a random reference sample, ties
    counting half. That is the Mann-Whitney U statistic over n_source n_reference
    (`scipy.stats.mannwhitneyu`); 0.5 is no separation, 1.0 complete. NaN if either is empty."""
    ref = np.asarray(reference, dtype=np.float64).reshape(-1)
    src = np.asarray(source, dtype=np.float64).reshape(-1)
    if len(ref) == 0 or len(src) == 0:
        return float("nan")
    u = mannwhitneyu(src, ref, alternative="two-sided").statistic
    return float(u / (len(src) * len(ref)))


def stroke_durations(n_frames: int, events: np.ndarray, fs: float = F_HZ, min_frames: int = 3) -> np.ndarray:
    """Durations (S,) in seconds of the strokes (`strokes`) of an episode: (last - first) / fs."""
    s = strokes(n_frames, events, min_frames)
    return (s[:, 1] - s[:, 0]) / fs


def within_reference_range(
    reference: np.ndarray, source: np.ndarray, lo: float = 5.0, hi: float = 95.0
) -> dict[str, float | bool]:
    """Where the median of `source` (n,) lies against the reference's (m,) lo-hi percentile range:
    {median, ref_lo, ref_hi, inside}; inside is False for an empty source."""
    ref = np.asarray(reference, dtype=np.float64).reshape(-1)
    src = np.asarray(source, dtype=np.float64).reshape(-1)
    if len(ref) == 0:
        raise InputError("within_reference_range: the reference has no samples")
    r_lo, r_hi = np.percentile(ref, [lo, hi])
    med = float(np.median(src)) if len(src) else math.nan
    return {"median": med, "ref_lo": float(r_lo), "ref_hi": float(r_hi), "inside": bool(r_lo <= med <= r_hi)}


def summary(x: np.ndarray) -> dict[str, float]:
    """n, mean, p10, median, p90 of x (NaN statistics for an empty x)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if len(x) == 0:
        return {"n": 0, "mean": math.nan, "p10": math.nan, "median": math.nan, "p90": math.nan}
    p10, p50, p90 = np.percentile(x, [10, 50, 90])
    return {"n": len(x), "mean": float(x.mean()), "p10": float(p10), "median": float(p50), "p90": float(p90)}


def _symlog(x: np.ndarray) -> np.ndarray:
    """sign(x) log(1 + |x|): linear near 0, logarithmic far out, either sign."""
    return np.sign(x) * np.log1p(np.abs(x))


def shared_bins(values: Iterable[np.ndarray], n_bins: int = 40, scale: Scale = "linear") -> np.ndarray:
    """Common histogram bin edges (n_bins + 1,) over the 0.5-99.5 % range of all values pooled,
    equally spaced in x ("linear"), log x ("log", over the positive values) or sign(x) log(1 + |x|)
    ("symlog", for costs of either sign spanning decades, such as c_conf)."""
    pooled = np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in values] + [np.zeros(0)])
    pooled = pooled[np.isfinite(pooled) & ((pooled > 0) if scale == "log" else True)]
    if len(pooled) == 0:
        return np.linspace(0.0, 1.0, n_bins + 1)
    lo, hi = np.percentile(pooled, [0.5, 99.5])
    if not hi > lo:
        lo, hi = (lo / 2, lo * 2) if scale == "log" else (lo - 0.5, hi + 0.5)
    if scale == "log":
        return np.geomspace(lo, hi, n_bins + 1)
    if scale == "symlog":
        t = np.linspace(_symlog(np.array(lo)), _symlog(np.array(hi)), n_bins + 1)
        return np.sign(t) * np.expm1(np.abs(t))
    return np.linspace(lo, hi, n_bins + 1)


def histogram(x: np.ndarray, edges: np.ndarray) -> list[int]:
    """Counts of x in the bins of edges, values outside clipped into the end bins."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    x = x[np.isfinite(x)]
    counts, _ = np.histogram(np.clip(x, edges[0], edges[-1]), bins=edges)
    return [int(c) for c in counts]


# ---------------------------------------------------------------- generation outcomes


def _attempt_progress(row: Mapping[str, Any]) -> float | None:
    """Fraction of subgoals met in one attempt: from ``subgoals`` when logged, 1.0 for a
    success without them, unknown (None) for a failure without them."""
    subgoals = row.get("subgoals")
    if isinstance(subgoals, Mapping) and subgoals:
        return float(np.mean([bool(v) for v in subgoals.values()]))
    return 1.0 if row["outcome"] == "success" else None


def _subgoal_rates(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Per subgoal name, the share of the attempts that logged it in which it was met."""
    met: dict[str, list[bool]] = {}
    for row in rows:
        for name, value in (row.get("subgoals") or {}).items():
            met.setdefault(str(name), []).append(bool(value))
    return {name: float(np.mean(v)) for name, v in met.items()}


def task_outcomes(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success, progress and time of a generation run from its attempt log rows.

    Each row: ``outcome`` ("success" or a failure reason), ``seconds`` {stage: s}, optional
    ``subgoals`` {name: bool}. success_rate = successes / attempts. progress = mean fraction
    of subgoals met over the attempts where it is known (see `_attempt_progress`).
    seconds_per_demo = all attempts' seconds (every stage) / successes, also per stage.
    """
    n = len(rows)
    successes = sum(r["outcome"] == "success" for r in rows)
    progress = [p for p in (_attempt_progress(r) for r in rows) if p is not None]
    stages: dict[str, float] = {}
    for r in rows:
        for stage, s in r["seconds"].items():
            stages[stage] = stages.get(stage, 0.0) + float(s)
    failures: dict[str, int] = {}
    for r in rows:
        if r["outcome"] != "success":
            failures[r["outcome"]] = failures.get(r["outcome"], 0) + 1
    per_demo = {k: v / successes for k, v in stages.items()} if successes else {}
    return {
        "attempts": n,
        "successes": int(successes),
        "success_rate": successes / n if n else math.nan,
        "progress": float(np.mean(progress)) if progress else math.nan,
        "progress_attempts": len(progress),
        "subgoal_rates": _subgoal_rates(rows),
        "failures": failures,
        "seconds_per_demo": sum(stages.values()) / successes if successes else math.nan,
        "seconds_per_demo_by_stage": per_demo,
    }


def execution_summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The executed motion of a dataset's episodes from their alignment records' `execution`
    entries (None when no record has one): per joint (7,), the median over episodes of the frame
    tracking error's median and the max of its max (rad); the largest executed velocity and
    acceleration ratios to the joint limits; frames whose action saturated."""
    execs = [r["execution"] for r in rows if isinstance(r.get("execution"), Mapping)]
    if not execs:
        return None

    def stack(group: str, key: str) -> np.ndarray:
        return np.array([e[group][key] for e in execs], dtype=float)  # (episodes, 7)

    return {
        "episodes": len(execs),
        "frame_median": np.median(stack("tracking_error", "frame_median"), axis=0).tolist(),
        "frame_max": stack("tracking_error", "frame_max").max(axis=0).tolist(),
        "velocity_ratio_max": float(stack("executed_limits", "velocity_ratio").max()),
        "acceleration_ratio_max": float(stack("executed_limits", "acceleration_ratio").max()),
        "saturated_frames": int(sum(int(e.get("saturated_frames", 0)) for e in execs)),
    }


__all__ = [
    "F_HZ",
    "PROFILE_POINTS",
    "Projection",
    "Scale",
    "boundary_speeds",
    "cross_checked_share",
    "embed_segments",
    "endpoint_configs",
    "episode_halves",
    "event_frames",
    "execution_summary",
    "fit_kde",
    "fit_pca",
    "hdr_level",
    "histogram",
    "inside_share",
    "mahalanobis_sq",
    "share_above",
    "shared_bins",
    "speed_profile",
    "strokes",
    "subsample",
    "summary",
    "task_outcomes",
]
