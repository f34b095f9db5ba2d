"""The Fisher discriminant on the latent, the held-out separation figures, and jittered negatives.

The released Franka checkpoint of the authors was trained with "fingerprint regression +
Fisher discriminant (within/between latent scatter) on balanced DROID/cuTAMP batches",
discriminant weight 1.0, and chosen by held-out pair silhouette (0.855) with a held-out
linear probe at 1.0 (provenance recorded by the JAX port ``abhaybd/DataFarm-PyRoki``,
``src/datafarm_pyroki/assets/provenance.json``; its ``docs/model.md``, "Provenance
discrepancy", notes that the paper and the public training script describe the
self-supervised objective alone). Neither gives the discriminant's formula. We use the
standard trace-ratio form of Fisher's criterion,

    L_fisher = tr(S_w) / tr(S_b),
    S_w = 1/B sum_c sum_{i in c} (z_i - m_c)(z_i - m_c)^T,    S_b = 1/B sum_c n_c (m_c - m)(m_c - m)^T,

over the two classes (reference, planner) of a batch of deterministic embeddings z = mu(xi):
small when the classes are tight and far apart, large when they overlap, and unchanged by a
global scaling of the latent (the KL term cannot win it by shrinking z).

The held-out figures are the two-class silhouette (Euclidean, in the latent) and the balanced
accuracy of a linear probe (shrinkage LDA, 2-fold cross-validated on the held-out latents).

Jittered negatives (issue 21: "negatives also augmented so that jitter alone cannot pass"):
planner output plus the high-frequency residual ``q - moving_average(q)`` of a reference
episode, so that the discriminant cannot rest on acceleration and jerk size alone.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import InputError


def scatter_traces(z: Tensor, negative: Tensor) -> tuple[Tensor, Tensor]:
    """(tr(S_w), tr(S_b)) of two-class latents z (B, d), negative (B,) bool; both classes present.

    S_w and S_b as in the module docstring (normalised by B); each trace is a scalar tensor.
    """
    assert z.ndim == 2 and negative.shape == (z.shape[0],), (z.shape, negative.shape)
    neg = negative.to(torch.bool)
    n_neg = int(neg.sum())
    assert 0 < n_neg < len(neg), "scatter_traces needs both classes in the batch"
    m = z.mean(dim=0)  # (d,)
    m_ref, m_neg = z[~neg].mean(dim=0), z[neg].mean(dim=0)  # (d,), (d,)
    within = (z[~neg] - m_ref).square().sum() + (z[neg] - m_neg).square().sum()
    between = (len(neg) - n_neg) * (m_ref - m).square().sum() + n_neg * (m_neg - m).square().sum()
    return within / len(neg), between / len(neg)


def fisher_ratio(z: Tensor, negative: Tensor, eps: float = 1e-8) -> Tensor:
    """The Fisher term tr(S_w) / (tr(S_b) + eps): z (B, d), negative (B,) bool -> scalar."""
    within, between = scatter_traces(z, negative)
    return within / (between + eps)


def silhouette_two_class(z: np.ndarray, negative: np.ndarray) -> float:
    """Mean silhouette of two classes: z (K, d), negative (K,) bool -> float in [-1, 1].

    s_i = (b_i - a_i) / max(a_i, b_i), a_i the mean distance to the other members of i's class,
    b_i the mean distance to the other class (Euclidean). A class of one point has s = 0.
    """
    z = np.asarray(z, dtype=np.float64)
    neg = np.asarray(negative, dtype=bool)
    if not 0 < neg.sum() < len(neg):
        raise InputError("silhouette needs both classes")
    dist = np.sqrt(np.maximum(((z[:, None, :] - z[None, :, :]) ** 2).sum(-1), 0.0))  # (K, K)
    same = neg[:, None] == neg[None, :]
    n_same = same.sum(axis=1) - 1  # (K,) other members of the own class
    a = np.where(n_same > 0, (dist * same).sum(axis=1) / np.maximum(n_same, 1), 0.0)
    b = (dist * ~same).sum(axis=1) / (~same).sum(axis=1)
    s = np.where(n_same > 0, (b - a) / np.maximum(np.maximum(a, b), 1e-12), 0.0)
    return float(s.mean())


def lda_direction(z: np.ndarray, negative: np.ndarray, shrinkage: float = 0.1) -> tuple[np.ndarray, float]:
    """Shrinkage LDA on z (K, d): (w (d,), threshold) with ``z @ w > threshold`` -> negative.

    Pooled within-class covariance shrunk toward its mean variance by ``shrinkage``; the
    threshold is the midpoint of the projected class means.
    """
    neg = np.asarray(negative, dtype=bool)
    m0, m1 = z[~neg].mean(axis=0), z[neg].mean(axis=0)
    centred = np.concatenate([z[~neg] - m0, z[neg] - m1])
    S = centred.T @ centred / max(len(z) - 2, 1)
    S = (1 - shrinkage) * S + shrinkage * (np.trace(S) / z.shape[1] + 1e-12) * np.eye(z.shape[1])
    w = np.linalg.solve(S, m1 - m0)
    return w, float(0.5 * (m0 + m1) @ w)


def probe_accuracy(z: np.ndarray, negative: np.ndarray) -> float:
    """Balanced accuracy of a linear probe (`lda_direction`), 2-fold cross-validated: z (K, d).

    Folds alternate within each class (needs at least 2 members per class).
    """
    z = np.asarray(z, dtype=np.float64)
    neg = np.asarray(negative, dtype=bool)
    if min(neg.sum(), (~neg).sum()) < 2:
        raise InputError("the probe needs at least 2 latents of each class")
    fold = np.empty(len(z), dtype=np.int64)
    for cls in (False, True):
        idx = np.flatnonzero(neg == cls)
        fold[idx] = np.arange(len(idx)) % 2
    correct = np.zeros(len(z), dtype=bool)
    for k in (0, 1):
        w, thr = lda_direction(z[fold != k], neg[fold != k])
        correct[fold == k] = (z[fold == k] @ w > thr) == neg[fold == k]
    return float(0.5 * (correct[neg].mean() + correct[~neg].mean()))


def high_frequency_residual(q: np.ndarray, window: int) -> np.ndarray:
    """q (T, 7) minus its centred moving average over ``window`` frames (edges padded): (T, 7)."""
    q = np.asarray(q, dtype=np.float64)
    left = (window - 1) // 2
    padded = np.pad(q, ((left, window - 1 - left), (0, 0)), mode="edge")  # (T + window - 1, 7)
    c = np.cumsum(np.pad(padded, ((1, 0), (0, 0))), axis=0)
    smooth = (c[window:] - c[:-window]) / window  # (T, 7)
    assert smooth.shape == q.shape
    return q - smooth


def add_reference_residual(
    q_neg: np.ndarray, references: list[np.ndarray], window: int, rng: np.random.Generator
) -> np.ndarray:
    """q_neg (T, 7) plus the high-frequency residual of a random reference episode from a random
    start (the residual tiled when the reference is shorter): (T, 7)."""
    T = len(q_neg)
    res = high_frequency_residual(references[int(rng.integers(len(references)))], window)
    reps = -(-T // len(res)) + 1
    tiled = np.concatenate([res] * reps)
    start = int(rng.integers(len(tiled) - T + 1))
    return np.asarray(q_neg, dtype=np.float64) + tiled[start : start + T]


__all__ = [
    "add_reference_residual",
    "fisher_ratio",
    "high_frequency_residual",
    "lda_direction",
    "probe_accuracy",
    "scatter_traces",
    "silhouette_two_class",
]
