"""The built-in synthetic teleoperation corpus: a stand-in for DROID, labelled so everywhere.

No real DROID data ships with datafarm, so the default reference corpus is simulated. Each
episode is a simulated VR operator (`datafarm.reference.operator`: minimum-jerk submovements,
corrections, tremor, slow gripper approaches, per-operator variation) whose Cartesian commands
are tracked at F = 15 Hz by differential IK, the way DROID's controller turns a VR controller
pose into joint motion:

    dq = J^+ v + (I - J^+ J) k_null (q_HOME - q),   J^+ = J^T (J J^T + lambda^2 I)^-1

with v the pose error to the command (position, and rotation vector of R_cmd R^T, in the base
frame) divided by the step, damped least squares for J^+, and a null-space pull toward the
DROID reset posture (so arm postures cluster around it as DROID's do). Joint velocities are
scaled down as a whole to stay under `LIMITS.v_max` (times a margin) and positions are kept
inside [q_min, q_max] (minus a margin). Each 15 Hz step is solved in `substeps` increments.

Recorded per episode (15 Hz, T frames, timestamps k / 15 s):
- joint_position (T, 7), the tracked configuration;
- gripper_position (T,): 0 open .. 1 closed, closing over ~0.5 s at a constant rate and
  stopping at the object's width;
- cartesian_position (T, 6): FK of joint_position, [x, y, z, roll, pitch, yaw] with the angles
  extrinsic x-y-z Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)), DROID's convention;
- actions (T, 8), DROID's: joint_velocity = (q[k+1] - q[k]) / 0.2 clipped to [-1, 1] (7), then
  the gripper command (the trigger, 0 or 1; 1). The last frame repeats the previous frame's
  joint velocity (there is no next frame);
- instruction (e.g. "pick up the cup and place it on the left"), source "synthetic:epNNNNNN".

Episodes are rolled out in lockstep batches (`batch_size`) in torch: the FK and Jacobian of
64 configurations cost little more than those of one. Episode k depends only on (seed, k, config).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from datafarm.errors import ConfigError
from datafarm.rates import F_HZ
from datafarm.reference.episode import Episode
from datafarm.reference.operator import (
    OperatorConfig,
    OperatorProfile,
    OperatorScript,
    episode_script,
    sample_operator,
)
from datafarm.robot.kinematics import fk, fk_tcp_rp, jacobian
from datafarm.robot.limits import HOME, LIMITS

SOURCE_PREFIX = "synthetic"
DESCRIPTION = (
    "datafarm synthetic teleoperation corpus: a SYNTHETIC STAND-IN for DROID, not real robot data. "
    "Simulated VR operators (minimum-jerk submovements, corrections, tremor, per-operator variation) "
    "tracked at 15 Hz by differential IK with a null-space pull toward the DROID reset posture."
)
DROID_MAX_JOINT_DELTA = 0.2  # rad per 15 Hz step that maps to a joint-velocity action of 1
GRIPPER_CLOSE_S = 0.5  # the 2F-85 closes (or opens) fully in about half a second
TRIGGER_RAMP_S = 0.15


@dataclass(frozen=True)
class SynthConfig:
    """Settings of the synthetic corpus (defaults are the shipped corpus).

    fps: recording and command rate (F = 15 Hz). substeps: IK increments per 15 Hz step.
    damping: lambda of the damped least squares. null_gain: 1/s, pull toward HOME in the null
    space (0 switches it off). velocity_margin: fraction of LIMITS.v_max the tracker may use.
    limit_margin: rad kept from each joint's position limits. n_operators: size of the pool of
    simulated people the episodes are drawn from. batch_size: episodes rolled out in lockstep.
    """

    fps: float = F_HZ
    substeps: int = 2
    damping: float = 0.03
    null_gain: float = 0.5
    velocity_margin: float = 0.9
    limit_margin: float = 0.03
    n_operators: int = 50
    batch_size: int = 64
    operator: OperatorConfig = field(default_factory=OperatorConfig)

    def __post_init__(self) -> None:
        if self.fps != F_HZ:
            raise ConfigError(f"SynthConfig.fps: DROID is recorded at 15 Hz, got {self.fps}")
        if self.substeps < 1 or self.batch_size < 1 or self.n_operators < 1:
            raise ConfigError("SynthConfig: substeps, batch_size and n_operators must be >= 1")
        if not 0 < self.velocity_margin <= 1:
            raise ConfigError(f"SynthConfig.velocity_margin must lie in (0, 1], got {self.velocity_margin}")
        if self.damping < 0 or self.null_gain < 0 or self.limit_margin < 0:
            raise ConfigError("SynthConfig: damping, null_gain and limit_margin must be >= 0")


# ---------------------------------------------------------------------------------------------
# Operators and scripts (numpy, per episode, seeded by (seed, index))


def operator_pool(seed: int, cfg: SynthConfig) -> list[OperatorProfile]:
    """The corpus' simulated people, drawn once from the corpus seed."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x0BE7]))
    return [sample_operator(rng, cfg.operator) for _ in range(cfg.n_operators)]


@functools.lru_cache(maxsize=1)
def home_pose() -> tuple[np.ndarray, np.ndarray]:
    """TCP rotation (3, 3) and position (3,) at the DROID reset posture HOME."""
    T = fk(torch.tensor(HOME, dtype=torch.float64)).numpy()
    return T[:3, :3].copy(), T[:3, 3].copy()


def script_for(seed: int, index: int, pool: Sequence[OperatorProfile], cfg: SynthConfig) -> OperatorScript:
    """The operator script of episode `index` of the corpus with `seed`."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE915, index]))
    op_id = int(rng.integers(len(pool)))
    _, p_home = home_pose()
    start = np.r_[p_home, 0.0, 0.0, 0.0]
    return episode_script(rng, pool[op_id], op_id, start, cfg.operator)


def command_rotations(angles: np.ndarray) -> np.ndarray:
    """(yaw, tilt_x, tilt_y) (..., 3) -> R_base_tcp (..., 3, 3) = Rx(tx) Ry(ty) Rz(yaw) R_home."""
    R_home, _ = home_pose()
    yaw, tx, ty = angles[..., 0], angles[..., 1], angles[..., 2]
    R = Rotation.from_euler("XYZ", np.stack([tx, ty, yaw], axis=-1).reshape(-1, 3)).as_matrix()
    return (R @ R_home).reshape(*angles.shape[:-1], 3, 3)


# ---------------------------------------------------------------------------------------------
# Differential IK tracking (torch, batched)


def _so3_log(R: Tensor) -> Tensor:
    """Rotation vectors of rotations (..., 3, 3) with angle < pi -> (..., 3)."""
    v = 0.5 * torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    s = v.norm(dim=-1, keepdim=True)  # sin(theta)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)[..., None]  # cos(theta)
    theta = torch.atan2(s, c)
    scale = torch.where(s > 1e-9, theta / s.clamp_min(1e-12), torch.ones_like(s))
    return v * scale


def ik_step(q: Tensor, p_cmd: Tensor, R_cmd: Tensor, dt: float, cfg: SynthConfig, null_gain: float) -> Tensor:
    """One differential-IK increment of length dt toward the commanded TCP poses.

    q: (B, 7). p_cmd: (B, 3). R_cmd: (B, 3, 3). Returns the next q (B, 7).
    """
    R, p = fk_tcp_rp(q)
    J = jacobian(q)  # (B, 6, 7)
    err = torch.cat([p_cmd - p, _so3_log(R_cmd @ R.transpose(-1, -2))], dim=-1)  # (B, 6)
    JJt = J @ J.transpose(-1, -2) + (cfg.damping**2) * torch.eye(6, dtype=q.dtype)
    J_pinv = J.transpose(-1, -2) @ torch.linalg.inv(JJt)  # (B, 7, 6)
    dq = (J_pinv @ (err / dt)[..., None])[..., 0]  # (B, 7)
    if null_gain > 0:
        home = torch.tensor(np.array(HOME), dtype=q.dtype)
        N = torch.eye(7, dtype=q.dtype) - J_pinv @ J  # (B, 7, 7)
        dq = dq + (N @ (null_gain * (home - q))[..., None])[..., 0]
    return _limit_step(q, dq, dt, cfg)


def _limit_step(q: Tensor, dq: Tensor, dt: float, cfg: SynthConfig) -> Tensor:
    """Scale dq (B, 7) as a whole under the velocity limits; keep q + dq dt inside the position limits."""
    v_max = torch.as_tensor(LIMITS.v_max * cfg.velocity_margin, dtype=q.dtype)
    ratio = (dq.abs() / v_max).amax(dim=-1, keepdim=True).clamp_min(1.0)  # (B, 1)
    q_next = q + (dq / ratio) * dt
    lo = torch.as_tensor(LIMITS.q_min + cfg.limit_margin, dtype=q.dtype)
    hi = torch.as_tensor(LIMITS.q_max - cfg.limit_margin, dtype=q.dtype)
    return torch.minimum(torch.maximum(q_next, lo), hi)


def track(p_cmd: np.ndarray, R_cmd: np.ndarray, cfg: SynthConfig, null_space: bool = True) -> np.ndarray:
    """Track commands sampled at the substep rate, starting at HOME.

    p_cmd: (B, N, 3), R_cmd: (B, N, 3, 3) with N = (K - 1) * substeps + 1 samples at times
    j / (fps * substeps). Returns joint positions at the frames, (B, K, 7).
    """
    B, N = p_cmd.shape[:2]
    S = cfg.substeps
    K = (N - 1) // S + 1
    dt = 1.0 / (cfg.fps * S)
    gain = cfg.null_gain if null_space else 0.0
    p_t, R_t = torch.from_numpy(p_cmd), torch.from_numpy(R_cmd)
    q = torch.tensor(np.array(HOME), dtype=torch.float64).expand(B, 7).clone()
    out = torch.empty((B, K, 7), dtype=torch.float64)
    out[:, 0] = q
    # Thousands of tiny batched ops: extra intra-op threads only add contention.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for j in range(1, N):
            q = ik_step(q, p_t[:, j], R_t[:, j], dt, cfg, gain)
            if j % S == 0:
                out[:, j // S] = q
    finally:
        torch.set_num_threads(threads)
    return out.numpy()


# ---------------------------------------------------------------------------------------------
# Gripper, actions, Cartesian pose


def trigger_signal(script: OperatorScript, t: np.ndarray) -> np.ndarray:
    """The operator's trigger (gripper command) at times t (N,): 0 open .. 1 closed."""
    u = np.zeros_like(t)
    for ev in script.gripper_events:
        ramp = np.clip((t - ev.time) / TRIGGER_RAMP_S, 0.0, 1.0)
        u = np.where(t >= ev.time, ramp if ev.close else 1.0 - ramp, u)
    return u


def gripper_response(script: OperatorScript, u: np.ndarray, fps: float) -> np.ndarray:
    """Measured gripper position (K,): follows the trigger at a constant closing rate and
    stops at the object's width (the last close event's `stop`)."""
    g = np.zeros_like(u)
    rate = 1.0 / (GRIPPER_CLOSE_S * fps)
    t = np.arange(len(u)) / fps
    for k in range(1, len(u)):
        closes = [ev for ev in script.gripper_events if ev.close and ev.time <= t[k]]
        stop = closes[-1].stop if closes else 1.0
        target = min(u[k], stop)
        g[k] = g[k - 1] + np.clip(target - g[k - 1], -rate, rate)
    return g


def droid_actions(q: np.ndarray, trigger: np.ndarray) -> np.ndarray:
    """DROID actions (K, 8): (q[k+1] - q[k]) / 0.2 clipped to [-1, 1], last frame repeated; + trigger."""
    vel = np.clip(np.diff(q, axis=0) / DROID_MAX_JOINT_DELTA, -1.0, 1.0)  # (K - 1, 7)
    vel = np.concatenate([vel, vel[-1:]], axis=0)
    return np.concatenate([vel, trigger[:, None]], axis=1)


def cartesian_pose(q: np.ndarray) -> np.ndarray:
    """FK of q (K, 7) -> (K, 6) [x, y, z, roll, pitch, yaw], extrinsic x-y-z Euler angles."""
    T = fk(torch.from_numpy(q)).numpy()  # (K, 4, 4)
    rpy = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz")
    return np.concatenate([T[:, :3, 3], rpy], axis=1)


# ---------------------------------------------------------------------------------------------
# Batches of episodes


def _frames(script: OperatorScript, fps: float) -> int:
    return math.floor(script.duration * fps + 1e-9) + 1


def commands_for(
    scripts: Sequence[OperatorScript], cfg: SynthConfig
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Commands of a batch at the substep rate, padded (holding the last) to the longest.

    Returns p_cmd (B, N, 3), R_cmd (B, N, 3, 3) and the frame count K of each episode.
    """
    counts = [_frames(s, cfg.fps) for s in scripts]
    N = (max(counts) - 1) * cfg.substeps + 1
    t = np.arange(N) / (cfg.fps * cfg.substeps)  # (N,)
    cmds = []
    for s, K in zip(scripts, counts, strict=True):
        t_s = np.minimum(t, (K - 1) / cfg.fps)
        cmds.append(s.command(t_s))
    c = np.stack(cmds)  # (B, N, 6)
    return np.ascontiguousarray(c[..., :3]), command_rotations(c[..., 3:]), counts


def rollout(
    scripts: Sequence[OperatorScript], indices: Sequence[int], cfg: SynthConfig, null_space: bool = True
) -> list[Episode]:
    """Track a batch of scripts in lockstep and record their episodes."""
    p_cmd, R_cmd, counts = commands_for(scripts, cfg)
    q_all = track(p_cmd, R_cmd, cfg, null_space)  # (B, K_max, 7)
    episodes = []
    for b, (s, K, index) in enumerate(zip(scripts, counts, indices, strict=True)):
        q = q_all[b, :K]
        t = np.arange(K) / cfg.fps
        trigger = trigger_signal(s, t)
        episodes.append(
            Episode(
                joint_position=q,
                gripper_position=gripper_response(s, trigger, cfg.fps),
                timestamp=t,
                instruction=s.instruction,
                source=f"{SOURCE_PREFIX}:ep{index:06d}",
                cartesian_position=cartesian_pose(q),
                actions=droid_actions(q, trigger),
            )
        )
    return episodes


def synthesize(
    n: int,
    seed: int = 0,
    cfg: SynthConfig | None = None,
    *,
    start: int = 0,
    null_space: bool = True,
    batch_size: int | None = None,
) -> Iterator[Episode]:
    """Stream episodes start .. start + n - 1 of the synthetic corpus with `seed`, in order."""
    cfg = cfg or SynthConfig()
    if n < 0:
        raise ConfigError(f"number of episodes must be >= 0, got {n}")
    bs = batch_size or cfg.batch_size
    pool = operator_pool(seed, cfg)
    for lo in range(start, start + n, bs):
        indices = list(range(lo, min(lo + bs, start + n)))
        scripts = [script_for(seed, i, pool, cfg) for i in indices]
        yield from rollout(scripts, indices, cfg, null_space)


# ---------------------------------------------------------------------------------------------
# Building the corpus on disk


@dataclass(frozen=True)
class CorpusSummary:
    """What `build_corpus` wrote."""

    root: Path
    episodes: int
    frames: int
    seconds: float  # recorded duration, frames / fps
    wall_s: float

    def line(self) -> str:
        return (
            f"wrote {self.episodes} synthetic episodes, {self.frames:,} frames "
            f"({self.seconds / 60:.1f} min of motion at 15 Hz) to {self.root} in {self.wall_s:.1f} s"
        )


def build_corpus(
    out: str | Path,
    n: int,
    seed: int = 0,
    cfg: SynthConfig | None = None,
    *,
    version: str = "v2.1",
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> CorpusSummary:
    """Synthesize n episodes and write them as a LeRobot dataset rooted at `out`.

    progress: called with the number of episodes written after each committed batch.
    """
    from dataclasses import asdict

    from datafarm.export.lerobot import DatasetSpec, LeRobotWriter

    cfg = cfg or SynthConfig()
    spec = DatasetSpec(version=version, cartesian=True, source_prefix=SOURCE_PREFIX)  # type: ignore[arg-type]
    provenance = {
        "synthetic": True,
        "description": DESCRIPTION,
        "seed": seed,
        "episodes": n,
        "config": asdict(cfg),
    }
    writer = LeRobotWriter(out, spec, overwrite=overwrite, provenance=provenance)
    t0 = time.perf_counter()
    batch: list[Episode] = []
    for ep in synthesize(n, seed, cfg):
        batch.append(ep)
        if len(batch) == cfg.batch_size:
            writer.add_episodes(batch)
            batch = []
            if progress is not None:
                progress(writer.total_episodes)
    if batch:
        writer.add_episodes(batch)
        if progress is not None:
            progress(writer.total_episodes)
    frames = writer.total_frames
    return CorpusSummary(Path(out), writer.total_episodes, frames, frames / cfg.fps, time.perf_counter() - t0)


__all__ = [
    "DESCRIPTION",
    "SOURCE_PREFIX",
    "CorpusSummary",
    "SynthConfig",
    "build_corpus",
    "cartesian_pose",
    "droid_actions",
    "ik_step",
    "operator_pool",
    "rollout",
    "script_for",
    "synthesize",
    "track",
]
