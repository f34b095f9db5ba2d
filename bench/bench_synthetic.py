"""Benchmark: synthesis of the synthetic teleoperation corpus, batched vs one episode at a time.

The differential-IK tracker rolls `batch_size` episodes out in lockstep in torch. The baseline,
measured in the same run, synthesises episodes one at a time (batch size 1) through the same
code. Both rates are per recorded frame (episodes differ in length) and per episode. Also timed:
the whole `build_corpus` (synthesis + LeRobot v2.1 writing) and, from that rate, the projected
time of the demo's corpus (300 episodes) and of the paper-sized one (4,000 episodes).

    .venv/bin/python bench/bench_synthetic.py           # 128 batched, 8 one at a time
    .venv/bin/python bench/bench_synthetic.py --quick   # 32 batched, 3 one at a time
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from datafarm.reference.synthetic import SynthConfig, build_corpus, home_pose, synthesize


def _rate(n: int, batch_size: int, seed: int, start: int = 0) -> tuple[float, int, float]:
    """(seconds, frames, episodes) of synthesising n episodes with the given batch size."""
    t0 = time.perf_counter()
    frames = sum(ep.num_frames for ep in synthesize(n, seed, start=start, batch_size=batch_size))
    return time.perf_counter() - t0, frames, float(n)


def run(quick: bool = False) -> dict[str, float]:
    """Measure and print the figures; returns them."""
    torch.set_num_threads(1)
    home_pose()  # compile the robot model once, outside the timings
    n_batched, n_single = (32, 3) if quick else (128, 8)
    cfg = SynthConfig()
    sec_b, frames_b, eps_b = _rate(n_batched, cfg.batch_size, seed=0)
    sec_1, frames_1, eps_1 = _rate(n_single, 1, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = build_corpus(Path(tmp) / "corpus", n_batched, seed=1)
        sec_w = time.perf_counter() - t0
    eps_per_s = summary.episodes / sec_w
    out = {
        "batched_episodes_per_s": eps_b / sec_b,
        "batched_frames_per_s": frames_b / sec_b,
        "single_episodes_per_s": eps_1 / sec_1,
        "single_frames_per_s": frames_1 / sec_1,
        "batched_vs_single_frames_ratio": (frames_b / sec_b) / (frames_1 / sec_1),
        "build_episodes_per_s": eps_per_s,
        "build_frames_per_s": summary.frames / sec_w,
        "mean_episode_s": summary.seconds / summary.episodes,
        "projected_300_episodes_s": 300 / eps_per_s,
        "projected_4000_episodes_s": 4000 / eps_per_s,
        "batch_size": float(cfg.batch_size),
    }
    for key, value in out.items():
        print(f"{key:>32}: {value:,.3f}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer episodes")
    run(quick=parser.parse_args().quick)
