"""The trajectory encoder E_phi (paper, appendix "Encoder architecture").

Input: a standardised trajectory ``x`` of shape (B, 28, n) — the channels [q | v | a | j] at
F = 15 Hz — and a padding mask (B, n), True on valid frames. Valid frames must form a prefix
of each row (right padding), which is how batches of variable-length segments are built.

Two branches read the same input:

- a *filterbank* of 6 parallel ``Conv1d(28 -> 32)`` with (kernel, dilation) =
  (3,1), (7,1), (15,1), (7,2), (15,4), (15,8), 'same' padding, each followed by BatchNorm; the
  absolute activations are pooled over time by their masked mean and masked std -> 6*32*2 = 384;
- a *temporal* branch of 3 strided ``Conv1d`` (28 -> 64 -> 96 -> 96, stride 2 each), each
  followed by BatchNorm and GELU, pooled by masked mean, std and max -> 96*3 = 288.

The 672 pooled features go through an MLP of 2 blocks (Linear, LayerNorm, GELU, Dropout 0.3)
and a Linear layer to the latent mean mu and log-variance log sigma^2 (d = 16). An auxiliary
head (Linear, GELU, Linear) predicts the 113 motion descriptors from a latent sample; it is
used in training only. Planning uses the deterministic embedding ``mu`` (`embed`).

Masking, and why padding cannot change an embedding (in eval mode):

- padded positions of every convolution input are set to zero, which is exactly what the
  zero 'same' padding of an unpadded sequence reads beyond its end, so every valid output
  position sees the same numbers with or without padding;
- the strided branch keeps the valid prefix ``ceil(n / 2)`` after each layer (mask[:, ::2]),
  which are exactly the output positions of the unpadded sequence;
- BatchNorm uses *masked* statistics in training (`MaskedBatchNorm1d`: mean and variance over
  valid (row, time) positions only), so padded frames contaminate neither the batch
  normalisation nor the running statistics; in eval mode it is the usual per-channel affine map;
- pooling (mean, std, max) runs over valid positions only.

Eval mode computes the same function faster (`TrajectoryEncoder._pooled_eval`; the frozen
encoder runs forward and backward in every iteration of the alignment operators): each
BatchNorm is folded into the convolution before it (both are affine per channel; the folded
weights are kept while the encoder is frozen), activations stay time-major (B, n, C) so that
every convolution runs as a channels-last ``conv2d`` (oneDNN's fast path, about twice as fast
as ``conv1d`` on (B, C, n) for these shapes), and the filterbank's |.|-mean-std pooling has a
hand-written backward (`MaskedAbsMeanStd`). It equals the layer-by-layer path up to float
rounding (1e-16 in float64; in float32 about 1e-5 relative on c_traj, the size of the
differences the layer-by-layer path already has between batch sizes or paddings); training
mode keeps the layer-by-layer path. (Folding also keeps BatchNorm off channels-last tensors:
with torch 2.13 on CPU, eval-mode ``batch_norm`` on (B, C, 1, n) channels-last activations,
followed by a permute to time-major, gave right values but wrong input gradients.)
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from datafarm.errors import ConfigError, InputError
from datafarm.rates import F_HZ
from datafarm.trajectory.features import joint_features

N_CHANNELS = 28
LATENT_DIM = 16
N_DESCRIPTORS = 113
FILTERBANK = ((3, 1), (7, 1), (15, 1), (7, 2), (15, 4), (15, 8))
TEMPORAL_CHANNELS = (64, 96, 96)
# Added to variances before the square root, so that std pooling of a constant (or one-frame)
# signal has a finite gradient.
STD_EPS = 1e-6


@dataclass(frozen=True)
class EncoderArchConfig:
    """Architecture of `TrajectoryEncoder`; the defaults are the paper's.

    ``hidden`` (MLP width), ``aux_hidden`` (auxiliary-head width) and ``temporal_kernel`` are not
    given in the paper; they are this implementation's choices.
    """

    in_channels: int = N_CHANNELS
    filterbank: tuple[tuple[int, int], ...] = field(default=FILTERBANK)
    filterbank_channels: int = 32
    temporal_channels: tuple[int, ...] = field(default=TEMPORAL_CHANNELS)
    temporal_kernel: int = 5
    hidden: int = 256
    n_blocks: int = 2
    dropout: float = 0.3
    latent_dim: int = LATENT_DIM
    aux_hidden: int = 256
    n_descriptors: int = N_DESCRIPTORS

    def __post_init__(self) -> None:
        for name in ("in_channels", "filterbank_channels", "hidden", "n_blocks", "latent_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(f"EncoderArchConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.aux_hidden < 1 or self.n_descriptors < 1:
            raise ConfigError("EncoderArchConfig.aux_hidden and n_descriptors must be >= 1")
        if not self.filterbank or any(k < 1 or d < 1 for k, d in self.filterbank):
            raise ConfigError(
                f"EncoderArchConfig.filterbank needs (kernel, dilation) >= 1: {self.filterbank}"
            )
        if not self.temporal_channels or min(self.temporal_channels) < 1:
            raise ConfigError(f"EncoderArchConfig.temporal_channels invalid: {self.temporal_channels}")
        if self.temporal_kernel < 1 or self.temporal_kernel % 2 == 0:
            raise ConfigError(f"EncoderArchConfig.temporal_kernel must be odd, got {self.temporal_kernel}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"EncoderArchConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def filterbank_dim(self) -> int:
        """Width of the pooled filterbank summary (384 for the paper's architecture)."""
        return len(self.filterbank) * self.filterbank_channels * 2

    @property
    def temporal_dim(self) -> int:
        """Width of the pooled temporal summary (288 for the paper's architecture)."""
        return self.temporal_channels[-1] * 3

    @property
    def pooled_dim(self) -> int:
        """Width of the concatenated summary (672 for the paper's architecture)."""
        return self.filterbank_dim + self.temporal_dim

    def to_dict(self) -> dict[str, Any]:
        return {
            "in_channels": self.in_channels,
            "filterbank": [list(kd) for kd in self.filterbank],
            "filterbank_channels": self.filterbank_channels,
            "temporal_channels": list(self.temporal_channels),
            "temporal_kernel": self.temporal_kernel,
            "hidden": self.hidden,
            "n_blocks": self.n_blocks,
            "dropout": self.dropout,
            "latent_dim": self.latent_dim,
            "aux_hidden": self.aux_hidden,
            "n_descriptors": self.n_descriptors,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EncoderArchConfig:
        kw = dict(d)
        kw["filterbank"] = tuple((int(k), int(dl)) for k, dl in kw["filterbank"])
        kw["temporal_channels"] = tuple(int(c) for c in kw["temporal_channels"])
        return cls(**kw)


# ---------------------------------------------------------------- masked primitives


def check_prefix_mask(mask: Tensor, n: int) -> None:
    """Raise InputError unless mask (B, n) is boolean, right-padded and non-empty per row."""
    if mask.dtype != torch.bool or mask.ndim != 2 or mask.shape[1] != n:
        raise InputError(
            f"mask must be a bool tensor of shape (B, {n}), got {mask.dtype} {tuple(mask.shape)}"
        )
    lengths = mask.sum(dim=1)  # (B,)
    empty = torch.nonzero(lengths == 0)
    if empty.numel():
        raise InputError(f"mask row {int(empty[0, 0])} has no valid frame")
    prefix = torch.arange(n, device=mask.device)[None, :] < lengths[:, None]
    bad = torch.nonzero((prefix != mask).any(dim=1))
    if bad.numel():
        raise InputError(f"mask row {int(bad[0, 0])} is not a prefix (valid frames must come first)")


def masked_mean_std(x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and std over time of x (B, C, n) at valid positions of mask (B, n) -> (B, C) each."""
    m = mask[:, None, :].to(x.dtype)  # (B, 1, n)
    count = m.sum(dim=2)  # (B, 1)
    mean = (x * m).sum(dim=2) / count  # (B, C)
    var = (((x - mean[..., None]) * m) ** 2).sum(dim=2) / count
    return mean, torch.sqrt(var + STD_EPS)


def masked_mean_std_time_major(x: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """`masked_mean_std` of time-major x (B, n, C) with valid (B, n, 1) in x's dtype (1 = valid)."""
    count = valid.sum(dim=1)  # (B, 1)
    mean = (x * valid).sum(dim=1) / count  # (B, C)
    var = (((x - mean[:, None, :]) * valid) ** 2).sum(dim=1) / count
    return mean, torch.sqrt(var + STD_EPS)


class MaskedAbsMeanStd(torch.autograd.Function):
    """`masked_mean_std_time_major` of |y| with a hand-written backward (fewer passes over y).

    forward(y (B, n, C), valid (B, n, 1) in y's dtype) -> mean, std (B, C). The gradient is
    d mean / d|y| = valid / count and d std / d|y| = valid (|y| - mean) / (count std), times
    sign(y); valid gets no gradient.
    """

    @staticmethod
    def forward(ctx: Any, y: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        a = y.abs()
        count = valid.sum(dim=1)  # (B, 1)
        mean = torch.bmm(valid.transpose(1, 2), a)[:, 0] / count  # (B, C)
        d = (a - mean[:, None, :]).mul_(valid)  # (B, n, C), 0 at padded frames
        std = torch.sqrt(d.square().sum(dim=1) / count + STD_EPS)
        ctx.save_for_backward(y, valid, d, count, std)
        return mean, std

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g_mean: Tensor | None, g_std: Tensor | None) -> tuple[Tensor, None]:
        y, valid, d, count, std = ctx.saved_tensors
        g = torch.zeros_like(d) if g_std is None else d * (g_std / (count * std))[:, None, :]
        if g_mean is not None:
            g.addcmul_(valid, (g_mean / count)[:, None, :])
        return g.mul_(torch.sign(y)), None


def masked_max(x: Tensor, mask: Tensor) -> Tensor:
    """Max over time of x (B, C, n) at valid positions of mask (B, n) -> (B, C)."""
    return x.masked_fill(~mask[:, None, :], float("-inf")).amax(dim=2)


class MaskedBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over (B, C, n) whose training statistics use valid positions only.

    torch's BatchNorm1d has no mask argument: its batch statistics would include the padded
    frames, so a sequence's normalisation would depend on how much padding its batch has. Here
    the batch mean and (biased) variance are computed over the valid (row, time) positions, the
    running statistics are updated with the unbiased variance as torch does, and eval mode is
    the ordinary per-channel affine map with the running statistics. State-dict keys are
    those of ``nn.BatchNorm1d``.
    """

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is None or not self.training:
            return super().forward(x)
        m = mask[:, None, :].to(x.dtype)  # (B, 1, n)
        count = m.sum()
        mean = (x * m).sum(dim=(0, 2)) / count  # (C,)
        var = (((x - mean[None, :, None]) * m) ** 2).sum(dim=(0, 2)) / count  # (C,)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                unbiased = var * count / torch.clamp(count - 1, min=1.0)
                mom = 0.1 if self.momentum is None else self.momentum
                self.running_mean.mul_(1 - mom).add_(mom * mean)
                self.running_var.mul_(1 - mom).add_(mom * unbiased)
                assert self.num_batches_tracked is not None
                self.num_batches_tracked.add_(1)
        y = (x - mean[None, :, None]) / torch.sqrt(var[None, :, None] + self.eps)
        if self.affine:
            y = y * self.weight[None, :, None] + self.bias[None, :, None]
        return y


def folded_batchnorm(conv: nn.Module, norm: nn.Module) -> tuple[Tensor, Tensor]:
    """Weight (O, C, 1, k) (channels-last, for `conv_time_major`) and bias (O,) of a Conv1d
    followed by an eval-mode BatchNorm1d."""
    assert isinstance(conv, nn.Conv1d) and isinstance(norm, nn.BatchNorm1d) and conv.bias is not None
    assert norm.running_mean is not None and norm.running_var is not None
    scale = torch.rsqrt(norm.running_var + norm.eps)  # (O,)
    shift = -norm.running_mean * scale
    if norm.affine:
        scale, shift = scale * norm.weight, shift * norm.weight + norm.bias
    weight = (conv.weight * scale[:, None, None]).unsqueeze(2).contiguous(memory_format=torch.channels_last)
    return weight, conv.bias * scale + shift


def conv_time_major(conv: nn.Module, weight: Tensor, bias: Tensor, x: Tensor) -> Tensor:
    """A Conv1d's geometry with weight (O, C, 1, k) and bias (O,) on time-major x (B, n, C) -> (B, n', O).

    Runs as a channels-last conv2d on the (B, C, 1, n) view of x (no copy).
    """
    assert isinstance(conv, nn.Conv1d) and conv.padding_mode == "zeros" and conv.groups == 1
    pad: str | tuple[int, int] = "same" if conv.padding == "same" else (0, int(conv.padding[0]))
    y = nn.functional.conv2d(
        x.transpose(1, 2).unsqueeze(2),  # (B, C, 1, n), channels-last strides
        weight,
        bias,
        stride=(1, conv.stride[0]),
        padding=pad,
        dilation=(1, conv.dilation[0]),
    )  # (B, O, 1, n')
    return y.permute(0, 2, 3, 1).reshape(y.shape[0], y.shape[3], y.shape[1])


# ---------------------------------------------------------------- the encoder


@dataclass(frozen=True)
class EncoderOutput:
    """Encoder outputs: ``mu`` (B, d) deterministic embedding, ``logvar`` (B, d) log sigma^2,
    and ``pooled`` (B, 672) the concatenated branch summaries."""

    mu: Tensor
    logvar: Tensor
    pooled: Tensor


class TrajectoryEncoder(nn.Module):
    """E_phi: standardised (B, 28, n) + mask (B, n) -> Gaussian (mu, log sigma^2) in R^16.

    See the module docstring for the architecture and the masking rules. The auxiliary head
    ``aux_head`` maps a latent (B, 16) to 113 descriptor predictions (training only).
    """

    def __init__(self, arch: EncoderArchConfig | None = None) -> None:
        super().__init__()
        self.arch = arch or EncoderArchConfig()
        a = self.arch
        self.fb_convs = nn.ModuleList(
            nn.Conv1d(a.in_channels, a.filterbank_channels, k, dilation=d, padding="same")
            for k, d in a.filterbank
        )
        self.fb_norms = nn.ModuleList(MaskedBatchNorm1d(a.filterbank_channels) for _ in a.filterbank)
        widths = (a.in_channels, *a.temporal_channels)
        pad = a.temporal_kernel // 2
        self.tp_convs = nn.ModuleList(
            nn.Conv1d(c_in, c_out, a.temporal_kernel, stride=2, padding=pad)
            for c_in, c_out in itertools.pairwise(widths)
        )
        self.tp_norms = nn.ModuleList(MaskedBatchNorm1d(c) for c in a.temporal_channels)
        blocks: list[nn.Module] = []
        width = a.pooled_dim
        for _ in range(a.n_blocks):
            blocks += [nn.Linear(width, a.hidden), nn.LayerNorm(a.hidden), nn.GELU(), nn.Dropout(a.dropout)]
            width = a.hidden
        self.mlp = nn.Sequential(*blocks)
        self.head = nn.Linear(width, 2 * a.latent_dim)
        self.aux_head = nn.Sequential(
            nn.Linear(a.latent_dim, a.aux_hidden), nn.GELU(), nn.Linear(a.aux_hidden, a.n_descriptors)
        )

    def _filterbank(self, x: Tensor, mask: Tensor) -> Tensor:
        """x: (B, C, n) with zeros at padded positions -> (B, 384)."""
        feats = []
        for conv, norm in zip(self.fb_convs, self.fb_norms, strict=True):
            h = norm(conv(x), mask).abs()  # (B, 32, n)
            mean, std = masked_mean_std(h, mask)  # (B, 32) each
            feats += [mean, std]
        return torch.cat(feats, dim=1)

    def _temporal(self, x: Tensor, mask: Tensor) -> Tensor:
        """x: (B, C, n) with zeros at padded positions -> (B, 288)."""
        h, m = x, mask
        for conv, norm in zip(self.tp_convs, self.tp_norms, strict=True):
            h = conv(h)  # (B, C', ceil(n / 2))
            m = m[:, ::2]  # valid prefix ceil(len / 2): the outputs of the unpadded sequence
            assert m.shape[1] == h.shape[2], (m.shape, h.shape)
            h = nn.functional.gelu(norm(h, m)) * m[:, None, :].to(h.dtype)  # zero padding for the next conv
        mean, std = masked_mean_std(h, m)
        return torch.cat([mean, std, masked_max(h, m)], dim=1)

    def _folded_convs(self) -> list[tuple[Tensor, Tensor]]:
        """`folded_batchnorm` of the filterbank then the temporal convolutions. Kept between calls
        while no parameter requires a gradient (a frozen encoder), until a parameter or buffer
        is changed or replaced."""
        pairs = [
            *zip(self.fb_convs, self.fb_norms, strict=True),
            *zip(self.tp_convs, self.tp_norms, strict=True),
        ]
        if any(p.requires_grad for p in self.parameters()):
            return [folded_batchnorm(conv, norm) for conv, norm in pairs]
        key = tuple(
            (t.data_ptr(), t._version, t.dtype, t.device) for t in (*self.parameters(), *self.buffers())
        )
        cache = self.__dict__.get("_folded_cache")
        if cache is None or cache[0] != key:
            with torch.no_grad():
                cache = (key, [folded_batchnorm(conv, norm) for conv, norm in pairs])
            self.__dict__["_folded_cache"] = cache
        return cache[1]

    def _pooled_eval(self, x: Tensor, mask: Tensor) -> Tensor:
        """Eval mode: the 672 pooled features of x (B, C, n), mask (B, n), computed time-major with
        BatchNorm folded into the convolutions (see the module docstring) -> (B, 672)."""
        valid = mask[:, :, None].to(x.dtype)  # (B, n, 1)
        x_t = x.transpose(1, 2) * valid  # (B, n, C); padded frames read as the zero 'same' padding
        folded = self._folded_convs()
        k = len(self.fb_convs)
        feats = []
        for conv, (w, b) in zip(self.fb_convs, folded[:k], strict=True):
            feats += MaskedAbsMeanStd.apply(conv_time_major(conv, w, b, x_t), valid)  # (B, 32) each
        filterbank = torch.cat(feats, dim=1)  # (B, 384)
        h, m = x_t, mask
        for conv, (w, b) in zip(self.tp_convs, folded[k:], strict=True):
            m = m[:, ::2]  # valid prefix ceil(len / 2)
            h = conv_time_major(conv, w, b, h)  # (B, ceil(n / 2), C')
            assert h.shape[1] == m.shape[1], (h.shape, m.shape)
            h = nn.functional.gelu(h) * m[:, :, None].to(h.dtype)  # zero padding for the next conv
        mean, std = masked_mean_std_time_major(h, m[:, :, None].to(h.dtype))
        top = h.masked_fill(~m[:, :, None], float("-inf")).amax(dim=1)
        return torch.cat([filterbank, mean, std, top], dim=1)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> EncoderOutput:
        """x: (B, 28, n) standardised trajectory; mask: (B, n) bool prefix mask (None = all valid)."""
        if x.ndim != 3 or x.shape[1] != self.arch.in_channels:
            raise InputError(f"x must have shape (B, {self.arch.in_channels}, n), got {tuple(x.shape)}")
        B, _, n = x.shape
        if mask is None:
            mask = torch.ones(B, n, dtype=torch.bool, device=x.device)
        check_prefix_mask(mask, n)
        if self.training:
            x = x * mask[:, None, :].to(x.dtype)  # padded frames read as the zero 'same' padding
            pooled = torch.cat([self._filterbank(x, mask), self._temporal(x, mask)], dim=1)  # (B, 672)
        else:
            pooled = self._pooled_eval(x, mask)
        out = self.head(self.mlp(pooled))  # (B, 2d)
        mu, logvar = out.chunk(2, dim=1)
        return EncoderOutput(mu=mu, logvar=logvar, pooled=pooled)

    def embed(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Deterministic embedding E_phi(xi) = mu: (B, 28, n), (B, n) -> (B, d)."""
        return self.forward(x, mask).mu

    def predict_descriptors(self, z: Tensor) -> Tensor:
        """Auxiliary head g_psi: latent (B, d) -> normalised descriptor predictions (B, 113)."""
        out: Tensor = self.aux_head(z)
        return out


def encoder_input(q15: Tensor, mask: Tensor | None, mean: Tensor, std: Tensor, fs: float = F_HZ) -> Tensor:
    """The encoder's input for configurations already on the F grid.

    q15: (B, N, 7) resampled configurations; mask: (B, N) bool prefix mask (None = all valid);
    mean, std: (28,) fixed channel statistics. Returns the standardised features
    [q | v | a | j] transposed to (B, 28, N), zero at padded positions. Differentiable in q15.
    """
    feats = joint_features(q15, mask, fs)  # (B, N, 28)
    x = (feats - mean.to(feats)) / std.to(feats)
    if mask is not None:
        x = x * mask[..., None].to(x.dtype)
    return x.transpose(1, 2)  # (B, 28, N)
