"""Benchmark: the 113 motion descriptors, batched (`descriptors_batch`) vs the per-crop loop.

Crops are smooth random joint trajectories of 30-300 frames at 15 Hz (the encoder's crop
lengths). Reports crops per second for both paths, measured in the same run, their ratio, and
the extrapolated time for 100,000 crops.

    .venv/bin/python bench/bench_descriptors.py [--quick]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from datafarm.trajectory import descriptors, descriptors_batch

FS = 15.0
MIN_LEN, MAX_LEN = 30, 300
TARGET_CROPS = 100_000


def make_crops(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n padded crops (n, 300, 7) of smooth motion (low-passed random accelerations) + lengths."""
    rng = np.random.default_rng(seed)
    acc = rng.normal(scale=0.5, size=(n, MAX_LEN, 7))
    kernel = np.hanning(15) / np.hanning(15).sum()
    acc = np.apply_along_axis(lambda x: np.convolve(x, kernel, mode="same"), 1, acc)
    v = np.cumsum(acc, axis=1) / FS
    q = np.cumsum(v, axis=1) / FS + rng.uniform(-1, 1, size=(n, 1, 7))
    return q, rng.integers(MIN_LEN, MAX_LEN + 1, size=n)


def run(quick: bool = False) -> dict[str, float]:
    n_batch, n_loop = (3_000, 300) if quick else (20_000, 2_000)
    q, lengths = make_crops(n_batch)
    t0 = time.perf_counter()
    batched = descriptors_batch(q, lengths, FS)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    looped = [descriptors(q[i, : lengths[i]], FS) for i in range(n_loop)]
    t_loop = time.perf_counter() - t0
    assert np.allclose(batched[:n_loop], [list(d.values()) for d in looped], rtol=1e-10, atol=1e-12)
    rate_batch, rate_loop = n_batch / t_batch, n_loop / t_loop
    figures = {
        "crops": float(n_batch),
        "batched_crops_per_s": rate_batch,
        "loop_crops_per_s": rate_loop,
        "speedup_vs_loop": rate_batch / rate_loop,
        "batched_s_per_100k": TARGET_CROPS / rate_batch,
        "loop_s_per_100k": TARGET_CROPS / rate_loop,
    }
    for name, value in figures.items():
        print(f"{name:>22}: {value:,.2f}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
