"""The Fisher term, the separation figures and the jittered negatives on hand-made data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.reference.discriminant import (
    add_reference_residual,
    fisher_ratio,
    high_frequency_residual,
    probe_accuracy,
    scatter_traces,
    silhouette_two_class,
)
from datafarm.reference.train_encoder import EncoderTrainConfig


def _two_blobs(gap: float, n: int = 40, d: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(2 * n, d, generator=g, dtype=torch.float64)
    z[n:, 0] += gap
    return z, torch.arange(2 * n) >= n


def test_scatter_traces_match_hand_computation() -> None:
    # class 0 at (0, 0), (2, 0); class 1 at (10, 0), (10, 2): means (1, 0), (10, 1), m = (5.5, 0.5)
    z = torch.tensor([[0.0, 0.0], [2.0, 0.0], [10.0, 0.0], [10.0, 2.0]], dtype=torch.float64)
    neg = torch.tensor([False, False, True, True])
    within, between = scatter_traces(z, neg)
    assert float(within) == pytest.approx((1 + 1 + 1 + 1) / 4)
    assert float(between) == pytest.approx(2 * ((4.5**2 + 0.5**2) + (4.5**2 + 0.5**2)) / 4)


def test_fisher_ratio_small_when_separated_large_when_overlapping() -> None:
    far = float(fisher_ratio(*_two_blobs(20.0)))
    near = float(fisher_ratio(*_two_blobs(0.0)))
    assert far < 0.06  # tr(S_w) ~ d = 4, tr(S_b) = gap^2 / 4 = 100
    assert near > 10.0  # the class means differ by noise only
    # a global scaling of the latent leaves it unchanged
    z, neg = _two_blobs(3.0)
    assert float(fisher_ratio(7.0 * z, neg)) == pytest.approx(float(fisher_ratio(z, neg)), rel=1e-5)


def test_fisher_gradient_pulls_classes_apart() -> None:
    z, neg = _two_blobs(1.0)
    z.requires_grad_(True)
    fisher_ratio(z, neg).backward()
    assert z.grad is not None
    # descending the gradient moves the negatives' mean further along +x, the reference's along -x
    step = -z.grad[:, 0]
    assert float(step[neg].mean()) > 0 > float(step[~neg].mean())
    z2 = (z - 0.5 * z.grad).detach()
    assert float(fisher_ratio(z2, neg)) < float(fisher_ratio(z.detach(), neg))


def test_fisher_ratio_gradcheck() -> None:
    z, neg = _two_blobs(1.0, n=5, d=3)
    z.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: fisher_ratio(x, neg), (z,))


def test_silhouette_and_probe() -> None:
    z, neg = _two_blobs(20.0)
    assert silhouette_two_class(z.numpy(), neg.numpy()) > 0.8
    assert probe_accuracy(z.numpy(), neg.numpy()) == 1.0
    z0, neg0 = _two_blobs(0.0, n=200)
    assert abs(silhouette_two_class(z0.numpy(), neg0.numpy())) < 0.05
    assert 0.35 < probe_accuracy(z0.numpy(), neg0.numpy()) < 0.65
    with pytest.raises(InputError):
        silhouette_two_class(z.numpy(), np.zeros(len(z), bool))


def test_high_frequency_residual() -> None:
    t = np.arange(300) / 15.0
    ramp = np.repeat(t[:, None], 7, axis=1)  # a line has no residual away from the ends
    assert np.abs(high_frequency_residual(ramp, 5)[3:-3]).max() < 1e-12
    # a 7 Hz wiggle (near Nyquist) survives a 5-frame average almost whole; a 0.2 Hz one does not
    fast = np.repeat(np.sin(2 * np.pi * 7.0 * t)[:, None], 7, axis=1)
    slow = np.repeat(np.sin(2 * np.pi * 0.2 * t)[:, None], 7, axis=1)
    assert np.std(high_frequency_residual(fast, 5)) > 0.8 * np.std(fast)
    assert np.std(high_frequency_residual(slow, 5)) < 0.02 * np.std(slow)
    rng = np.random.default_rng(0)
    ref = [rng.normal(size=(40, 7)).cumsum(axis=0)]
    out = add_reference_residual(ramp, ref, 5, rng)  # the reference is shorter: tiled
    assert out.shape == ramp.shape and np.abs(out - ramp).max() > 0


def test_config_checks_the_negative_fields() -> None:
    assert EncoderTrainConfig().fisher_weight == 1.0
    assert EncoderTrainConfig().crops_per_negative == 16
    assert EncoderTrainConfig().negative_share == 0.5
    for bad in ({"fisher_weight": -1.0}, {"negative_share": 1.0}, {"crops_per_negative": -1}):
        with pytest.raises(ConfigError):
            EncoderTrainConfig(**bad)  # type: ignore[arg-type]
