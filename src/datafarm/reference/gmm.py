"""The configuration density p_conf: a full-covariance Gaussian mixture over joint configurations.

The paper (appendix "Endpoint Selection / Fitting the configuration density") fits a 16-component
full-covariance Gaussian mixture to the 7 joint angles of the *moving* frames of the reference
episodes (987,631 frames from 4,000 DROID episodes) and scores a configuration by

    c_conf(q) = -log p_conf(q).

Why EM is hand-written here instead of calling scikit-learn's `GaussianMixture`: speed. The fit is
the same model and the same EM algorithm (same initialisation family, same `reg_covar` added to
every covariance, same convergence test on the mean log-likelihood), so it gives scikit-learn's
answer up to EM's local optima, but it is several times faster on ~1M frames because

* the E-step and the M-step are each one matrix product per chunk, on "quadratic features"
  phi(x) = [1, x, x_i x_j (i <= j)] (36 columns for D = 7): log w_k + log N(x | k) is linear in
  phi(x), and the M-step's sufficient statistics (N_k, sum r x, sum r x x^T) are R^T phi;
* initialisation (k-means++ and Lloyd) and most EM iterations run on a random subsample, and
  only the last iterations, until the convergence test passes, run on all frames.

One deliberate difference: scikit-learn runs a single k-means initialisation on all frames; here
`n_init` (default 3) initialisations run on the subsample and the best is kept. They cost little
there, and they make the fit less sensitive to EM's local optima, which on joint-configuration
data move the held-out log-likelihood by tenths of a nat per frame.

The data are centred on their mean before forming phi, so the one-pass covariance
E[x x^T] - mu mu^T loses no meaningful precision in float64.

The fitted model evaluates log p(q) in torch, batched over any leading dims and differentiable with
respect to q, in q's dtype and on q's device.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from datafarm.errors import ConfigError, DataError, InputError
from datafarm.rates import F_HZ
from datafarm.robot.limits import NUM_ARM_JOINTS

# Default joint-speed threshold (rad/s) for "the arm is moving": the paper's frac_moving descriptor
# counts a frame as in motion when v(t) = ||dq/dt||_2 > 0.02 rad/s; p_conf uses the same rule.
MOVING_SPEED_THRESHOLD = 0.02

_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class GMMConfig:
    """How p_conf is fitted. Defaults: the paper's 16 components; scikit-learn's EM settings.

    n_components: mixture components K (paper: 16).
    reg_covar: added to the diagonal of every covariance (rad^2), keeps them positive definite.
    tol: EM stops when the mean log-likelihood per frame changes by less than this (nats).
    max_iter: most EM iterations per stage (subsample stage, full-data stage).
    init: "kmeans" (k-means++ seeding + Lloyd iterations) or "random" (K distinct random frames as
        centres, one hard assignment).
    n_init: initialisations tried on the subsample; the one with the best log-likelihood is kept.
    subsample: frames used for initialisation and the first EM stage; 0 = use all frames.
    kmeans_iter: most Lloyd iterations of the k-means initialisation.
    chunk_size: frames per chunk in the E-step (bounds memory).
    seed: seeds subsampling and initialisation; the fit is deterministic given data and seed.
    """

    n_components: int = 16
    reg_covar: float = 1e-6
    tol: float = 1e-3
    max_iter: int = 100
    init: Literal["kmeans", "random"] = "kmeans"
    n_init: int = 3
    subsample: int = 100_000
    kmeans_iter: int = 20
    chunk_size: int = 131_072
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "n_components": self.n_components >= 1,
            "reg_covar": math.isfinite(self.reg_covar) and self.reg_covar >= 0.0,
            "tol": math.isfinite(self.tol) and self.tol > 0.0,
            "max_iter": self.max_iter >= 1,
            "init": self.init in ("kmeans", "random"),
            "n_init": self.n_init >= 1,
            "subsample": self.subsample == 0 or self.subsample >= self.n_components,
            "kmeans_iter": self.kmeans_iter >= 0,
            "chunk_size": self.chunk_size >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"GMMConfig.{name} = {getattr(self, name)!r} is out of range")


@dataclass(frozen=True)
class _Params:
    """Mixture parameters during the fit (data centred): weights (K,), means (K, D), P (K, D, D)."""

    weights: torch.Tensor
    means: torch.Tensor
    prec_chol: torch.Tensor


@dataclass(frozen=True)
class FitInfo:
    """What the fit did: EM iterations per stage, whether the last stage converged, and the mean
    log-likelihood per frame of its last E-step (before the last M-step, like scikit-learn's
    `lower_bound_`), on the frames of the last stage."""

    n_iter_subsample: int
    n_iter_full: int
    converged: bool
    train_log_likelihood: float


class GaussianMixtureModel:
    """A fitted full-covariance Gaussian mixture (float64 parameters, read-only numpy arrays).

    weights: (K,) mixture weights, positive, summing to 1.
    means: (K, D) component means.
    precisions_cholesky: (K, D, D) upper-triangular P_k with precision P_k P_k^T = Sigma_k^-1
        (scikit-learn's `precisions_cholesky_` convention), positive diagonal.
    """

    def __init__(self, weights: np.ndarray, means: np.ndarray, precisions_cholesky: np.ndarray) -> None:
        w, mu, P = _checked_params(weights, means, precisions_cholesky)
        self.weights, self.means, self.precisions_cholesky = w, mu, P
        self.fit_info: FitInfo | None = None
        self._cache: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    @property
    def covariances(self) -> np.ndarray:
        """(K, D, D) component covariances Sigma_k = (P_k P_k^T)^-1."""
        return np.linalg.inv(self.precisions_cholesky @ self.precisions_cholesky.transpose(0, 2, 1))

    def log_prob(self, x: torch.Tensor | np.ndarray) -> torch.Tensor:
        """log p(x) for x: (..., D) -> (...), differentiable in x, in x's float dtype and device.

        Non-float input is evaluated in float64. Not checked for NaN/inf (hot path of the
        planner): a non-finite x gives a non-finite result.
        """
        x_t = torch.as_tensor(x)
        if not x_t.is_floating_point():
            x_t = x_t.to(torch.float64)
        if x_t.ndim < 1 or x_t.shape[-1] != self.dim:
            raise InputError(f"x: expected shape (..., {self.dim}), got {tuple(x_t.shape)}")
        P_flat, b_flat, const = self._tensors(x_t.dtype, x_t.device)
        lead = x_t.shape[:-1]
        x2 = x_t.reshape(-1, self.dim)  # (M, D)
        y = (x2 @ P_flat - b_flat).view(-1, self.n_components, self.dim)  # (M, K, D)
        log_joint = const - 0.5 * (y * y).sum(-1)  # (M, K)
        return torch.logsumexp(log_joint, dim=-1).reshape(lead)

    def c_conf(self, q: torch.Tensor | np.ndarray) -> torch.Tensor:
        """The configuration cost c_conf(q) = -log p_conf(q); q: (..., D) -> (...)."""
        return -self.log_prob(q)

    def score(self, x: torch.Tensor | np.ndarray, chunk_size: int = 32_768) -> float:
        """Mean log-likelihood per frame of x: (N, D), in float64 (chunked, no gradients)."""
        x_t = _checked_frames(x, "x", min_rows=1, dim=self.dim)
        with torch.no_grad():
            total = sum(float(self.log_prob(c).sum()) for c in x_t.split(chunk_size))
        return total / x_t.shape[0]

    def to_dict(self) -> dict[str, np.ndarray]:
        """The parameters as numpy arrays (copies), for an .npz or a bundle."""
        return {
            "weights": self.weights.copy(),
            "means": self.means.copy(),
            "precisions_cholesky": self.precisions_cholesky.copy(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, np.ndarray]) -> GaussianMixtureModel:
        """Inverse of `to_dict` (validates the arrays)."""
        missing = [k for k in ("weights", "means", "precisions_cholesky") if k not in d]
        if missing:
            raise InputError(f"GaussianMixtureModel.from_dict: missing field(s) {missing}")
        return cls(d["weights"], d["means"], d["precisions_cholesky"])

    def save(self, path: str | Path) -> None:
        """Write the parameters to an .npz file."""
        d = self.to_dict()
        np.savez(
            Path(path), weights=d["weights"], means=d["means"], precisions_cholesky=d["precisions_cholesky"]
        )

    @classmethod
    def load(cls, path: str | Path) -> GaussianMixtureModel:
        """Read parameters written by `save`."""
        try:
            with np.load(Path(path)) as f:
                d = {k: f[k] for k in f.files}
        except (OSError, ValueError) as e:
            raise DataError(f"{path}: cannot read GMM parameters ({e})") from e
        try:
            return cls.from_dict(d)
        except InputError as e:
            raise DataError(f"{path}: {e}") from e

    def _tensors(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
        """Parameters laid out for log_prob, cached per (dtype, device)."""
        key = (dtype, device)
        if key not in self._cache:
            K, D = self.n_components, self.dim
            P = torch.tensor(self.precisions_cholesky)  # (K, D, D)
            mu = torch.tensor(self.means)  # (K, D)
            b = torch.einsum("kd,kde->ke", mu, P)  # (K, D)  mu_k^T P_k
            logdet = torch.log(torch.diagonal(P, dim1=-2, dim2=-1)).sum(-1)  # (K,)
            const = torch.log(torch.tensor(self.weights)) + logdet - 0.5 * D * math.log(2 * math.pi)
            P_flat = P.permute(1, 0, 2).reshape(D, K * D)  # x @ P_flat = [x^T P_1, ..., x^T P_K]
            self._cache[key] = tuple(
                t.to(dtype=dtype, device=device) for t in (P_flat, b.reshape(K * D), const)
            )
        return self._cache[key]


def _checked_params(
    weights: np.ndarray, means: np.ndarray, prec_chol: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate mixture parameters; return float64 read-only copies."""
    w = np.array(weights, dtype=np.float64)
    mu = np.array(means, dtype=np.float64)
    P = np.array(prec_chol, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] < 1:
        raise InputError(f"weights: expected shape (K,), got {w.shape}")
    K = w.shape[0]
    if mu.ndim != 2 or mu.shape[0] != K or mu.shape[1] < 1:
        raise InputError(f"means: expected shape ({K}, D), got {mu.shape}")
    D = mu.shape[1]
    if P.shape != (K, D, D):
        raise InputError(f"precisions_cholesky: expected shape ({K}, {D}, {D}), got {P.shape}")
    for name, a in (("weights", w), ("means", mu), ("precisions_cholesky", P)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name}: contains non-finite values")
    if np.any(w <= 0) or abs(w.sum() - 1.0) > 1e-6:
        raise InputError(f"weights: must be positive and sum to 1 (sum = {w.sum():.8f})")
    if np.any(np.tril(P, k=-1) != 0) or np.any(np.diagonal(P, axis1=1, axis2=2) <= 0):
        raise InputError("precisions_cholesky: must be upper triangular with a positive diagonal")
    for a in (w, mu, P):
        a.setflags(write=False)
    return w, mu, P


def _checked_frames(x: np.ndarray | torch.Tensor, name: str, min_rows: int, dim: int | None) -> torch.Tensor:
    """x as a float64 (N, D) tensor (same device if a tensor), validated; errors name `name`."""
    x_t = torch.as_tensor(x).detach()
    if x_t.ndim != 2:
        raise InputError(f"{name}: expected shape (N, D), got {tuple(x_t.shape)}")
    if dim is not None and x_t.shape[1] != dim:
        raise InputError(f"{name}: expected {dim} columns, got {x_t.shape[1]}")
    if x_t.shape[1] < 1:
        raise InputError(f"{name}: has no columns")
    if x_t.shape[0] < min_rows:
        raise InputError(f"{name}: {x_t.shape[0]} frames, need at least {min_rows}")
    x_t = x_t.to(torch.float64)
    bad = ~torch.isfinite(x_t).all(dim=1)
    if bool(bad.any()):
        raise InputError(f"{name}: non-finite values in frame {int(bad.nonzero()[0, 0])}")
    return x_t


# ----------------------------------------------------------------------------- fitting


def fit_gmm(x: np.ndarray | torch.Tensor, config: GMMConfig | None = None) -> GaussianMixtureModel:
    """Fit a full-covariance Gaussian mixture to frames x: (N, D) by EM.

    Runs on x's device if x is a tensor (CPU otherwise), in float64. Deterministic for a given
    x and config.seed. The returned model carries `fit_info` (iterations, convergence, train LL).
    """
    cfg = config or GMMConfig()
    x_t = _checked_frames(x, "x", min_rows=cfg.n_components, dim=None)
    gen = torch.Generator(device=x_t.device).manual_seed(cfg.seed)
    center = x_t.mean(0)
    xc = x_t - center  # (N, D) centred: keeps the one-pass covariance accurate
    N = xc.shape[0]
    use_sub = 0 < cfg.subsample < N
    xs = xc[torch.randperm(N, generator=gen, device=xc.device)[: cfg.subsample]] if use_sub else xc
    phiT_s = _features(xs)  # (F, S)
    best: tuple[_Params, float, int, bool] | None = None
    for _ in range(cfg.n_init):
        params0 = _m_step(_init_stats(xs, phiT_s, cfg, gen), reg=cfg.reg_covar)
        run = _em(phiT_s, params0, cfg)
        if best is None or run[1] > best[1]:
            best = run
    assert best is not None
    params, ll, n_iter_sub, converged = best
    n_iter_full = 0
    if use_sub:
        del phiT_s
        params, ll, n_iter_full, converged = _em(_features(xc), params, cfg)
    model = _to_model(params, center)
    model.fit_info = FitInfo(n_iter_sub, n_iter_full, converged, ll)
    return model


def _features(x: torch.Tensor) -> torch.Tensor:
    """Quadratic features, stored feature-major: x: (N, D) -> phi^T: (F, N), F = 1 + D + D(D+1)/2.

    Rows: 1, x_1..x_D, then x_i x_j for i <= j (row-major upper triangle). Feature-major storage
    makes the two skinny matrix products of the E-step faster than the (N, F) layout.
    """
    N, D = x.shape
    xT = x.T.contiguous()  # (D, N)
    phiT = x.new_empty(1 + D + D * (D + 1) // 2, N)
    phiT[0] = 1.0
    phiT[1 : 1 + D] = xT
    row = 1 + D
    for i in range(D):
        torch.mul(xT[i : i + 1], xT[i:], out=phiT[row : row + D - i])
        row += D - i
    return phiT


def _em(phiT: torch.Tensor, params: _Params, cfg: GMMConfig) -> tuple[_Params, float, int, bool]:
    """EM from `params` until the mean LL changes by < tol: (params, last mean LL, n_iter, converged)."""
    prev = -math.inf
    ll = -math.inf
    for it in range(1, cfg.max_iter + 1):
        stats, ll = _e_step(phiT, params, cfg.chunk_size)
        params = _m_step(stats, reg=cfg.reg_covar)
        if abs(ll - prev) < cfg.tol:
            return params, ll, it, True
        prev = ll
    return params, ll, cfg.max_iter, False


def _e_step(phiT: torch.Tensor, params: _Params, chunk_size: int) -> tuple[torch.Tensor, float]:
    """One pass over phi^T: (F, N): sufficient statistics R^T phi (K, F) and the mean log-likelihood."""
    WT = _linear_weights(params).T.contiguous()  # (K, F)
    stats = WT.new_zeros(WT.shape)
    total = WT.new_zeros(())
    for c in phiT.split(chunk_size, dim=1):  # (F, C)
        r = WT @ c  # (K, C) log w_k + log N(x | k)
        m = r.max(dim=0, keepdim=True).values  # (1, C)
        r.sub_(m).exp_()
        s = r.sum(dim=0, keepdim=True)  # (1, C)
        r.div_(s)  # responsibilities
        stats += r @ c.T  # (K, F)
        total += (m + torch.log(s)).sum()
    return stats, float(total) / phiT.shape[1]


def _linear_weights(params: _Params) -> torch.Tensor:
    """W: (F, K) such that phi(x) @ W = log w_k + log N(x | mu_k, Sigma_k)."""
    P, mu = params.prec_chol, params.means
    D = mu.shape[1]
    Lam = P @ P.transpose(1, 2)  # (K, D, D) precisions
    Lam_mu = torch.einsum("kde,ke->kd", Lam, mu)  # (K, D)
    logdet = torch.log(torch.diagonal(P, dim1=1, dim2=2)).sum(1)  # (K,) half log det Lam
    c0 = torch.log(params.weights) + logdet - 0.5 * D * math.log(2 * math.pi) - 0.5 * (mu * Lam_mu).sum(1)
    iu = torch.triu_indices(D, D, device=P.device)
    off = torch.where(iu[0] == iu[1], 1.0, 2.0).to(P.dtype)  # x^T Lam x = sum_{i<=j} off_ij Lam_ij x_i x_j
    quad = -0.5 * off * Lam[:, iu[0], iu[1]]  # (K, D(D+1)/2)
    return torch.cat([c0[:, None], Lam_mu, quad], dim=1).T  # (F, K)


def _m_step(stats: torch.Tensor, reg: float) -> _Params:
    """Mixture parameters from sufficient statistics stats: (K, F) = R^T phi."""
    K, F = stats.shape
    D = round((math.sqrt(8 * F + 1) - 3) / 2)  # F = 1 + D + D(D+1)/2
    assert 1 + D + D * (D + 1) // 2 == F
    nk = stats[:, 0] + 10 * _EPS  # as scikit-learn: an empty component stays finite
    means = stats[:, 1 : 1 + D] / nk[:, None]  # (K, D)
    iu = torch.triu_indices(D, D, device=stats.device)
    Sxx = stats.new_zeros(K, D, D)
    Sxx[:, iu[0], iu[1]] = stats[:, 1 + D :]
    Sxx = Sxx + Sxx.transpose(1, 2) - torch.diag_embed(torch.diagonal(Sxx, dim1=1, dim2=2))
    eye = torch.eye(D, dtype=stats.dtype, device=stats.device)
    cov = Sxx / nk[:, None, None] - means[:, :, None] * means[:, None, :] + reg * eye  # (K, D, D)
    return _Params(weights=nk / nk.sum(), means=means, prec_chol=_precision_cholesky(cov))


def _precision_cholesky(cov: torch.Tensor) -> torch.Tensor:
    """Upper-triangular P with P P^T = cov^-1; cov: (K, D, D)."""
    L, info = torch.linalg.cholesky_ex(cov)
    if bool((info != 0).any()):
        k = int((info != 0).nonzero()[0, 0])
        raise InputError(
            f"x: covariance of component {k} is not positive definite (collapsed onto too few "
            "distinct frames); increase GMMConfig.reg_covar or check the data for duplicates"
        )
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device).expand_as(cov)
    return torch.linalg.solve_triangular(L, eye, upper=False).transpose(1, 2)


def _to_model(params: _Params, center: torch.Tensor) -> GaussianMixtureModel:
    """Undo the centring and move the parameters to numpy."""
    return GaussianMixtureModel(
        weights=params.weights.cpu().numpy(),
        means=(params.means + center).cpu().numpy(),
        precisions_cholesky=torch.triu(params.prec_chol).cpu().numpy(),
    )


# ----------------------------------------------------------------------------- initialisation


def _init_stats(x: torch.Tensor, phiT: torch.Tensor, cfg: GMMConfig, gen: torch.Generator) -> torch.Tensor:
    """Sufficient statistics (K, F) of a hard assignment of x: (S, D) (phi^T: (F, S)) to initial centres."""
    K = cfg.n_components
    if cfg.init == "kmeans":
        centers = _lloyd(x, _kmeans_pp(x, K, gen), cfg.kmeans_iter)
    else:
        centers = x[torch.randperm(x.shape[0], generator=gen, device=x.device)[:K]]
    labels = _nearest(x, centers)
    onehot = torch.nn.functional.one_hot(labels, K).to(x.dtype)  # (S, K)
    return onehot.T @ phiT.T


def _sq_dist(x: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Squared distances (N, K) between x: (N, D) and centers: (K, D), clamped at 0."""
    d = torch.addmm((centers * centers).sum(1), x, centers.T, alpha=-2.0)
    return d.add_((x * x).sum(1, keepdim=True)).clamp_min_(0.0)


def _nearest(x: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Index (N,) of the nearest centre for each row of x (|x|^2 is common to a row: left out)."""
    return torch.addmm((centers * centers).sum(1), x, centers.T, alpha=-2.0).argmin(1)


def _kmeans_pp(x: torch.Tensor, K: int, gen: torch.Generator) -> torch.Tensor:
    """Greedy k-means++ seeding (2 + log K candidates per step, keep the best): (K, D) centres."""
    N = x.shape[0]
    n_trials = 2 + int(math.log(K))
    first = int(torch.randint(N, (1,), generator=gen, device=x.device))
    centers = [x[first]]
    closest = _sq_dist(x, x[first : first + 1])[:, 0]  # (N,)
    for _ in range(1, K):
        probs = closest / closest.sum() if float(closest.sum()) > 0 else torch.full_like(closest, 1.0 / N)
        cand = torch.multinomial(probs, n_trials, replacement=True, generator=gen)  # (T,)
        d_cand = torch.minimum(closest[None, :], _sq_dist(x, x[cand]).T)  # (T, N)
        best = int(d_cand.sum(1).argmin())
        centers.append(x[cand[best]])
        closest = d_cand[best]
    return torch.stack(centers)


def _lloyd(x: torch.Tensor, centers: torch.Tensor, n_iter: int) -> torch.Tensor:
    """Lloyd iterations from `centers` (K, D) until labels stop changing or n_iter; empty keep."""
    K = centers.shape[0]
    labels = _nearest(x, centers)
    for _ in range(n_iter):
        counts = torch.bincount(labels, minlength=K).to(x.dtype)  # (K,)
        sums = torch.zeros_like(centers).index_add_(0, labels, x)  # (K, D)
        centers = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1.0)[:, None], centers)
        new = _nearest(x, centers)
        if bool((new == labels).all()):
            break
        labels = new
    return centers


# ----------------------------------------------------------------------------- moving frames


def joint_speed(q: np.ndarray, fs: float = F_HZ) -> np.ndarray:
    """Joint speed v(t) = ||dq/dt||_2, q: (T, 7) sampled at fs Hz -> (T,) rad/s.

    Central differences at spacing 1/fs inside; one-sided differences at the two ends.
    """
    q = _checked_episode(q, "q")
    if not (math.isfinite(fs) and fs > 0):
        raise InputError(f"fs: must be a positive sampling rate in Hz, got {fs}")
    return np.linalg.norm(np.gradient(q, 1.0 / fs, axis=0), axis=1)


def moving_frames(q: np.ndarray, fs: float = F_HZ, threshold: float = MOVING_SPEED_THRESHOLD) -> np.ndarray:
    """Mask (T,) of the frames of q: (T, 7) in which the arm moves: joint speed > threshold (rad/s).

    The default 0.02 rad/s is the paper's frac_moving threshold on v(t) = ||dq/dt||_2.
    """
    if not (math.isfinite(threshold) and threshold >= 0):
        raise InputError(f"threshold: must be a non-negative speed in rad/s, got {threshold}")
    return joint_speed(q, fs) > threshold


def gather_moving_frames(
    episodes: Iterable[np.ndarray], fs: float = F_HZ, threshold: float = MOVING_SPEED_THRESHOLD
) -> np.ndarray:
    """Stack the moving frames of several episodes, each q: (T_i, 7), into (M, 7) float64."""
    chunks: list[np.ndarray] = []
    for i, q in enumerate(episodes):
        try:
            mask = moving_frames(q, fs, threshold)
        except InputError as e:
            raise InputError(f"episode {i}: {e}") from e
        chunks.append(np.asarray(q, dtype=np.float64)[mask])
    if not chunks:
        raise InputError("episodes: no episodes given")
    return np.concatenate(chunks, axis=0)


def _checked_episode(q: np.ndarray, name: str) -> np.ndarray:
    """q as a float64 (T, 7) array with T >= 2 and finite values."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != NUM_ARM_JOINTS:
        raise InputError(f"{name}: expected shape (T, {NUM_ARM_JOINTS}), got {q.shape}")
    if q.shape[0] < 2:
        raise InputError(f"{name}: {q.shape[0]} frames, need at least 2 to differentiate")
    bad = ~np.isfinite(q).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: non-finite values in frame {int(np.argmax(bad))}")
    return q
