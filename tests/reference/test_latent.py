"""Latent Gaussian, c_traj (batched, differentiable in q and t) and its separation of motion."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.reference.encoder import EncoderArchConfig, TrajectoryEncoder
from datafarm.reference.latent import (
    LatentConfig,
    LatentGaussian,
    TrajectoryCost,
    c_traj_percentiles,
    fit_latent,
    fit_trajectory_cost,
)
from datafarm.reference.train_encoder import EncoderTrainConfig, train_encoder
from datafarm.robot import HOME
from datafarm.trajectory.features import ChannelStats
from tests.reference.test_train_encoder import minjerk_episode

FS = 15.0


def _random_cost(seed: int, dtype: torch.dtype = torch.float64) -> TrajectoryCost:
    """An untrained encoder with warmed-up BatchNorm statistics and a random Gaussian."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    enc = TrajectoryEncoder().to(dtype).train()
    with torch.no_grad():
        for _ in range(2):
            enc(torch.randn(6, 28, 40, generator=gen, dtype=dtype))
    rng = np.random.default_rng(seed)
    stats = ChannelStats(mean=rng.normal(0.0, 0.1, 28), std=rng.uniform(0.5, 2.0, 28))
    A = rng.normal(size=(16, 16))
    latent = LatentGaussian(mu=rng.normal(size=16), Sigma=A @ A.T / 16 + np.eye(16))
    return TrajectoryCost(enc, stats, latent).to(dtype)


def _line(n_frames: int, speed: float, rng: np.random.Generator) -> np.ndarray:
    """Constant-velocity straight joint-space line from near HOME, (n_frames, 7) at 15 Hz."""
    direction = rng.normal(size=7)
    direction /= np.linalg.norm(direction)
    return HOME + rng.normal(0.0, 0.1, 7) + speed * np.arange(n_frames)[:, None] / FS * direction


def test_gaussian_fit_recovers_mean_and_covariance() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4))
    Sigma = A @ A.T + 0.5 * np.eye(4)
    z = rng.multivariate_normal([1.0, -2.0, 0.0, 3.0], Sigma, size=20000)
    g = LatentGaussian.fit(z, ridge=0.0)
    np.testing.assert_allclose(g.mu, [1.0, -2.0, 0.0, 3.0], atol=0.05)
    np.testing.assert_allclose(g.Sigma, Sigma, atol=0.1)
    np.testing.assert_allclose(g.precision @ g.Sigma, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(g.chol @ g.chol.T, g.Sigma, atol=1e-12)
    assert g.mahalanobis_sq(g.mu) == pytest.approx(0.0)
    assert np.mean(g.mahalanobis_sq(z)) == pytest.approx(4.0, rel=0.05)  # chi^2 with 4 dof
    ridged = LatentGaussian.fit(z, ridge=1e-2)
    np.testing.assert_allclose(np.diag(ridged.Sigma - g.Sigma), 1e-2 * np.trace(g.Sigma) / 4)
    back = LatentGaussian.from_dict(g.to_dict())
    np.testing.assert_array_equal(back.Sigma, g.Sigma)
    with pytest.raises(InputError, match="positive definite"):
        LatentGaussian(mu=np.zeros(2), Sigma=np.array([[1.0, 2.0], [2.0, 1.0]]))


def test_c_traj_gradcheck_in_q_and_t() -> None:
    cost = _random_cost(0)
    rng = np.random.default_rng(1)
    B, T = 2, 6
    t = np.concatenate([np.zeros((B, 1)), np.sort(rng.uniform(0.05, 0.6, (B, T - 2)), axis=1)], axis=1)
    t = np.concatenate([t, [[0.71], [0.66]]], axis=1)  # durations away from multiples of 1/15 s
    q_t = torch.tensor(HOME + 0.3 * rng.normal(size=(B, T, 7)), dtype=torch.float64, requires_grad=True)
    t_t = torch.tensor(t, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cost.c_traj, (q_t, t_t), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_resampled_entry_matches_timed_entry_on_the_15hz_grid() -> None:
    cost = _random_cost(2)
    rng = np.random.default_rng(2)
    q = torch.tensor(HOME + 0.2 * rng.normal(size=(3, 20, 7)))
    t = torch.arange(20, dtype=torch.float64) / FS
    torch.testing.assert_close(cost.c_traj(q, t), cost.c_traj_resampled(q))
    # Slower timing of the same path (45 waypoints/s -> resampled) changes the cost.
    assert not torch.allclose(cost.c_traj(q, 2 * t), cost.c_traj(q, t))


def test_batched_candidates_equal_one_at_a_time() -> None:
    """16 candidates of different durations, scored at once as the retimer does."""
    cost = _random_cost(3)
    rng = np.random.default_rng(3)
    q = torch.tensor(HOME + np.cumsum(0.05 * rng.normal(size=(16, 30, 7)), axis=1))
    durations = torch.tensor(rng.uniform(2.0, 6.0, 16))
    t = torch.linspace(0.0, 1.0, 30, dtype=torch.float64)[None, :] * durations[:, None]  # (16, 30)
    batched = cost.c_traj(q, t)
    assert batched.shape == (16,)
    for b in range(16):
        torch.testing.assert_close(batched[b : b + 1], cost.c_traj(q[b : b + 1], t[b : b + 1]))


def test_cost_module_keeps_the_encoder_frozen() -> None:
    cost = _random_cost(4, dtype=torch.float32).train()
    assert not cost.encoder.training
    assert all(not p.requires_grad for p in cost.encoder.parameters())
    q = torch.tensor(HOME + np.zeros((1, 10, 7)), dtype=torch.float32) + 0.01 * torch.randn(1, 10, 7)
    q.requires_grad_(True)
    t = (torch.arange(10) / 10.0)[None]
    cost(q, t).sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    with pytest.raises(InputError, match="d = 8"):
        TrajectoryCost(TrajectoryEncoder(EncoderArchConfig(latent_dim=16)), _stats(), _gaussian(8))


def _stats() -> ChannelStats:
    return ChannelStats(mean=np.zeros(28), std=np.ones(28))


def _gaussian(d: int) -> LatentGaussian:
    return LatentGaussian(mu=np.zeros(d), Sigma=np.eye(d))


# ---------------------------------------------------------------- a tiny trained model


@pytest.fixture(scope="module")
def trained() -> tuple[TrajectoryCost, dict[str, float], list[np.ndarray]]:
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rng = np.random.default_rng(10)
        episodes = [minjerk_episode(rng, (90, 180)) for _ in range(60)]
        cfg = EncoderTrainConfig(
            epochs=2, steps_per_epoch=10, batch_size=24, lr=3e-3, beta_warmup_epochs=1, crops_per_episode=2,
            max_window=96, seed=1,
        )  # fmt: skip
        result = train_encoder(episodes, cfg, held_out_fraction=0.25, progress=False)
        latent_cfg = LatentConfig(segments_per_episode=4, percentile_segments_per_episode=6)
        cost, percentiles = fit_trajectory_cost(result, episodes, latent_cfg)
    finally:
        torch.set_num_threads(n)
    held = [episodes[i] for i in result.heldout_episodes]
    return cost, percentiles, held


def test_percentiles_are_ordered_and_fit_is_deterministic(
    trained: tuple[TrajectoryCost, dict[str, float], list[np.ndarray]],
) -> None:
    cost, percentiles, held = trained
    assert set(percentiles) == {"p50", "p90", "p99"}
    assert 0 < percentiles["p50"] <= percentiles["p90"] <= percentiles["p99"]
    cfg = LatentConfig(segments_per_episode=4, percentile_segments_per_episode=6)
    assert c_traj_percentiles(cost, held, cfg) == percentiles
    a = fit_latent(cost.encoder, _stats(), held, cfg)
    b = fit_latent(cost.encoder, _stats(), held, cfg)
    np.testing.assert_array_equal(a.Sigma, b.Sigma)
    assert a.n_samples == len(held) * (4 + 1 + 6)


def test_c_traj_separates_reference_motion_from_constant_velocity_lines(
    trained: tuple[TrajectoryCost, dict[str, float], list[np.ndarray]],
) -> None:
    """Loose: the model is tiny (20 steps); the bundle's test checks a properly trained one."""
    cost, percentiles, held = trained
    rng = np.random.default_rng(7)
    segments = [ep[s : s + 75] for ep in held for s in (0, len(ep) - 75)]
    lines = [_line(75, speed, rng) for speed in (0.3, 0.6, 1.0) for _ in range(4)]
    with torch.no_grad():
        c_ref = cost.c_traj_resampled(torch.tensor(np.stack(segments))).numpy()
        c_line = cost.c_traj_resampled(torch.tensor(np.stack(lines))).numpy()
    assert np.mean(c_ref < percentiles["p99"]) >= 0.8
    assert np.median(c_line) > np.median(c_ref)
    assert np.median(c_line) > percentiles["p90"]
