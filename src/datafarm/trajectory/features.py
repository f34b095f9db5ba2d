"""The encoder's 28 input channels ``[q | v | a | j]`` and their fixed standardisation.

``v = D q``, ``a = D^2 q``, ``j = D^3 q`` with D the central-difference operator of step 1/F
(paper, Eq. "features"): second-order central differences in the interior and second-order
one-sided differences at each sequence's two ends, i.e. ``numpy.gradient(x, 1/F,
edge_order=2)``. Sequences of 2 frames fall back to the first-order difference and single frames
get derivative 0. D is linear, so the features are linear (hence affine) in q; the alignment
stage relies on that to precompute the Jacobian (`feature_operator`).

Channel order: columns 0-6 q (joints 1..7), 7-13 v, 14-20 a, 21-27 j.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, overload

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import InputError
from datafarm.rates import F_HZ

NUM_CHANNELS = 28
STD_FLOOR = 1e-6


def _lengths_from_mask(mask: Tensor | None, B: int, N: int, device: torch.device) -> Tensor:
    """(B,) valid lengths from a prefix mask (B, N); all N when mask is None."""
    if mask is None:
        return torch.full((B,), N, dtype=torch.int64, device=device)
    if mask.shape != (B, N):
        raise InputError(f"mask must have shape {(B, N)}, got {tuple(mask.shape)}")
    lengths = mask.sum(dim=1).to(torch.int64)
    prefix = torch.arange(N, device=device)[None, :] < lengths[:, None]
    bad = torch.nonzero((prefix != mask.bool()).any(dim=1))
    if bad.numel():
        raise InputError(f"mask row {int(bad[0, 0])} is not a prefix (valid frames first, then padding)")
    return lengths


def central_diff(x: Tensor, lengths: Tensor, fs: float = F_HZ) -> Tensor:
    """One application of D along dim 1 of x (B, N, C), respecting per-row valid lengths (B,).

    With steps d_i = x[i+1] - x[i] and h = 1/fs: interior (d[i-1] + d[i]) / (2h) (= (x[i+1] -
    x[i-1]) / (2h)); first frame (3 d[0] - d[1]) / (2h) (= (-3x0 + 4x1 - x2) / (2h)); last
    frame L-1 (3 d[L-2] - d[L-3]) / (2h); L = 2: d[0] / h at both frames; L <= 1: 0.
    Positions >= L are 0. Written on the steps rather than on x so that a constant sequence
    gives exactly 0 and large offsets in q do not cost precision.
    """
    B, N, C = x.shape
    h = 1.0 / fs
    out = torch.zeros_like(x)
    if N < 2:
        return out
    d = x[:, 1:] - x[:, :-1]  # (B, N - 1, C)
    out[:, 1:-1] = (d[:, :-1] + d[:, 1:]) / (2 * h)
    if N >= 3:
        out[:, 0] = (3 * d[:, 0] - d[:, 1]) / (2 * h)
    L = lengths.clamp(min=2)

    def step(back: int) -> Tensor:  # step d[L - back] of each row, (B, 1, C)
        return torch.gather(d, 1, (L - back).clamp(min=0)[:, None, None].expand(B, 1, C))

    d_last, d_prev = step(2), step(3)
    first_order = d_last / h  # used when L == 2
    end = torch.where((lengths >= 3)[:, None, None], (3 * d_last - d_prev) / (2 * h), first_order)
    out = out.scatter(1, (L - 1)[:, None, None].expand(B, 1, C), end)
    out[:, 0] = torch.where((lengths == 2)[:, None], first_order[:, 0], out[:, 0])
    # Rows of one frame have no derivative; padding is 0.
    valid = (torch.arange(N, device=x.device)[None, :] < lengths[:, None]) & (lengths >= 2)[:, None]
    return out * valid[..., None]  # (B, N, C)


def derivatives(q: Tensor, fs: float = F_HZ, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """(v, a, j) = (D q, D^2 q, D^3 q), each (B, N, C), for q (B, N, C); 0 at padding.

    mask: optional (B, N) bool prefix mask of valid frames (note the argument order: fs first).
    """
    if q.ndim != 3:
        raise InputError(f"q must have shape (B, N, 7), got {tuple(q.shape)}")
    lengths = _lengths_from_mask(mask, q.shape[0], q.shape[1], q.device)
    v = central_diff(q, lengths, fs)
    a = central_diff(v, lengths, fs)
    j = central_diff(a, lengths, fs)
    return v, a, j


def joint_features(q: Tensor, mask: Tensor | None = None, fs: float = F_HZ) -> Tensor:
    """The 28 channels [q | v | a | j] (B, N, 28) of resampled configurations q (B, N, 7).

    mask: (B, N) bool prefix mask of valid frames (e.g. from `resample_uniform`); each row's
    derivatives use its own ends. Padded positions are 0 in every channel. Linear in q.
    """
    if q.ndim != 3 or q.shape[-1] != 7:
        raise InputError(f"q must have shape (B, N, 7), got {tuple(q.shape)}")
    v, a, j = derivatives(q, fs, mask)
    q_masked = q if mask is None else q * mask[..., None].to(q.dtype)
    return torch.cat([q_masked, v, a, j], dim=-1)  # (B, N, 28)


def derivative_matrix(n: int, fs: float = F_HZ) -> np.ndarray:
    """The matrix of D for one sequence of n frames, shape (n, n): ``D @ x == gradient(x)``."""
    if n < 1:
        raise InputError(f"n must be >= 1, got {n}")
    D = np.zeros((n, n))
    h = 1.0 / fs
    if n == 2:
        D[:, 0], D[:, 1] = -1.0 / h, 1.0 / h
    elif n >= 3:
        i = np.arange(1, n - 1)
        D[i, i - 1], D[i, i + 1] = -0.5 / h, 0.5 / h
        D[0, :3] = np.array([-3.0, 4.0, -1.0]) / (2 * h)
        D[-1, -3:] = np.array([1.0, -4.0, 3.0]) / (2 * h)
    return D


def feature_operator(n: int, fs: float = F_HZ) -> np.ndarray:
    """Stacked operators [I; D; D^2; D^3], shape (4, n, n): channel block b of the features of
    q (n, 7) is ``op[b] @ q`` (the constant Jacobian of the features with respect to q)."""
    D = derivative_matrix(n, fs)
    D2 = D @ D
    return np.stack([np.eye(n), D, D2, D2 @ D])


def joint_features_np(q: np.ndarray, fs: float = F_HZ) -> np.ndarray:
    """numpy version for one sequence: q (T, 7) -> [q | v | a | j] (T, 28), float64."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 7:
        raise InputError(f"q must have shape (T, 7), got {q.shape}")
    v = gradient_np(q, fs)
    a = gradient_np(v, fs)
    return np.concatenate([q, v, a, gradient_np(a, fs)], axis=1)


def gradient_np(x: np.ndarray, fs: float = F_HZ) -> np.ndarray:
    """D along axis -2 of x (..., T, C): the numpy twin of `central_diff` for full-length rows.

    Equal to ``numpy.gradient(x, 1/fs, axis=-2, edge_order=2)`` up to rounding (first order for
    T = 2, zeros for T = 1), but computed on the steps so constant stretches give exactly 0.
    """
    T = x.shape[-2]
    out = np.zeros_like(x, dtype=np.float64)
    if T < 2:
        return out
    h = 1.0 / fs
    d = np.diff(x, axis=-2)  # (..., T - 1, C)
    if T == 2:
        out[..., :, :] = d / h
        return out
    out[..., 1:-1, :] = (d[..., :-1, :] + d[..., 1:, :]) / (2 * h)
    out[..., 0, :] = (3 * d[..., 0, :] - d[..., 1, :]) / (2 * h)
    out[..., -1, :] = (3 * d[..., -1, :] - d[..., -2, :]) / (2 * h)
    return out


@dataclass(frozen=True)
class ChannelStats:
    """Fixed per-channel mean and standard deviation of the 28 features, each (28,) float64.

    Fitted once on the reference corpus (`fit`) and stored in the reference bundle
    (`to_dict` / `from_dict`); `standardise` computes ``(Y - mean) / std``.
    """

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self) -> None:
        for name in ("mean", "std"):
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != (NUM_CHANNELS,) or not np.all(np.isfinite(value)):
                raise InputError(f"ChannelStats.{name} must be 28 finite numbers, got shape {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.std <= 0):
            raise InputError(f"ChannelStats.std must be positive; channel {int(np.argmin(self.std))} is not")

    @classmethod
    def fit(cls, features: list[np.ndarray], eps: float = STD_FLOOR) -> ChannelStats:
        """Pooled mean and std over all frames of all sequences (each (T_i, 28)); std >= eps."""
        if not features:
            raise InputError("ChannelStats.fit needs at least one feature array")
        total, total_sq, count = np.zeros(NUM_CHANNELS), np.zeros(NUM_CHANNELS), 0
        for i, f in enumerate(features):
            f = np.asarray(f, dtype=np.float64)
            if f.ndim != 2 or f.shape[1] != NUM_CHANNELS:
                raise InputError(f"features[{i}] must have shape (T, 28), got {f.shape}")
            total += f.sum(axis=0)
            count += f.shape[0]
        mean = total / max(count, 1)
        # Second pass about the mean: avoids the cancellation of E[x^2] - E[x]^2 on large data.
        for f in features:
            total_sq += ((np.asarray(f, dtype=np.float64) - mean) ** 2).sum(axis=0)
        if count == 0:
            raise InputError("ChannelStats.fit got only empty feature arrays")
        std = np.maximum(np.sqrt(total_sq / count), eps)
        return cls(mean=mean, std=std)

    @overload
    def standardise(self, x: Tensor) -> Tensor: ...
    @overload
    def standardise(self, x: np.ndarray) -> np.ndarray: ...
    def standardise(self, x: Tensor | np.ndarray) -> Tensor | np.ndarray:
        """(x - mean) / std over the last axis (..., 28); torch in -> torch out (same dtype and
        device, differentiable), numpy in -> numpy out."""
        if x.shape[-1] != NUM_CHANNELS:
            raise InputError(f"expected last dimension 28, got shape {tuple(x.shape)}")
        if isinstance(x, Tensor):
            mean = torch.tensor(self.mean, dtype=x.dtype, device=x.device)
            std = torch.tensor(self.std, dtype=x.dtype, device=x.device)
            return (x - mean) / std
        return (np.asarray(x, dtype=np.float64) - self.mean) / self.std

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready {"mean": [28 floats], "std": [28 floats]}."""
        return {"mean": [float(m) for m in self.mean], "std": [float(s) for s in self.std]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ChannelStats:
        """Inverse of `to_dict`."""
        try:
            return cls(mean=np.asarray(d["mean"]), std=np.asarray(d["std"]))
        except KeyError as e:
            raise InputError(f"ChannelStats dict lacks field {e.args[0]!r}") from None
