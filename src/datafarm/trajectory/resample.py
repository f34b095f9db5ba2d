"""Resampling timed joint trajectories to the encoder rate F = 15 Hz.

A timed segment ``((q_i, t_i))_{i=1..n}`` is turned into configurations at the uniform times
``t_1 + k / F`` (paper, appendix "Trajectory inputs") by linear interpolation between the two
waypoints that bracket each sample time. Two versions:

- `resample_uniform` (torch, batched, differentiable with respect to the waypoint positions
  *and* times) for the planner and the trajectory cost;
- `resample_episode` (numpy, one episode) for data loading.

The number of samples of a segment, ``floor((t_n - t_1) * F) + 1``, is piecewise constant in the
waypoint times and is not differentiated.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import InputError
from datafarm.rates import F_HZ

# Tolerance (in samples) so that a duration of exactly k / F yields k + 1 samples despite rounding.
COUNT_TOL = 1e-9


def sample_counts(t: Tensor, fs: float = F_HZ) -> Tensor:
    """Number of uniform samples of each row: ``floor((t_end - t0) * fs + 1e-9) + 1``.

    t: (B, T) waypoint times, non-decreasing along T (padding may repeat the last time).
    Returns (B,) int64.
    """
    span = (t[:, -1] - t[:, 0]).detach()  # (B,)
    return torch.floor(span * fs + COUNT_TOL).to(torch.int64) + 1


def _check_resample_inputs(q: Tensor, t: Tensor, fs: float) -> None:
    if q.ndim != 3 or q.shape[-1] != 7:
        raise InputError(f"q must have shape (B, T, 7), got {tuple(q.shape)}")
    if t.shape != q.shape[:2]:
        raise InputError(f"t must have shape {tuple(q.shape[:2])} (B, T), got {tuple(t.shape)}")
    if q.shape[1] < 2:
        raise InputError(f"each row needs at least 2 waypoints, got T = {q.shape[1]}")
    if not fs > 0:
        raise InputError(f"fs must be positive, got {fs}")
    dt = (t[:, 1:] - t[:, :-1]).detach()
    bad = torch.nonzero(~(dt >= 0).all(dim=1))
    if bad.numel():
        raise InputError(f"t must be non-decreasing along each row; row {int(bad[0, 0])} is not")
    flat = torch.nonzero(dt[:, 0] <= 0)
    if flat.numel():
        raise InputError(f"row {int(flat[0, 0])} has t[1] <= t[0]: a segment must have a duration")


def resample_uniform(
    q: Tensor, t: Tensor, fs: float = F_HZ, n_max: int | None = None
) -> tuple[Tensor, Tensor]:
    """Resample timed waypoints at ``t0 + k / fs`` by linear interpolation, batched.

    q: (B, T, 7) waypoint configurations; t: (B, T) their times in seconds, strictly increasing
    from each row's own ``t[:, 0]`` (rows shorter than T are padded by repeating their last
    ``(t, q)``). Row b gets ``n_b = floor((t_end - t0) * fs + 1e-9) + 1`` samples,
    k = 0..n_b - 1; the output is padded to N = max_b n_b, or to ``n_max`` if given (rows with
    more samples are then truncated to their first ``n_max``).

    Returns ``(q_res, mask)``: q_res (B, N, 7) and mask (B, N) bool, True on valid samples.
    Padded positions repeat the row's last valid sample (so they are finite and harmless),
    but consumers should use the mask.

    Differentiable with respect to q and t: the sample times depend on ``t0`` and the
    interpolation weights on the bracketing waypoint times.
    """
    _check_resample_inputs(q, t, fs)
    B, T, _ = q.shape
    counts = sample_counts(t, fs)  # (B,)
    N = int(counts.max()) if n_max is None else int(n_max)
    if N < 1:
        raise InputError(f"n_max must be >= 1, got {n_max}")
    k = torch.arange(N, device=q.device)  # (N,)
    mask = k[None, :] < counts[:, None]  # (B, N)
    # Padded samples are placed at the row's last valid sample time, so they repeat it.
    k_eff = torch.minimum(k[None, :], counts[:, None] - 1).to(t.dtype)  # (B, N)
    s = t[:, :1] + k_eff / fs  # (B, N) sample times, differentiable through t0
    # Segment i with t_i < s <= t_{i+1} (side="left" picks the strictly increasing segment
    # even when padding repeats the last time); s == t0 uses segment 0.
    idx = torch.searchsorted(t.detach().contiguous(), s.detach().contiguous(), side="left") - 1
    idx = idx.clamp(0, T - 2)  # (B, N)
    t_lo = torch.gather(t, 1, idx)  # (B, N)
    t_hi = torch.gather(t, 1, idx + 1)
    dt = t_hi - t_lo
    safe_dt = torch.where(dt > 0, dt, torch.ones_like(dt))
    w = ((s - t_lo) / safe_dt).clamp(0.0, 1.0)  # (B, N)
    q_lo = torch.gather(q, 1, idx[..., None].expand(B, N, 7))  # (B, N, 7)
    q_hi = torch.gather(q, 1, (idx + 1)[..., None].expand(B, N, 7))
    q_res = q_lo + w[..., None] * (q_hi - q_lo)
    return q_res, mask


def resample_episode(t: np.ndarray, x: np.ndarray, fs: float = F_HZ) -> tuple[np.ndarray, np.ndarray]:
    """Resample one recorded episode to the uniform times ``t[0] + k / fs`` (numpy).

    t: (T,) strictly increasing times in seconds; x: (T, D) values (joint positions, gripper...).
    Returns ``(t_res (N,), x_res (N, D))`` with N = floor((t[-1] - t[0]) * fs + 1e-9) + 1, by
    linear interpolation per column.
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if t.ndim != 1 or x.ndim != 2 or x.shape[0] != t.shape[0]:
        raise InputError(f"expected t (T,) and x (T, D); got t {t.shape}, x {x.shape}")
    if t.shape[0] < 2:
        raise InputError(f"an episode needs at least 2 frames, got {t.shape[0]}")
    if not fs > 0:
        raise InputError(f"fs must be positive, got {fs}")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise InputError(f"timestamps must be strictly increasing; t[{bad[0] + 1}] <= t[{bad[0]}]")
    n = math.floor((t[-1] - t[0]) * fs + COUNT_TOL) + 1
    t_res = t[0] + np.arange(n) / fs
    # np.interp clamps at the ends, which only matters within the 1e-9 count tolerance.
    x_res = np.stack([np.interp(t_res, t, x[:, d]) for d in range(x.shape[1])], axis=1)
    return t_res, x_res.reshape(n, x.shape[1])
