"""One reference episode, its validation and its resampling to F = 15 Hz.

An `Episode` holds the per-frame arrays the reference models need (joint and gripper
positions, timestamps, optionally the Cartesian pose and the actions) plus the instruction
and a source id such as ``"droid:ep000123"``. The arrays are float64 and read-only.

`Episode` only checks *structure* (array ranks, equal frame counts), so that a reader can
build one from any file and then decide what to do with a bad one. Whether an episode is
*usable* (finite, 7 joints, increasing timestamps at the declared rate, long enough, inside
the Panda's joint limits) is decided by `episode_problem` / `validate_episode`, which name a
stable reason code so that skipped episodes can be counted by reason (`ReadReport`).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from datafarm.errors import DataError, InputError
from datafarm.rates import F_HZ
from datafarm.robot.limits import LIMITS, NUM_ARM_JOINTS, JointLimits

log = logging.getLogger(__name__)

MIN_DURATION_S = 2.0
# Relative tolerance on the median frame spacing against 1 / fps.
FPS_REL_TOL = 0.05
# Joint readings of a real robot sit a little outside the datasheet limits at times
# (encoder noise, DROID's joint 6 near its lower limit); 0.02 rad is about 1 degree.
LIMIT_TOL_RAD = 0.02
GRIPPER_TOL = 0.02
# Sample-count rounding tolerance of `resample`, so that a span of exactly k / fs gives k + 1 samples.
_COUNT_TOL = 1e-9

# Stable reason codes of `episode_problem` (used as keys of `ReadReport.counts`).
REASONS = (
    "non_finite",
    "joint_count",
    "timestamps_not_increasing",
    "wrong_fps",
    "too_short",
    "joint_limits",
    "gripper_range",
)


def _frozen_array(value: np.ndarray | None, name: str, ndim: int, source: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.array(value, dtype=np.float64)  # copy, so the caller's buffer cannot change us
    if arr.ndim != ndim:
        raise InputError(f"episode {source!r}: field {name!r} must have {ndim} dims, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Episode:
    """One episode of a reference corpus, T frames.

    joint_position: (T, 7) rad. gripper_position: (T,) in [0 open, 1 closed].
    timestamp: (T,) s. cartesian_position: (T, 6) [x, y, z, roll, pitch, yaw] (m, rad) or None.
    actions: (T, A) or None (DROID convention: 7 joint velocities + gripper position, A = 8).
    instruction: the language instruction ("" when the dataset has none).
    source: an id naming the corpus and episode, e.g. "droid:ep000123".
    """

    joint_position: np.ndarray
    gripper_position: np.ndarray
    timestamp: np.ndarray
    instruction: str = ""
    source: str = ""
    cartesian_position: np.ndarray | None = None
    actions: np.ndarray | None = None

    def __post_init__(self) -> None:
        src = self.source
        arrays = {
            "joint_position": _frozen_array(self.joint_position, "joint_position", 2, src),
            "gripper_position": _frozen_array(self.gripper_position, "gripper_position", 1, src),
            "timestamp": _frozen_array(self.timestamp, "timestamp", 1, src),
            "cartesian_position": _frozen_array(self.cartesian_position, "cartesian_position", 2, src),
            "actions": _frozen_array(self.actions, "actions", 2, src),
        }
        n_frames = arrays["joint_position"].shape[0]  # type: ignore[union-attr]
        for name, arr in arrays.items():
            if arr is not None and arr.shape[0] != n_frames:
                raise InputError(
                    f"episode {src!r}: field {name!r} has {arr.shape[0]} frames, "
                    f"joint_position has {n_frames}"
                )
            object.__setattr__(self, name, arr)
        if n_frames == 0:
            raise InputError(f"episode {src!r}: no frames")
        cart = arrays["cartesian_position"]
        if cart is not None and cart.shape[1] != 6:
            raise InputError(f"episode {src!r}: field 'cartesian_position' must be (T, 6), got {cart.shape}")

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.joint_position.shape[0])

    @property
    def duration(self) -> float:
        """t[-1] - t[0] in seconds."""
        return float(self.timestamp[-1] - self.timestamp[0])


@dataclass(frozen=True)
class Problem:
    """Why an episode is unusable: a stable `reason` code and a one-line `message`."""

    reason: str
    message: str

    def __post_init__(self) -> None:
        assert self.reason in REASONS, self.reason


def _first_bad(mask: np.ndarray) -> tuple[int, ...]:
    """Index tuple of the first True entry of mask (which has at least one)."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _check_finite(ep: Episode) -> Problem | None:
    fields = {
        "joint_position": ep.joint_position,
        "gripper_position": ep.gripper_position,
        "timestamp": ep.timestamp,
        "cartesian_position": ep.cartesian_position,
        "actions": ep.actions,
    }
    for name, arr in fields.items():
        if arr is not None and not np.all(np.isfinite(arr)):
            idx = _first_bad(~np.isfinite(arr))
            return Problem("non_finite", f"field {name!r}: non-finite value {arr[idx]} at frame {idx[0]}")
    return None


def _check_timing(ep: Episode, fps: float, min_duration: float, fps_rel_tol: float) -> Problem | None:
    dt = np.diff(ep.timestamp)  # (T - 1,)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        kind = "duplicate" if dt[k] == 0 else "decreasing"
        return Problem(
            "timestamps_not_increasing",
            f"field 'timestamp': {kind} timestamp at frame {k + 1} ({ep.timestamp[k]:.6g} -> "
            f"{ep.timestamp[k + 1]:.6g} s)",
        )
    median_dt = float(np.median(dt))
    if abs(median_dt * fps - 1.0) > fps_rel_tol:
        return Problem(
            "wrong_fps",
            f"field 'timestamp': median frame spacing {median_dt:.6g} s is {1.0 / median_dt:.4g} Hz, "
            f"declared {fps:g} Hz",
        )
    if ep.duration < min_duration:
        return Problem(
            "too_short", f"field 'timestamp': duration {ep.duration:.3f} s is under {min_duration:g} s"
        )
    return None


def _check_ranges(ep: Episode, limits: JointLimits, limit_tol: float, gripper_tol: float) -> Problem | None:
    q = ep.joint_position  # (T, 7)
    outside = (q < limits.q_min - limit_tol) | (q > limits.q_max + limit_tol)  # (T, 7)
    if np.any(outside):
        t, j = _first_bad(outside)
        return Problem(
            "joint_limits",
            f"field 'joint_position': joint {j + 1} at frame {t} is {q[t, j]:.4f} rad, outside "
            f"[{limits.q_min[j]:.4f}, {limits.q_max[j]:.4f}] (tolerance {limit_tol:g} rad)",
        )
    g = ep.gripper_position  # (T,)
    bad_g = (g < -gripper_tol) | (g > 1.0 + gripper_tol)
    if np.any(bad_g):
        (t,) = _first_bad(bad_g)
        return Problem(
            "gripper_range", f"field 'gripper_position': {g[t]:.4f} at frame {t} is outside [0, 1]"
        )
    return None


def episode_problem(
    ep: Episode,
    limits: JointLimits = LIMITS,
    fps: float = F_HZ,
    min_duration: float = MIN_DURATION_S,
    *,
    fps_rel_tol: float = FPS_REL_TOL,
    limit_tol: float = LIMIT_TOL_RAD,
    gripper_tol: float = GRIPPER_TOL,
) -> Problem | None:
    """The first problem that makes `ep` unusable as reference data, or None if it is fine.

    Checks, in order: finite values, 7 joints, strictly increasing timestamps, median frame
    spacing within fps_rel_tol of 1 / fps, duration (t[-1] - t[0]) >= min_duration, joints
    inside `limits` (+- limit_tol rad), gripper inside [0, 1] (+- gripper_tol).
    """
    if not fps > 0:
        raise InputError(f"fps must be positive, got {fps}")
    problem = _check_finite(ep)
    if problem is None and ep.joint_position.shape[1] != NUM_ARM_JOINTS:
        n = ep.joint_position.shape[1]
        problem = Problem("joint_count", f"field 'joint_position': {n} joints, expected {NUM_ARM_JOINTS}")
    if problem is None:
        problem = _check_timing(ep, fps, min_duration, fps_rel_tol)
    if problem is None:
        problem = _check_ranges(ep, limits, limit_tol, gripper_tol)
    return problem


def problem_error(problem: Problem, ep: Episode, where: str = "") -> DataError:
    """The DataError of a problem: one line naming the file (`where`), the episode and the field."""
    prefix = f"{where}: " if where else ""
    return DataError(f"{prefix}episode {ep.source!r}: {problem.message} [{problem.reason}]")


def validate_episode(
    ep: Episode,
    limits: JointLimits = LIMITS,
    fps: float = F_HZ,
    min_duration: float = MIN_DURATION_S,
    *,
    where: str = "",
    fps_rel_tol: float = FPS_REL_TOL,
    limit_tol: float = LIMIT_TOL_RAD,
    gripper_tol: float = GRIPPER_TOL,
) -> Episode:
    """Return `ep` unchanged if usable, else raise DataError (see `episode_problem`).

    where: the file the episode was read from, named in the message.
    """
    problem = episode_problem(
        ep, limits, fps, min_duration, fps_rel_tol=fps_rel_tol, limit_tol=limit_tol, gripper_tol=gripper_tol
    )
    if problem is not None:
        raise problem_error(problem, ep, where)
    return ep


@dataclass
class ReadReport:
    """What a read produced: episodes and frames kept, and every skipped episode with its reason.

    Mutable on purpose: a streaming reader fills it while the caller iterates.
    """

    episodes: int = 0
    frames: int = 0
    counts: Counter[str] = field(default_factory=Counter)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (episode id, reason)
    messages: list[str] = field(default_factory=list)  # one line per skipped episode

    def keep(self, ep: Episode) -> None:
        """Count an episode that was yielded."""
        self.episodes += 1
        self.frames += ep.num_frames

    def skip(self, episode_id: str, problem: Problem, message: str) -> None:
        """Count a skipped episode under its reason and log it (never a silent drop)."""
        self.counts[problem.reason] += 1
        self.skipped.append((episode_id, problem.reason))
        self.messages.append(message)
        log.info("skipped %s", message)

    @property
    def num_skipped(self) -> int:
        return len(self.skipped)

    def summary(self) -> str:
        """One line, e.g. 'read 98 episodes (24,310 frames); skipped 2: too_short 1, wrong_fps 1'."""
        text = f"read {self.episodes} episodes ({self.frames:,} frames)"
        if self.skipped:
            by_reason = ", ".join(f"{r} {n}" for r, n in sorted(self.counts.items()))
            text += f"; skipped {self.num_skipped}: {by_reason}"
        return text

    def __str__(self) -> str:
        return self.summary()


def _interp_columns(t_new: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of every column of x: (T, C) at times t -> (N, C) at t_new."""
    return np.stack([np.interp(t_new, t, x[:, c]) for c in range(x.shape[1])], axis=1)


def _interp_cartesian(t_new: np.ndarray, t: np.ndarray, cart: np.ndarray) -> np.ndarray:
    """Interpolate (T, 6) [xyz, rpy]; the angles are unwrapped first so that a step across
    +-pi is interpolated the short way round; angles that end up outside [-pi, pi] are wrapped
    back (those inside are left as they are, so +pi stays +pi)."""
    unwrapped = cart.copy()
    unwrapped[:, 3:] = np.unwrap(cart[:, 3:], axis=0)
    out = _interp_columns(t_new, t, unwrapped)  # (N, 6)
    rpy = out[:, 3:]
    out[:, 3:] = np.where(np.abs(rpy) > np.pi, (rpy + np.pi) % (2 * np.pi) - np.pi, rpy)
    return out


def resample(ep: Episode, fs: float = F_HZ) -> Episode:
    """`ep` linearly interpolated at the uniform times t0 + k / fs, k = 0 .. floor((t_end - t0) fs).

    All per-frame arrays are resampled (the gripper and the actions too); timestamps keep
    their origin t0. Timestamps must be strictly increasing (validate first).
    """
    if not fs > 0:
        raise InputError(f"fs must be positive, got {fs}")
    t = ep.timestamp
    if ep.num_frames < 2 or np.any(np.diff(t) <= 0):
        raise InputError(f"episode {ep.source!r}: resampling needs >= 2 strictly increasing timestamps")
    n = int(np.floor((t[-1] - t[0]) * fs + _COUNT_TOL)) + 1
    t_new = t[0] + np.arange(n) / fs  # (N,)
    return Episode(
        joint_position=_interp_columns(t_new, t, ep.joint_position),
        gripper_position=np.interp(t_new, t, ep.gripper_position),
        timestamp=t_new,
        instruction=ep.instruction,
        source=ep.source,
        cartesian_position=None
        if ep.cartesian_position is None
        else _interp_cartesian(t_new, t, ep.cartesian_position),
        actions=None if ep.actions is None else _interp_columns(t_new, t, ep.actions),
    )
