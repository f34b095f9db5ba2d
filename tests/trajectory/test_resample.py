"""Resampling to F = 15 Hz: sample counts, interpolation, padding, gradients, numpy twin."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.trajectory import resample_episode, resample_uniform


def _random_rows(rng: np.random.Generator, B: int, T: int) -> tuple[torch.Tensor, torch.Tensor]:
    dt = rng.uniform(0.02, 0.3, size=(B, T))
    t = np.cumsum(dt, axis=1) - dt[:, :1] + rng.uniform(0, 2, size=(B, 1))
    q = rng.normal(size=(B, T, 7))
    return torch.tensor(q), torch.tensor(t)


def test_counts_and_sample_times_follow_the_uniform_grid() -> None:
    # Row 0 lasts exactly 1 s: 16 samples (tolerance); row 1 lasts 0.5 s: floor(7.5) + 1 = 8.
    t = torch.tensor([[0.0, 0.25, 1.0], [2.0, 2.1, 2.5]], dtype=torch.float64)
    q = t[..., None].expand(2, 3, 7).clone()  # q = t, so the interpolant equals the sample time
    q_res, mask = resample_uniform(q, t)
    assert q_res.shape == (2, 16, 7)
    assert mask.sum(dim=1).tolist() == [16, 8]
    expected0 = torch.arange(16, dtype=torch.float64) / 15
    torch.testing.assert_close(q_res[0, :, 3], expected0)
    torch.testing.assert_close(q_res[1, :8, 0], 2.0 + torch.arange(8, dtype=torch.float64) / 15)
    # Padding repeats the last valid sample.
    torch.testing.assert_close(q_res[1, 8:, 0], torch.full((8,), 2.0 + 7 / 15, dtype=torch.float64))


def test_duration_exactly_on_the_grid_despite_rounding() -> None:
    # 0.1 * 3 != 0.3 in floating point; 7 frames at 15 Hz must still give 7 samples.
    t = torch.tensor([[0.0, 0.2, 6 / 15]], dtype=torch.float64) * (1 + 1e-13)
    _, mask = resample_uniform(torch.zeros(1, 3, 7, dtype=torch.float64), t)
    assert int(mask.sum()) == 7


def test_padded_input_rows_match_unpadded(rng: np.random.Generator) -> None:
    q, t = _random_rows(rng, 1, 12)
    q_pad = torch.cat([q, q[:, -1:].expand(1, 5, 7)], dim=1)
    t_pad = torch.cat([t, t[:, -1:].expand(1, 5)], dim=1)
    a, ma = resample_uniform(q, t)
    b, mb = resample_uniform(q_pad, t_pad)
    torch.testing.assert_close(a, b)
    assert torch.equal(ma, mb)


def test_matches_numpy_episode_version_and_n_max(rng: np.random.Generator) -> None:
    q, t = _random_rows(rng, 4, 9)
    q_res, mask = resample_uniform(q, t, fs=15.0)
    for b in range(4):
        t_np, x_np = resample_episode(t[b].numpy(), q[b].numpy(), fs=15.0)
        n = len(t_np)
        assert int(mask[b].sum()) == n
        np.testing.assert_allclose(q_res[b, :n].numpy(), x_np, atol=1e-12)
    q_cut, mask_cut = resample_uniform(q, t, n_max=5)
    assert q_cut.shape == (4, 5, 7) and bool(mask_cut.all())
    torch.testing.assert_close(q_cut, q_res[:, :5])


def test_gradients_wrt_positions_and_times(rng: np.random.Generator) -> None:
    q, t = _random_rows(rng, 2, 6)
    q.requires_grad_(True)
    t.requires_grad_(True)

    def f(q_: torch.Tensor, t_: torch.Tensor) -> torch.Tensor:
        out, mask = resample_uniform(q_, t_, fs=15.0)
        return out * mask[..., None]

    assert torch.autograd.gradcheck(f, (q, t), eps=1e-7, atol=1e-6)
    # The times really matter: moving an interior waypoint time changes the samples.
    out, _ = resample_uniform(q, t)
    (g_t,) = torch.autograd.grad(out.sum(), t)
    assert g_t[:, 1:-1].abs().sum() > 0


def test_invalid_inputs_raise() -> None:
    q = torch.zeros(2, 4, 7)
    t = torch.tensor([[0.0, 0.1, 0.2, 0.3], [0.0, 0.2, 0.1, 0.3]])
    with pytest.raises(InputError, match="row 1"):
        resample_uniform(q, t)
    with pytest.raises(InputError, match=r"\(B, T, 7\)"):
        resample_uniform(torch.zeros(2, 4, 6), t)
    with pytest.raises(InputError, match="strictly increasing"):
        resample_episode(np.array([0.0, 0.1, 0.1]), np.zeros((3, 7)))
