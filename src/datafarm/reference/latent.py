"""The latent reference density N(mu, Sigma) and the trajectory cost c_traj.

After training, the encoder is frozen and only its deterministic embedding E_phi(xi) = mu(xi)
is used. A Gaussian is fitted to the embeddings of reference windows (paper, "Latent reference
density"): sub-segments of 50-95 frames (the length of a planner segment at 15 Hz) and random
crops as in training. The cost of a timed trajectory xi is the squared Mahalanobis distance

    c_traj(xi) = (E_phi(xi) - mu)^T Sigma^{-1} (E_phi(xi) - mu),

where E_phi includes the resampling to F = 15 Hz, the 28 features and their standardisation.
`TrajectoryCost` evaluates it batched and differentiably with respect to waypoint positions
and times (`c_traj`), or for trajectories already on the 15 Hz grid (`c_traj_resampled`: the
path optimiser precomputes the resampling Jacobian and needs the cost of the 15 Hz samples).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from datafarm.errors import ConfigError, InputError
from datafarm.rates import F_HZ
from datafarm.reference.encoder import TrajectoryEncoder, encoder_input
from datafarm.reference.train_encoder import (
    CropSpec,
    TrainResult,
    check_episodes,
    gather_windows,
    prefix_mask,
    sample_crops,
    sample_segments,
    window_batch,
)
from datafarm.trajectory.features import ChannelStats
from datafarm.trajectory.resample import resample_uniform


@dataclass(frozen=True)
class LatentConfig:
    """Which reference windows the latent Gaussian is fitted on, and its ridge.

    ``segments_per_episode`` windows of U{50..95} frames per episode (planner-segment length at
    15 Hz), plus the full episode and ``crops.crops_per_episode`` random crops as in training.
    ``ridge`` is added to the diagonal of Sigma, relative to its mean variance.
    The percentiles use ``percentile_segments_per_episode`` segments per held-out episode.
    """

    segments_per_episode: int = 8
    segment_min_frames: int = 50
    segment_max_frames: int = 95
    crops: CropSpec = field(default_factory=CropSpec)
    ridge: float = 1e-3
    percentile_segments_per_episode: int = 8
    batch_size: int = 256
    fs: float = F_HZ
    seed: int = 0

    def __post_init__(self) -> None:
        if self.segments_per_episode < 0 or self.percentile_segments_per_episode < 1:
            raise ConfigError("LatentConfig: segments_per_episode >= 0, percentile_segments_per_episode >= 1")
        if not 3 <= self.segment_min_frames <= self.segment_max_frames:
            raise ConfigError(
                f"LatentConfig needs 3 <= segment_min_frames <= segment_max_frames, got "
                f"{self.segment_min_frames}, {self.segment_max_frames}"
            )
        if self.ridge < 0 or self.batch_size < 1 or not self.fs > 0:
            raise ConfigError("LatentConfig: ridge >= 0, batch_size >= 1, fs > 0")


# ---------------------------------------------------------------- the Gaussian


@dataclass(frozen=True)
class LatentGaussian:
    """N(mu, Sigma) over the latent space: mu (d,), Sigma (d, d) (ridge included), float64.

    ``chol`` (lower Cholesky factor of Sigma) and ``precision`` (Sigma^-1) are derived.
    """

    mu: np.ndarray
    Sigma: np.ndarray
    n_samples: int = 0
    chol: np.ndarray = field(init=False, repr=False)
    precision: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mu = np.array(self.mu, dtype=np.float64)
        Sigma = np.array(self.Sigma, dtype=np.float64)
        d = mu.shape[0] if mu.ndim == 1 else -1
        if d < 1 or Sigma.shape != (d, d) or not (np.all(np.isfinite(mu)) and np.all(np.isfinite(Sigma))):
            raise InputError(
                f"LatentGaussian needs finite mu (d,) and Sigma (d, d); got {mu.shape}, {Sigma.shape}"
            )
        Sigma = 0.5 * (Sigma + Sigma.T)
        try:
            chol = np.linalg.cholesky(Sigma)
        except np.linalg.LinAlgError:
            raise InputError("LatentGaussian.Sigma is not positive definite") from None
        eye = np.eye(d)
        inv_chol = np.linalg.solve(chol, eye)
        for name, value in (
            ("mu", mu),
            ("Sigma", Sigma),
            ("chol", chol),
            ("precision", inv_chol.T @ inv_chol),
        ):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def dim(self) -> int:
        return int(self.mu.shape[0])

    @classmethod
    def fit(cls, z: np.ndarray, ridge: float = 1e-3) -> LatentGaussian:
        """Sample mean and covariance of embeddings z (K, d), plus ``ridge * mean variance * I``."""
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[0] < 2:
            raise InputError(f"LatentGaussian.fit needs z of shape (K >= 2, d), got {z.shape}")
        mu = z.mean(axis=0)
        Sigma = np.cov(z, rowvar=False, bias=False).reshape(z.shape[1], z.shape[1])
        scale = max(float(np.trace(Sigma)) / z.shape[1], 1e-12)
        return cls(mu=mu, Sigma=Sigma + ridge * scale * np.eye(z.shape[1]), n_samples=int(z.shape[0]))

    def mahalanobis_sq(self, z: np.ndarray) -> np.ndarray:
        """(z - mu)^T Sigma^-1 (z - mu) for z (..., d) -> (...)."""
        diff = np.asarray(z, dtype=np.float64) - self.mu
        return np.einsum("...i,ij,...j->...", diff, self.precision, diff)

    def to_dict(self) -> dict[str, Any]:
        return {"mu": self.mu.tolist(), "Sigma": self.Sigma.tolist(), "n_samples": self.n_samples}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LatentGaussian:
        try:
            return cls(
                mu=np.asarray(d["mu"]), Sigma=np.asarray(d["Sigma"]), n_samples=int(d.get("n_samples", 0))
            )
        except KeyError as e:
            raise InputError(f"LatentGaussian dict lacks field {e.args[0]!r}") from None


# ---------------------------------------------------------------- embeddings of reference windows


def _stats_tensors(stats: ChannelStats, device: torch.device) -> tuple[Tensor, Tensor]:
    return torch.from_numpy(stats.mean.copy()).to(device), torch.from_numpy(stats.std.copy()).to(device)


@torch.no_grad()
def embed_windows(
    encoder: TrajectoryEncoder,
    stats: ChannelStats,
    episodes: list[np.ndarray],
    windows: np.ndarray,
    fs: float = F_HZ,
    batch_size: int = 256,
) -> np.ndarray:
    """Deterministic embeddings (K, d) of windows (K, 3) = (episode, start, length) of 15 Hz
    episodes, in eval mode. Windows are batched in length order to keep padding small."""
    was_training = encoder.training
    encoder.eval()
    param = next(encoder.parameters())
    mean, std = _stats_tensors(stats, param.device)
    order = np.argsort(windows[:, 2], kind="stable")
    out = np.empty((len(windows), encoder.arch.latent_dim))
    for lo in range(0, len(order), batch_size):
        idx = order[lo : lo + batch_size]
        x, mask = window_batch(episodes, windows[idx], (mean, std), fs, param.device, param.dtype)
        out[idx] = encoder.embed(x, mask).double().cpu().numpy()
    encoder.train(was_training)
    return out


def reference_windows(lengths: np.ndarray, config: LatentConfig, rng: np.random.Generator) -> np.ndarray:
    """Windows (K, 3) for the latent fit: planner-length segments plus full episodes and crops."""
    segments = sample_segments(
        lengths, config.segments_per_episode, config.segment_min_frames, config.segment_max_frames, rng
    )
    return np.concatenate([segments, sample_crops(lengths, config.crops, rng)])


def fit_latent(
    encoder: TrajectoryEncoder,
    stats: ChannelStats,
    episodes: list[np.ndarray],
    config: LatentConfig | None = None,
) -> LatentGaussian:
    """Fit N(mu, Sigma) to deterministic embeddings of reference windows of 15 Hz episodes
    (each (T_i, 7)): ``config.segments_per_episode`` segments of 50-95 frames per episode,
    the full episode and its random crops (see `LatentConfig`). Seeded by ``config.seed``."""
    cfg = config or LatentConfig()
    eps = check_episodes(episodes, 3)
    rng = np.random.default_rng([cfg.seed, 11])
    windows = reference_windows(np.array([len(e) for e in eps]), cfg, rng)
    z = embed_windows(encoder, stats, eps, windows, cfg.fs, cfg.batch_size)
    return LatentGaussian.fit(z, cfg.ridge)


# ---------------------------------------------------------------- the cost


class TrajectoryCost(nn.Module):
    """c_traj(xi): squared Mahalanobis distance of E_phi(xi) to the latent reference Gaussian.

    Holds the frozen encoder (always in eval mode, no parameter gradients), the channel
    statistics and the Gaussian as buffers. ``.double()`` / ``.to(device)`` move everything.
    """

    channel_mean: Tensor
    channel_std: Tensor
    latent_mu: Tensor
    latent_precision: Tensor

    def __init__(
        self, encoder: TrajectoryEncoder, stats: ChannelStats, latent: LatentGaussian, fs: float = F_HZ
    ) -> None:
        super().__init__()
        if latent.dim != encoder.arch.latent_dim:
            raise InputError(f"latent Gaussian has d = {latent.dim}, encoder d = {encoder.arch.latent_dim}")
        if not fs > 0:
            raise InputError(f"fs must be positive, got {fs}")
        self.encoder = encoder.eval().requires_grad_(False)
        self.fs = float(fs)
        self.register_buffer("channel_mean", torch.from_numpy(stats.mean.copy()))
        self.register_buffer("channel_std", torch.from_numpy(stats.std.copy()))
        self.register_buffer("latent_mu", torch.from_numpy(latent.mu.copy()))
        self.register_buffer("latent_precision", torch.from_numpy(latent.precision.copy()))

    def train(self, mode: bool = True) -> TrajectoryCost:
        """The encoder stays in eval mode whatever the mode (frozen BatchNorm, no dropout)."""
        super().train(mode)
        self.encoder.eval()
        return self

    def embed_resampled(self, q15: Tensor, mask: Tensor | None = None) -> Tensor:
        """E_phi of configurations on the 15 Hz grid: q15 (B, N, 7), mask (B, N) -> (B, d).

        Features are formed in float64 (third differences of float32 angles lose jerk precision)
        and cast to the encoder's dtype; the result has the encoder's dtype.
        """
        if q15.ndim != 3 or q15.shape[-1] != 7:
            raise InputError(f"q15 must have shape (B, N, 7), got {tuple(q15.shape)}")
        dtype = next(self.encoder.parameters()).dtype
        x = encoder_input(q15.to(torch.float64), mask, self.channel_mean, self.channel_std, self.fs)
        return self.encoder.embed(x.to(dtype), mask)

    def mahalanobis_sq(self, z: Tensor) -> Tensor:
        """(z - mu)^T Sigma^-1 (z - mu) for z (B, d) -> (B,)."""
        diff = z - self.latent_mu.to(z.dtype)
        return torch.einsum("bi,ij,bj->b", diff, self.latent_precision.to(z.dtype), diff)

    def c_traj_resampled(self, q15: Tensor, mask: Tensor | None = None) -> Tensor:
        """c_traj of trajectories already on the 15 Hz grid: q15 (B, N, 7), mask (B, N) -> (B,)."""
        return self.mahalanobis_sq(self.embed_resampled(q15, mask))

    def resample(self, q: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Timed waypoints q (B, T, 7), t (B, T) or (T,) in seconds -> 15 Hz (q15 (B, N, 7), mask)."""
        if q.ndim != 3:
            raise InputError(f"q must have shape (B, T, 7), got {tuple(q.shape)}")
        if t.ndim == 1:
            t = t.expand(q.shape[0], -1)
        return resample_uniform(q, t.to(q.dtype), fs=self.fs)

    def embed(self, q: Tensor, t: Tensor) -> Tensor:
        """E_phi(xi) of timed trajectories: q (B, T, 7), t (B, T) seconds -> (B, d)."""
        return self.embed_resampled(*self.resample(q, t))

    def c_traj(self, q: Tensor, t: Tensor) -> Tensor:
        """c_traj of timed trajectories q (B, T, 7), t (B, T) (seconds, any rate) -> (B,).

        Differentiable with respect to q and t (through the resampling's interpolation weights
        and start time; the number of 15 Hz samples is piecewise constant in t).
        """
        return self.c_traj_resampled(*self.resample(q, t))

    def forward(self, q: Tensor, t: Tensor) -> Tensor:
        return self.c_traj(q, t)

    @torch.no_grad()
    def c_traj_windows(
        self, episodes: list[np.ndarray], windows: np.ndarray, batch_size: int = 256
    ) -> np.ndarray:
        """c_traj (K,) of windows (K, 3) of 15 Hz episodes, batched in length order."""
        device = self.channel_mean.device
        order = np.argsort(windows[:, 2], kind="stable")
        out = np.empty(len(windows))
        for lo in range(0, len(order), batch_size):
            idx = order[lo : lo + batch_size]
            q, lengths = gather_windows(episodes, windows[idx])
            mask = prefix_mask(lengths, q.shape[1], device)
            c = self.c_traj_resampled(torch.from_numpy(q).to(device), mask)
            out[idx] = c.double().cpu().numpy()
        return out


def c_traj_percentiles(
    cost: TrajectoryCost, episodes: list[np.ndarray], config: LatentConfig | None = None
) -> dict[str, float]:
    """p50 / p90 / p99 of c_traj on planner-length segments (50-95 frames) of 15 Hz episodes
    (the held-out reference episodes), ``percentile_segments_per_episode`` per episode."""
    cfg = config or LatentConfig()
    eps = check_episodes(episodes, 3)
    rng = np.random.default_rng([cfg.seed, 12])
    lengths = np.array([len(e) for e in eps])
    windows = sample_segments(
        lengths, cfg.percentile_segments_per_episode, cfg.segment_min_frames, cfg.segment_max_frames, rng
    )
    c = cost.c_traj_windows(eps, windows, cfg.batch_size)
    p50, p90, p99 = np.percentile(c, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99)}


def fit_trajectory_cost(
    result: TrainResult, episodes: list[np.ndarray], config: LatentConfig | None = None
) -> tuple[TrajectoryCost, dict[str, float]]:
    """From a training result and the episodes it was trained on: fit the latent Gaussian on
    the training episodes, build the `TrajectoryCost`, and its c_traj percentiles on the
    held-out episodes. Returns (cost, {"p50", "p90", "p99"})."""
    encoder = result.build_encoder()
    train_eps = [episodes[i] for i in result.train_episodes]
    held_eps = [episodes[i] for i in result.heldout_episodes]
    latent = fit_latent(encoder, result.channel_stats, train_eps, config)
    cost = TrajectoryCost(encoder, result.channel_stats, latent, fs=result.config.fs)
    return cost, c_traj_percentiles(cost, held_eps, config)
