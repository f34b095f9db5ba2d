"""TrajectoryEncoder: the paper's architecture, masking and length-agnostic pooling."""

from __future__ import annotations

import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.reference.encoder import (
    EncoderArchConfig,
    MaskedBatchNorm1d,
    TrajectoryEncoder,
    masked_max,
    masked_mean_std,
)


def _padded_batch(
    lengths: list[int], n: int, gen: torch.Generator, garbage: float
) -> tuple[torch.Tensor, ...]:
    """Random (B, 28, n) input whose padded frames hold `garbage`-scaled noise, and its mask."""
    x = torch.randn(len(lengths), 28, n, generator=gen)
    mask = torch.arange(n)[None, :] < torch.tensor(lengths)[:, None]
    x_garbage = torch.where(mask[:, None, :], x, garbage * torch.randn(x.shape, generator=gen))
    return x, x_garbage, mask


def _warm_batchnorm(enc: TrajectoryEncoder, gen: torch.Generator) -> None:
    """A few training-mode passes so the running statistics are not the identity."""
    enc.train()
    with torch.no_grad():
        for _ in range(3):
            enc(1.5 * torch.randn(6, 28, 50, generator=gen) + 0.3)
    enc.eval()


def test_architecture_dimensions_are_the_papers() -> None:
    arch = EncoderArchConfig()
    assert (arch.filterbank_dim, arch.temporal_dim, arch.pooled_dim) == (384, 288, 672)
    enc = TrajectoryEncoder(arch)
    assert [(c.kernel_size[0], c.dilation[0]) for c in enc.fb_convs] == [
        (3, 1),
        (7, 1),
        (15, 1),
        (7, 2),
        (15, 4),
        (15, 8),
    ]
    assert [(c.in_channels, c.out_channels, c.stride[0]) for c in enc.tp_convs] == [
        (28, 64, 2),
        (64, 96, 2),
        (96, 96, 2),
    ]
    out = enc.eval()(torch.randn(3, 28, 45))
    assert out.pooled.shape == (3, 672)
    assert out.mu.shape == out.logvar.shape == (3, 16)
    assert enc.predict_descriptors(out.mu).shape == (3, 113)
    dropouts = [m.p for m in enc.mlp if isinstance(m, torch.nn.Dropout)]
    assert dropouts == [0.3, 0.3]


def test_padding_does_not_change_the_embedding_in_eval_mode() -> None:
    gen = torch.Generator().manual_seed(0)
    enc = TrajectoryEncoder()
    _warm_batchnorm(enc, gen)
    lengths = [20, 37, 64]
    x, x_garbage, mask = _padded_batch(lengths, 80, gen, garbage=1e3)
    batched = enc.embed(x_garbage, mask)
    for b, n in enumerate(lengths):
        alone = enc.embed(x[b : b + 1, :, :n])
        torch.testing.assert_close(batched[b : b + 1], alone, atol=1e-5, rtol=1e-5)


def test_padding_garbage_does_not_reach_training_statistics() -> None:
    """In training mode (dropout off) the masked BatchNorm ignores padded frames entirely."""
    gen = torch.Generator().manual_seed(1)
    enc_a = TrajectoryEncoder(EncoderArchConfig(dropout=0.0)).train()
    enc_b = TrajectoryEncoder(EncoderArchConfig(dropout=0.0)).train()
    enc_b.load_state_dict(enc_a.state_dict())
    x, x_garbage, mask = _padded_batch([30, 12, 55], 60, gen, garbage=1e4)
    torch.testing.assert_close(enc_a.embed(x, mask), enc_b.embed(x_garbage, mask))
    for key, value in enc_a.state_dict().items():
        torch.testing.assert_close(value, enc_b.state_dict()[key], msg=key)


def test_masked_batchnorm_uses_valid_frames_only() -> None:
    gen = torch.Generator().manual_seed(2)
    bn = MaskedBatchNorm1d(4, momentum=1.0).double().train()
    x = torch.randn(2, 4, 10, generator=gen, dtype=torch.float64)
    mask = torch.tensor([[True] * 10, [True] * 6 + [False] * 4])
    x[1, :, 6:] = 1e6
    y = bn(x, mask)
    valid = torch.cat([x[0], x[1, :, :6]], dim=1)  # (4, 16) the valid frames
    expect = (valid - valid.mean(1, keepdim=True)) / torch.sqrt(
        valid.var(1, unbiased=False, keepdim=True) + bn.eps
    )
    torch.testing.assert_close(torch.cat([y[0], y[1, :, :6]], dim=1), expect)
    torch.testing.assert_close(bn.running_mean, valid.mean(1))
    torch.testing.assert_close(bn.running_var, valid.var(1, unbiased=True))


@pytest.mark.parametrize("n", [1, 2, 20, 57, 128, 500])
def test_any_length_gives_a_finite_embedding(n: int) -> None:
    enc = TrajectoryEncoder().eval()
    out = enc(torch.randn(2, 28, n, generator=torch.Generator().manual_seed(n)))
    assert out.mu.shape == (2, 16)
    assert torch.isfinite(out.mu).all() and torch.isfinite(out.logvar).all()


def test_masked_pooling_matches_direct_statistics() -> None:
    x = torch.tensor([[[1.0, 3.0, 5.0, 100.0]]])  # (1, 1, 4), last frame padded
    mask = torch.tensor([[True, True, True, False]])
    mean, std = masked_mean_std(x, mask)
    assert float(mean) == pytest.approx(3.0)
    assert float(std) == pytest.approx((8.0 / 3.0 + 1e-6) ** 0.5)
    assert float(masked_max(x, mask)) == 5.0


def test_bad_masks_and_inputs_are_rejected() -> None:
    enc = TrajectoryEncoder().eval()
    x = torch.randn(2, 28, 5)
    with pytest.raises(InputError, match="row 1 is not a prefix"):
        enc(x, torch.tensor([[True] * 5, [True, False, True, False, False]]))
    with pytest.raises(InputError, match="row 0 has no valid frame"):
        enc(x, torch.tensor([[False] * 5, [True] * 5]))
    with pytest.raises(InputError, match="shape"):
        enc(torch.randn(2, 27, 5))


def test_arch_config_validation_and_round_trip() -> None:
    with pytest.raises(ConfigError, match="temporal_kernel"):
        EncoderArchConfig(temporal_kernel=4)
    with pytest.raises(ConfigError, match="dropout"):
        EncoderArchConfig(dropout=1.0)
    arch = EncoderArchConfig(hidden=64, aux_hidden=32)
    assert EncoderArchConfig.from_dict(arch.to_dict()) == arch
