"""Encoder features [q | v | a | j]: central differences, masks, linearity, standardisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.trajectory import (
    ChannelStats,
    feature_operator,
    joint_features,
    joint_features_np,
)


def test_numpy_features_are_repeated_numpy_gradient(rng: np.random.Generator) -> None:
    q = rng.normal(size=(20, 7))
    f = joint_features_np(q, fs=15.0)
    v = np.gradient(q, 1 / 15, axis=0, edge_order=2)
    a = np.gradient(v, 1 / 15, axis=0, edge_order=2)
    j = np.gradient(a, 1 / 15, axis=0, edge_order=2)
    np.testing.assert_allclose(f, np.concatenate([q, v, a, j], axis=1), rtol=1e-12, atol=1e-9)


def test_cubic_has_exact_derivatives_in_the_interior() -> None:
    # Central differences are exact for quadratics; for a cubic the first derivative's error is
    # h^2 / 6 * q''' = h^2 here, and D^3 of a cubic is exact (6) away from the ends.
    t = np.arange(30) / 15
    q = np.repeat((t**3)[:, None], 7, axis=1)
    f = joint_features_np(q)
    np.testing.assert_allclose(f[1:-1, 7], 3 * t[1:-1] ** 2 + (1 / 15) ** 2, atol=1e-10)
    np.testing.assert_allclose(f[5:-5, 21], 6.0, atol=1e-8)


def test_torch_respects_each_rows_length(rng: np.random.Generator) -> None:
    q = torch.tensor(rng.normal(size=(4, 12, 7)))
    lengths = torch.tensor([12, 7, 2, 1])
    mask = torch.arange(12)[None, :] < lengths[:, None]
    f = joint_features(q, mask, fs=15.0)
    assert f.shape == (4, 12, 28)
    for b, L in enumerate(lengths.tolist()):
        np.testing.assert_allclose(f[b, :L].numpy(), joint_features_np(q[b, :L].numpy()), atol=1e-9)
        assert float(f[b, L:].abs().max() if L < 12 else 0.0) == 0.0
    # Two frames: first-order difference at both; one frame: zero derivatives.
    np.testing.assert_allclose(
        f[2, :2, 7:14].numpy(), np.repeat(((q[2, 1] - q[2, 0]) * 15)[None].numpy(), 2, 0)
    )
    assert float(f[3, 0, 7:].abs().max()) == 0.0


def test_features_are_affine_with_the_precomputed_jacobian(rng: np.random.Generator) -> None:
    n = 9
    q0 = torch.tensor(rng.normal(size=(1, n, 7)))
    q1 = torch.tensor(rng.normal(size=(1, n, 7)))
    # Vector-Jacobian products with random cotangents are the same at two different points.
    u = torch.tensor(rng.normal(size=(1, n, 28)))
    grads = []
    for x in (q0, q1):
        x = x.clone().requires_grad_(True)
        (g,) = torch.autograd.grad((joint_features(x) * u).sum(), x)
        grads.append(g)
    torch.testing.assert_close(grads[0], grads[1])
    lam = 0.3
    torch.testing.assert_close(
        joint_features(lam * q0 + (1 - lam) * q1), lam * joint_features(q0) + (1 - lam) * joint_features(q1)
    )
    op = feature_operator(n)  # (4, n, n)
    blocks = np.einsum("bik,kj->bij", op, q0[0].numpy())  # (4, n, 7)
    np.testing.assert_allclose(np.concatenate(list(blocks), axis=1), joint_features(q0)[0].numpy(), atol=1e-8)


def test_channel_stats_fit_standardise_roundtrip(rng: np.random.Generator) -> None:
    feats = [rng.normal(loc=3.0, scale=2.0, size=(n, 28)) for n in (50, 80, 7)]
    feats[0][:, 5] = 1.0
    feats[1][:, 5] = 1.0
    feats[2][:, 5] = 1.0  # a constant channel: std floored, not zero
    stats = ChannelStats.fit(feats)
    pooled = np.concatenate(feats)
    np.testing.assert_allclose(stats.mean, pooled.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(np.delete(stats.std, 5), np.delete(pooled.std(axis=0), 5), rtol=1e-10)
    assert stats.std[5] == pytest.approx(1e-6)
    z = stats.standardise(pooled)
    np.testing.assert_allclose(np.delete(z.mean(0), 5), 0, atol=1e-10)
    zt = stats.standardise(torch.tensor(pooled, dtype=torch.float32))
    assert zt.dtype == torch.float32
    np.testing.assert_allclose(zt.numpy(), z, rtol=1e-4, atol=1e-4)
    back = ChannelStats.from_dict(stats.to_dict())
    np.testing.assert_array_equal(back.mean, stats.mean)
    np.testing.assert_array_equal(back.std, stats.std)
    with pytest.raises(InputError, match="features\\[1\\]"):
        ChannelStats.fit([feats[0], np.zeros((3, 27))])


def test_non_prefix_mask_is_rejected() -> None:
    mask = torch.tensor([[True, False, True]])
    with pytest.raises(InputError, match="mask row 0"):
        joint_features(torch.zeros(1, 3, 7), mask)


def test_features_of_resampled_segments_are_differentiable(rng: np.random.Generator) -> None:
    from datafarm.trajectory import resample_uniform

    dt = rng.uniform(0.05, 0.25, size=(2, 6))
    t = torch.tensor(np.cumsum(dt, axis=1) - dt[:, :1], requires_grad=True)
    q = torch.tensor(rng.normal(size=(2, 6, 7)), requires_grad=True)

    def f(q_: torch.Tensor, t_: torch.Tensor) -> torch.Tensor:
        q15, mask = resample_uniform(q_, t_)
        return joint_features(q15, mask)

    assert torch.autograd.gradcheck(f, (q, t), eps=1e-7, atol=1e-5, fast_mode=True)
