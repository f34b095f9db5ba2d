"""Tests of p_conf: the hand-written EM against scikit-learn and scipy, the torch density, moving frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal
from sklearn.mixture import GaussianMixture

from datafarm.errors import ConfigError, DataError, InputError
from datafarm.reference.gmm import (
    GaussianMixtureModel,
    GMMConfig,
    fit_gmm,
    gather_moving_frames,
    joint_speed,
    moving_frames,
)

TRUE_WEIGHTS = np.array([0.5, 0.3, 0.2])
TRUE_MEANS = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 1.0], [0.0, 4.0, -2.0]])


def _three_blobs(rng: np.random.Generator, n: int) -> np.ndarray:
    """n points of a well-separated 3-component mixture in 3-D with anisotropic covariances."""
    labels = rng.choice(3, size=n, p=TRUE_WEIGHTS)
    A = np.stack([np.diag([0.3, 0.2, 0.1]), np.diag([0.1, 0.4, 0.2]), np.diag([0.25, 0.1, 0.3])])
    A[1, 0, 1] = 0.2  # a correlated component
    noise = np.einsum("nij,nj->ni", A[labels], rng.normal(size=(n, 3)))
    return TRUE_MEANS[labels] + noise


def _random_model(rng: np.random.Generator, K: int = 4, D: int = 3) -> GaussianMixtureModel:
    """A random valid mixture (upper-triangular precision Cholesky factors)."""
    P = np.triu(rng.normal(0.0, 0.3, size=(K, D, D)), k=1) + np.stack(
        [np.diag(rng.uniform(0.5, 2.0, D)) for _ in range(K)]
    )
    return GaussianMixtureModel(rng.dirichlet(np.ones(K)), rng.normal(size=(K, D)), P)


def _sorted_by_mean(model: GaussianMixtureModel) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort(model.means.T[::-1])
    return model.weights[order], model.means[order]


def test_recovers_known_mixture(rng: np.random.Generator) -> None:
    x = _three_blobs(rng, 6000)
    model = fit_gmm(x, GMMConfig(n_components=3, seed=0))
    weights, means = _sorted_by_mean(model)
    order = np.lexsort(TRUE_MEANS.T[::-1])
    np.testing.assert_allclose(weights, TRUE_WEIGHTS[order], atol=0.03)
    np.testing.assert_allclose(means, TRUE_MEANS[order], atol=0.05)
    assert model.fit_info is not None and model.fit_info.converged


def test_log_prob_matches_scipy(rng: np.random.Generator) -> None:
    model = _random_model(rng)
    x = rng.normal(size=(50, 3))
    expected = np.log(
        sum(
            w * multivariate_normal(mu, cov).pdf(x)
            for w, mu, cov in zip(model.weights, model.means, model.covariances, strict=True)
        )
    )
    np.testing.assert_allclose(model.log_prob(torch.from_numpy(x)).numpy(), expected, rtol=1e-10)
    np.testing.assert_allclose(model.c_conf(x).numpy(), -expected, rtol=1e-10)


def test_one_em_step_equals_sklearn(rng: np.random.Generator) -> None:
    """From the same parameters, one EM step of ours and scikit-learn's agree to rounding."""
    x = _three_blobs(rng, 2000)
    start = fit_gmm(x, GMMConfig(n_components=3, max_iter=1, n_init=1, seed=1))
    ours = fit_gmm(x, GMMConfig(n_components=3, max_iter=2, tol=1e-12, n_init=1, seed=1))
    sk = GaussianMixture(
        3,
        weights_init=start.weights,
        means_init=start.means,
        precisions_init=np.linalg.inv(start.covariances),
        max_iter=1,
        tol=1e-12,
    )
    with pytest.warns(Warning):  # scikit-learn: "did not converge" after one step
        sk.fit(x)
    np.testing.assert_allclose(ours.means, sk.means_, atol=1e-10)
    np.testing.assert_allclose(ours.weights, sk.weights_, atol=1e-12)
    np.testing.assert_allclose(ours.precisions_cholesky, sk.precisions_cholesky_, rtol=1e-7, atol=1e-9)


def test_heldout_likelihood_close_to_sklearn(rng: np.random.Generator) -> None:
    x = _three_blobs(rng, 5000)
    x = np.concatenate([x, rng.normal(0.0, 2.0, size=(1000, 3))])  # a broad background
    x = x[rng.permutation(len(x))]
    train, test = x[:4800], x[4800:]
    ours = fit_gmm(train, GMMConfig(n_components=5, seed=0))
    sk = GaussianMixture(5, covariance_type="full", random_state=0).fit(train)
    assert ours.score(test) > float(sk.score(test)) - 0.02


def test_subsampled_fit_close_to_full_fit(rng: np.random.Generator) -> None:
    x = _three_blobs(rng, 8000)
    full = fit_gmm(x, GMMConfig(n_components=3, subsample=0))
    sub = fit_gmm(x, GMMConfig(n_components=3, subsample=1000))
    assert sub.fit_info is not None and sub.fit_info.n_iter_full >= 2
    assert abs(sub.score(x) - full.score(x)) < 1e-3


def test_log_prob_gradcheck(rng: np.random.Generator) -> None:
    model = _random_model(rng)
    x = torch.tensor(rng.normal(size=(5, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(model.log_prob, (x,))


def test_log_prob_batched_dtype_and_int_input(rng: np.random.Generator) -> None:
    model = _random_model(rng)
    x = torch.tensor(rng.normal(size=(2, 4, 5, 3)))
    out = model.log_prob(x)
    assert out.shape == (2, 4, 5)
    np.testing.assert_allclose(out.reshape(-1).numpy(), model.log_prob(x.reshape(-1, 3)).numpy())
    assert model.log_prob(x[0, 0, 0]).shape == ()
    out32 = model.log_prob(x.float())
    assert out32.dtype == torch.float32
    np.testing.assert_allclose(out32.numpy(), out.numpy(), rtol=1e-4, atol=1e-4)
    assert model.log_prob(torch.zeros(3, dtype=torch.int64)).dtype == torch.float64


def test_deterministic_under_seed(rng: np.random.Generator) -> None:
    x = _three_blobs(rng, 3000)
    a = fit_gmm(x, GMMConfig(n_components=4, seed=3, subsample=1000))
    b = fit_gmm(torch.from_numpy(x), GMMConfig(n_components=4, seed=3, subsample=1000))
    for k, v in a.to_dict().items():
        np.testing.assert_array_equal(v, b.to_dict()[k])


def test_to_dict_and_npz_round_trip(rng: np.random.Generator, tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = _random_model(rng)
    x = torch.tensor(rng.normal(size=(20, 3)))
    again = GaussianMixtureModel.from_dict(model.to_dict())
    torch.testing.assert_close(again.log_prob(x), model.log_prob(x), rtol=0, atol=0)
    model.save(tmp_path / "gmm.npz")
    loaded = GaussianMixtureModel.load(tmp_path / "gmm.npz")
    torch.testing.assert_close(loaded.log_prob(x), model.log_prob(x), rtol=0, atol=0)


def test_bad_fit_input_names_field(rng: np.random.Generator) -> None:
    x = rng.normal(size=(100, 7))
    x_nan = x.copy()
    x_nan[17, 2] = np.nan
    with pytest.raises(InputError, match="x: non-finite values in frame 17"):
        fit_gmm(x_nan)
    with pytest.raises(InputError, match=r"x: expected shape \(N, D\)"):
        fit_gmm(x[0])
    with pytest.raises(InputError, match="x: 10 frames, need at least 16"):
        fit_gmm(x[:10])


def test_bad_model_input(rng: np.random.Generator, tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = _random_model(rng)
    with pytest.raises(InputError, match=r"x: expected shape \(\.\.\., 3\)"):
        model.log_prob(torch.zeros(4, 7))
    with pytest.raises(InputError, match="weights: must be positive and sum to 1"):
        GaussianMixtureModel(model.weights * 2, model.means, model.precisions_cholesky)
    bad_P = model.precisions_cholesky.copy()
    bad_P[0, 2, 0] = 1.0
    with pytest.raises(InputError, match="precisions_cholesky: must be upper triangular"):
        GaussianMixtureModel(model.weights, model.means, bad_P)
    with pytest.raises(InputError, match="missing field"):
        GaussianMixtureModel.from_dict({"weights": model.weights})
    (tmp_path / "junk.npz").write_text("not an npz")
    with pytest.raises(DataError, match=r"junk\.npz"):
        GaussianMixtureModel.load(tmp_path / "junk.npz")


@pytest.mark.parametrize(
    ("field", "value"),
    [("n_components", 0), ("reg_covar", -1.0), ("tol", 0.0), ("init", "kmedoids"), ("subsample", 3)],
)
def test_config_checked(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(GMMConfig(), **{field: value})


def test_moving_frames_hand_made_trajectory() -> None:
    """Rest 10 frames, move joint 3 at 0.3 rad/s for 20 frames, rest 10 frames (15 Hz)."""
    fs = 15.0
    steps = np.concatenate([np.zeros(10), np.full(20, 0.3 / fs), np.zeros(10)])
    q = np.zeros((41, 7))
    q[:, 2] = np.concatenate([[0.0], np.cumsum(steps)])
    speed = joint_speed(q, fs)
    np.testing.assert_allclose(speed[12:29], 0.3, atol=1e-12)
    np.testing.assert_allclose(speed[:10], 0.0, atol=1e-12)
    mask = moving_frames(q, fs)
    # central differences: the frames at both edges of the motion see half the speed (0.15 > 0.02)
    expected = np.zeros(41, dtype=bool)
    expected[10:31] = True
    np.testing.assert_array_equal(mask, expected)
    assert not moving_frames(q, fs, threshold=0.2)[10] and moving_frames(q, fs, threshold=0.2)[11]


def test_gather_moving_frames_and_errors() -> None:
    still = np.zeros((30, 7))
    moving = np.linspace(0.0, 1.0, 30)[:, None] * np.ones(7)  # speed sqrt(7) / 29 * 15 rad/s
    frames = gather_moving_frames([still, moving, still])
    np.testing.assert_array_equal(frames, moving)
    with pytest.raises(InputError, match=r"episode 1: q: expected shape \(T, 7\)"):
        gather_moving_frames([still, np.zeros((30, 8))])
    bad = moving.copy()
    bad[5, 0] = np.inf
    with pytest.raises(InputError, match="episode 0: q: non-finite values in frame 5"):
        gather_moving_frames([bad])
    with pytest.raises(InputError, match="fs"):
        moving_frames(moving, fs=0.0)
