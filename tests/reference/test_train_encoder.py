"""Encoder training: crops, loss terms, config, and a tiny seeded training run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.reference.train_encoder import (
    CropSpec,
    DescriptorNorm,
    EncoderTrainConfig,
    TrainResult,
    beta_at,
    free_bits_kl,
    kl_per_dim,
    sample_crops,
    sample_segments,
    train_encoder,
)
from datafarm.robot import HOME
from datafarm.trajectory.descriptors import BAND_AND_SPECTRAL, DESCRIPTOR_GROUPS, DESCRIPTOR_NAMES

FS = 15.0


def minjerk_episode(rng: np.random.Generator, n_frames: tuple[int, int] = (60, 150)) -> np.ndarray:
    """Overlapping minimum-jerk submovements from the reset posture, 15 Hz, (T, 7)."""
    T = int(rng.integers(*n_frames))
    t = np.arange(T) / FS
    q = np.tile(HOME, (T, 1))
    onset = 0.0
    while onset < t[-1]:
        duration = rng.uniform(0.6, 1.6)
        u = np.clip((t - onset) / duration, 0.0, 1.0)[:, None]
        q = q + rng.normal(0.0, 0.25, 7) * (10 * u**3 - 15 * u**4 + 6 * u**5)
        onset += duration * rng.uniform(0.4, 1.0)
    return q + rng.normal(0.0, 2e-4, q.shape)


def linear_episode(rng: np.random.Generator, n_frames: tuple[int, int] = (60, 150)) -> np.ndarray:
    """Piecewise-linear, constant-velocity joint motion through 5 random knots, 15 Hz, (T, 7)."""
    T = int(rng.integers(*n_frames))
    knots = np.concatenate([[0], np.sort(rng.choice(np.arange(1, T - 1), 3, replace=False)), [T - 1]])
    q_knots = HOME + np.cumsum(rng.normal(0.0, 0.3, (5, 7)), axis=0)
    return np.stack([np.interp(np.arange(T), knots, q_knots[:, j]) for j in range(7)], axis=1)


def mixed_corpus(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [minjerk_episode(rng) if i % 2 == 0 else linear_episode(rng) for i in range(n)]


# A tiny schedule (seconds on a CPU); the paper's 60 x 800 steps are for a real corpus.
TINY = EncoderTrainConfig(
    epochs=3,
    steps_per_epoch=8,
    batch_size=24,
    lr=3e-3,
    beta_warmup_epochs=1,
    crops_per_episode=2,
    max_window=64,
    seed=3,
)


@pytest.fixture(scope="module")
def tiny_run() -> tuple[TrainResult, TrainResult]:
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        episodes = mixed_corpus(60, seed=0)
        first = train_encoder(episodes, TINY, held_out_fraction=0.2, progress=False)
        second = train_encoder(episodes, TINY, held_out_fraction=0.2, progress=False)
    finally:
        torch.set_num_threads(n)
    return first, second


def test_paper_schedule_is_the_default() -> None:
    c = EncoderTrainConfig()
    assert (c.beta, c.beta_warmup_epochs, c.free_bits) == (0.005, 10, 0.10)
    assert (c.lr, c.weight_decay, c.batch_size, c.epochs, c.steps_per_epoch, c.grad_clip) == (
        7e-4,
        1e-4,
        128,
        60,
        800,
        5.0,
    )
    assert (c.crops_per_episode, c.crop_min_frac, c.crop_max_frac) == (6, 0.4, 1.0)
    assert (c.input_noise, c.max_window, c.band_spectral_weight) == (0.10, 384, 4.0)
    assert (c.arch.latent_dim, c.arch.n_descriptors, c.arch.dropout) == (16, 113, 0.3)
    demo = EncoderTrainConfig.demo(seed=5)
    assert demo.seed == 5 and demo.epochs * demo.steps_per_epoch < c.epochs * c.steps_per_epoch
    assert demo.beta == c.beta and demo.free_bits == c.free_bits
    assert EncoderTrainConfig.from_dict(demo.to_dict()) == demo


@pytest.mark.parametrize(
    "field, value",
    [("epochs", 0), ("lr", 0.0), ("beta", -1.0), ("crop_min_frac", 0.0), ("crop_max_frac", 1.5)],
)
def test_bad_config_values_raise(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=field):
        EncoderTrainConfig(**{field: value})  # type: ignore[arg-type]


def test_crops_are_inside_their_episodes_and_follow_the_length_law() -> None:
    rng = np.random.default_rng(0)
    lengths = np.array([40, 100, 500, 1000])
    spec = CropSpec(crops_per_episode=6, max_window=384)
    w = sample_crops(lengths, spec, rng)
    assert w.shape == (4 * 7, 3)
    ep, start, L = w.T
    assert np.array_equal(ep[:4], np.arange(4))
    assert np.all(start >= 0) and np.all(start + L <= lengths[ep])
    assert np.all(L <= 384)
    short = lengths[ep] <= 384
    frac = L[4:][short[4:]] / lengths[ep[4:]][short[4:]]
    assert np.all(frac >= 0.4 - 1 / 40) and np.all(frac <= 1.0)
    assert np.array_equal(L[:4], [40, 100, 384, 384])  # full episodes, long ones windowed
    again = sample_crops(lengths, spec, np.random.default_rng(0))
    assert np.array_equal(w, again)


def test_segments_have_planner_length() -> None:
    w = sample_segments(np.array([200, 70, 30]), 50, 50, 95, np.random.default_rng(1))
    ep, start, L = w.T
    assert np.all((L >= 50) & (L <= 95) | (ep == 2) & (L == 30))
    assert np.all(start + L <= np.array([200, 70, 30])[ep]) and np.all(start >= 0)


def test_kl_and_free_bits_on_hand_made_inputs() -> None:
    mu = torch.tensor([[1.0, 0.1, 0.0], [1.0, -0.1, 0.0]], requires_grad=True)
    logvar = torch.zeros(2, 3, requires_grad=True)
    kl = kl_per_dim(mu, logvar)
    torch.testing.assert_close(kl, torch.tensor([[0.5, 0.005, 0.0], [0.5, 0.005, 0.0]]))
    total = free_bits_kl(mu, logvar, free_bits=0.10)
    assert float(total.detach()) == pytest.approx(0.5 + 0.10 + 0.10)  # dims 2, 3 sit at the floor
    total.backward()
    assert mu.grad is not None
    torch.testing.assert_close(mu.grad[:, 1:], torch.zeros(2, 2))  # below the floor: no gradient
    torch.testing.assert_close(mu.grad[:, 0], torch.tensor([0.5, 0.5]))  # d/dmu mean(mu^2 / 2)
    assert float(free_bits_kl(mu, logvar, free_bits=0.0).detach()) == pytest.approx(0.505)


def test_beta_warms_up_linearly_over_epochs() -> None:
    c = EncoderTrainConfig(epochs=4, steps_per_epoch=10, beta=0.01, beta_warmup_epochs=2)
    assert beta_at(0, c) == pytest.approx(0.01 / 20)
    assert beta_at(9, c) == pytest.approx(0.005)
    assert beta_at(19, c) == pytest.approx(0.01) and beta_at(35, c) == pytest.approx(0.01)
    assert beta_at(0, EncoderTrainConfig(beta_warmup_epochs=0)) == 0.005


def test_descriptor_norm_weights_band_and_spectral_4x() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(3.0, 2.0, (500, 113))
    f[:, 0] = 7.0  # a constant descriptor keeps scale 1
    norm = DescriptorNorm.fit(f, band_spectral_weight=4.0)
    weighted = {DESCRIPTOR_NAMES[i] for i in np.nonzero(norm.weight == 4.0)[0]}
    assert weighted == set(BAND_AND_SPECTRAL) and np.all(norm.weight[norm.weight != 4.0] == 1.0)
    z = norm.normalise(f)
    np.testing.assert_allclose(z[:, 1:].mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(z[:, 1:].std(0), 1.0, atol=1e-12)
    assert norm.scale[0] == 1.0 and np.all(z[:, 0] == 0.0)
    back = DescriptorNorm.from_dict(norm.to_dict())
    np.testing.assert_array_equal(back.scale, norm.scale)


def test_bad_episodes_are_named() -> None:
    rng = np.random.default_rng(0)
    good = [minjerk_episode(rng) for _ in range(3)]
    with pytest.raises(InputError, match="episode 1 must have shape"):
        train_encoder([good[0], good[1][:, :6], good[2]], TINY, progress=False)
    bad = good[2].copy()
    bad[5, 3] = np.nan
    with pytest.raises(InputError, match="episode 2 has non-finite"):
        train_encoder([good[0], good[1], bad], TINY, progress=False)
    with pytest.raises(ConfigError, match="held_out_fraction"):
        train_encoder(good, TINY, held_out_fraction=0.0, progress=False)


def test_tiny_training_decreases_the_loss(tiny_run: tuple[TrainResult, TrainResult]) -> None:
    result = tiny_run[0]
    h = result.history
    assert len(h) == TINY.epochs
    assert h[-1].train_aux < 0.9 * h[0].train_aux
    assert min(r.heldout_loss for r in h) < h[0].heldout_loss
    assert result.best_epoch == int(np.argmin([r.heldout_loss for r in h]))
    assert h[-1].lr < h[0].lr  # cosine annealing
    assert set(result.heldout_r2) == {*DESCRIPTOR_GROUPS, "all"}
    assert result.heldout_r2["all"] > 0.0  # better than predicting the held-out mean
    assert len(result.train_episodes) == 48 and len(result.heldout_episodes) == 12


def test_training_is_bit_identical_under_a_seed(tiny_run: tuple[TrainResult, TrainResult]) -> None:
    first, second = tiny_run
    assert first.history[-1].train_loss == second.history[-1].train_loss
    assert [r.heldout_loss for r in first.history] == [r.heldout_loss for r in second.history]
    for key, value in first.encoder_state.items():
        assert torch.equal(value, second.encoder_state[key]), key
    np.testing.assert_array_equal(first.channel_stats.mean, second.channel_stats.mean)
    enc = first.build_encoder()
    assert not enc.training
