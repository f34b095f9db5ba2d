"""Benchmark: fitting p_conf with datafarm's EM vs scikit-learn's GaussianMixture.

Same data, same model (16 components, full covariance, reg_covar 1e-6, tol 1e-3), same CPU
threads. Prints and returns the fit times, their ratio, and both held-out mean log-likelihoods
(nats per frame) on 20% of the frames held out from both fits.

Data: the paper fitted 987,631 moving frames. Until the synthetic teleoperation corpus exists, the
default data are synthetic joint configurations (a stand-in, not motion): ~30 anisotropic clusters
plus curved 1-D manifolds around the DROID reset posture, inside the Franka limits. Pass
`--data FILE.npy` with an (N, 7) array of frames to bench on real data.

    .venv/bin/python bench/bench_gmm.py            # 1,000,000 frames
    .venv/bin/python bench/bench_gmm.py --quick    # 100,000 frames
    .venv/bin/python bench/bench_gmm.py --data frames.npy
    .venv/bin/python bench/bench_gmm.py --seeds 3 --threads 1

Wall and CPU seconds are both reported: on a machine shared with other jobs, wall time of
multi-threaded OpenMP code swings by several times between runs, so compare ratios measured in
the same run, and prefer --threads 1 there.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from datafarm.reference.gmm import GMMConfig, fit_gmm
from datafarm.robot.limits import HOME, LIMITS

N_FULL = 1_000_000
N_QUICK = 100_000
THREADS = 2
T = TypeVar("T")


def synthetic_configurations(n: int, seed: int = 0) -> np.ndarray:
    """(n, 7) joint configurations: 30 anisotropic clusters + 8 curved manifolds, inside limits."""
    rng = np.random.default_rng(seed)
    samplers = [_cluster(rng) for _ in range(30)] + [_curve(rng) for _ in range(8)]
    weights = rng.dirichlet(np.full(len(samplers), 2.0))
    out: list[np.ndarray] = []
    have = 0
    while have < n:
        counts = rng.multinomial(n - have + n // 10, weights)
        q = np.concatenate([s(int(c)) for s, c in zip(samplers, counts, strict=True)])  # (M, 7)
        q = q[np.all((q > LIMITS.q_min) & (q < LIMITS.q_max), axis=1)]
        out.append(q)
        have += len(q)
    q_all = np.concatenate(out)
    return q_all[rng.permutation(len(q_all))[:n]]


def _center(rng: np.random.Generator) -> np.ndarray:
    """A posture near the reset posture, 0.1 rad inside the limits."""
    spread = np.array([0.7, 0.45, 0.6, 0.5, 0.9, 0.45, 1.0])
    return np.clip(HOME + rng.normal(0.0, spread), LIMITS.q_min + 0.1, LIMITS.q_max - 0.1)


def _cluster(rng: np.random.Generator) -> Callable[[int], np.ndarray]:
    """A Gaussian cluster with random orientation and axis lengths 0.01..0.3 rad."""
    mu = _center(rng)
    R, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    A = R * np.exp(rng.uniform(np.log(0.01), np.log(0.3), size=7))  # (7, 7), cov = A A^T
    return lambda m: mu + rng.normal(size=(m, 7)) @ A.T


def _curve(rng: np.random.Generator) -> Callable[[int], np.ndarray]:
    """Noisy points along a smooth curve q(s) = a + b s + c s^2 + d sin(2 pi f s), s in [-1, 1]."""
    a, b, c, d = _center(rng), rng.normal(0, 0.4, 7), rng.normal(0, 0.25, 7), rng.normal(0, 0.15, 7)
    f, noise = rng.uniform(0.5, 1.5), rng.uniform(0.01, 0.04)

    def sample(m: int) -> np.ndarray:
        s = rng.uniform(-1.0, 1.0, size=(m, 1))
        return a + b * s + c * s**2 + d * np.sin(2 * np.pi * f * s) + rng.normal(0, noise, (m, 7))

    return sample


def _split(q: np.ndarray, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Shuffle and hold out 20% of the frames."""
    idx = np.random.default_rng(seed).permutation(len(q))
    n_test = len(q) // 5
    return q[idx[n_test:]], q[idx[:n_test]]


def _timed(fit: Callable[[], T]) -> tuple[T, float, float]:
    """(result, wall seconds, CPU seconds of this process, all threads)."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fit()
    return out, time.perf_counter() - w0, time.process_time() - c0


def _bench_seed(train: np.ndarray, test: np.ndarray, seed: int) -> dict[str, float]:
    """Both fits with one seed (ours: GMMConfig(seed), scikit-learn: random_state)."""
    ours, t_ours, cpu_ours = _timed(lambda: fit_gmm(train, GMMConfig(n_components=16, seed=seed)))
    sk_model = GaussianMixture(n_components=16, covariance_type="full", random_state=seed)
    sk, t_sk, cpu_sk = _timed(lambda: sk_model.fit(train))
    info = ours.fit_info
    assert info is not None
    return {
        "time_ours_s": t_ours,
        "time_sklearn_s": t_sk,
        "cpu_ours_s": cpu_ours,
        "cpu_sklearn_s": cpu_sk,
        "heldout_ll_ours": ours.score(test),
        "heldout_ll_sklearn": float(sk.score(test)),
        "iters_ours_subsample": float(info.n_iter_subsample),
        "iters_ours_full": float(info.n_iter_full),
        "iters_sklearn": float(sk.n_iter_),
    }


def run(
    quick: bool = False, data: str | None = None, n_seeds: int = 1, threads: int = THREADS
) -> dict[str, float]:
    """Time both fits on the same split (means over n_seeds seeds); return and print the figures."""
    torch.set_num_threads(threads)
    q = np.load(data).astype(np.float64) if data else synthetic_configurations(N_QUICK if quick else N_FULL)
    train, test = _split(q)
    per_seed = []
    with threadpool_limits(limits=threads):  # scikit-learn's BLAS and OpenMP pools: same threads
        for seed in range(n_seeds):
            per_seed.append(_bench_seed(train, test, seed))
            print(f"seed {seed}: " + ", ".join(f"{k} {v:.4g}" for k, v in per_seed[-1].items()), flush=True)
    figures = {"n_train": float(len(train)), "n_test": float(len(test)), "n_seeds": float(n_seeds)}
    figures["threads"] = float(threads)
    figures |= {k: float(np.mean([r[k] for r in per_seed])) for k in per_seed[0]}
    figures["speedup"] = figures["time_sklearn_s"] / figures["time_ours_s"]
    figures["cpu_speedup"] = figures["cpu_sklearn_s"] / figures["cpu_ours_s"]
    figures["heldout_ll_diff"] = figures["heldout_ll_ours"] - figures["heldout_ll_sklearn"]
    for k, v in figures.items():
        print(f"{k:>22s}: {v:.4f}")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"{N_QUICK:,} frames instead of {N_FULL:,}")
    parser.add_argument("--data", default=None, help="an (N, 7) .npy array of frames to bench on")
    parser.add_argument("--seeds", type=int, default=1, help="fit with seeds 0..N-1 and average")
    parser.add_argument("--threads", type=int, default=THREADS, help="CPU threads for both fits")
    args = parser.parse_args()
    run(quick=args.quick, data=args.data, n_seeds=args.seeds, threads=args.threads)
