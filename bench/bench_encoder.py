"""Benchmark: trajectory-encoder training steps and the c_traj cost the retimer calls.

1. Training at B = 128 (the paper's batch): one full step of `train_encoder`'s loop (batch
   assembly from 15 Hz episodes, features, standardisation, input noise, forward, latent sample,
   auxiliary head, loss, backward, grad clip, Adam, cosine schedule) against the same run's
   baseline of the *forward pass alone* on the same batches (batch assembly + encoder forward
   in training mode, no backward, no optimiser). The ratio says what backward and the
   optimiser add on top of the forward; ~3x is typical for a conv net.
   Crops are drawn as in training (6 per episode, U[0.4, 1.0] of 60-300-frame episodes, so
   padded batches of up to ~300 frames).
2. c_traj for 16 candidates of 60 frames (the retimer's batch): forward + backward with
   respect to waypoints q and times t, against forward only (no_grad), same run.

CPU figures use one intra-op thread (the development machine's 2 cores are shared); CUDA
figures are added when a GPU is present.

    .venv/bin/python bench/bench_encoder.py [--quick]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from datafarm.reference.encoder import TrajectoryEncoder
from datafarm.reference.latent import LatentGaussian, TrajectoryCost
from datafarm.reference.train_encoder import EncoderTrainConfig, _setup, window_batch
from datafarm.robot import HOME
from datafarm.trajectory.features import ChannelStats

FS = 15.0


def make_episodes(n: int, seed: int = 0) -> list[np.ndarray]:
    """n episodes (60-300 frames, 15 Hz) of overlapping minimum-jerk joint submovements."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = np.arange(int(rng.integers(60, 300))) / FS
        q = np.tile(HOME, (len(t), 1))
        onset = 0.0
        while onset < t[-1]:
            duration = rng.uniform(0.6, 1.6)
            u = np.clip((t - onset) / duration, 0.0, 1.0)[:, None]
            q = q + rng.normal(0.0, 0.25, 7) * (10 * u**3 - 15 * u**4 + 6 * u**5)
            onset += duration * rng.uniform(0.4, 1.0)
        out.append(q)
    return out


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Median seconds per call of fn over `repeats` calls, after 2 warm-up calls."""
    for _ in range(2):
        fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_training(device: torch.device, steps: int) -> dict[str, float]:
    """Training steps/s at B = 128 vs the forward pass alone on the same batches."""
    cfg = EncoderTrainConfig(epochs=1, steps_per_epoch=steps + 2)
    trainer, *_, first = _setup(make_episodes(80), cfg, 0.1, device)
    windows, f = first
    targets = trainer.norm.normalise(f)
    rng = np.random.default_rng(0)
    batches = [rng.choice(len(windows), 128, replace=False) for _ in range(steps + 2)]
    it = iter(batches * 2)

    def step() -> None:
        b = next(it)
        trainer.train_step(windows[b], targets[b])

    def forward() -> None:
        b = next(it)
        x, mask = window_batch(trainer.episodes, windows[b], trainer.stats, cfg.fs, device)
        with torch.no_grad():
            trainer.model(x, mask)

    t_step = _time(step, steps, device)
    it = iter(batches * 2)
    t_fwd = _time(forward, steps, device)
    mean_len = float(np.mean([windows[b, 2].max() for b in batches]))
    return {
        "train_steps_per_s": 1.0 / t_step,
        "forward_only_per_s": 1.0 / t_fwd,
        "step_over_forward": t_step / t_fwd,
        "padded_batch_frames": mean_len,
    }


def _cost(device: torch.device) -> TrajectoryCost:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    stats = ChannelStats(mean=np.zeros(28), std=rng.uniform(0.5, 2.0, 28))
    A = rng.normal(size=(16, 16))
    latent = LatentGaussian(mu=np.zeros(16), Sigma=A @ A.T / 16 + np.eye(16))
    return TrajectoryCost(TrajectoryEncoder(), stats, latent).to(device)


def bench_c_traj(device: torch.device, repeats: int) -> dict[str, float]:
    """c_traj of 16 candidates x 60 frames: forward + backward (q, t) vs forward only."""
    cost = _cost(device)
    rng = np.random.default_rng(1)
    q = torch.tensor(HOME + np.cumsum(0.02 * rng.normal(size=(16, 60, 7)), axis=1), dtype=torch.float32)
    scale = torch.tensor(rng.uniform(0.9, 1.1, 16), dtype=torch.float32)
    t = (torch.arange(60, dtype=torch.float32) / FS)[None, :] * scale[:, None]  # (16, 60) seconds
    q, t = q.to(device), t.to(device)

    def fwd() -> None:
        with torch.no_grad():
            cost.c_traj(q, t)

    def fwd_bwd() -> None:
        qg, tg = q.clone().requires_grad_(True), t.clone().requires_grad_(True)
        cost.c_traj(qg, tg).sum().backward()

    t_fwd = _time(fwd, repeats, device)
    t_both = _time(fwd_bwd, repeats, device)
    return {
        "c_traj_fwd_ms": 1e3 * t_fwd,
        "c_traj_fwd_bwd_ms": 1e3 * t_both,
        "c_traj_bwd_over_fwd": t_both / t_fwd,
    }


def run(quick: bool = False) -> dict[str, float]:
    steps, repeats = (3, 10) if quick else (12, 50)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cpu = torch.device("cpu")
        figures = {**bench_training(cpu, steps), **bench_c_traj(cpu, repeats)}
        if torch.cuda.is_available():
            cuda = torch.device("cuda")
            more = {**bench_training(cuda, 4 * steps), **bench_c_traj(cuda, repeats)}
            figures.update({f"{k}_cuda": v for k, v in more.items()})
    finally:
        torch.set_num_threads(threads)
    for name, value in figures.items():
        print(f"{name:>28}: {value:,.3f}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
