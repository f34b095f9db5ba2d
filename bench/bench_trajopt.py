"""Motion-layer benchmark: batched trajectory optimisation, feasibility checks and raw timing.

Figures (all measured in this run, on this machine's CPU):
- trajopt seconds per segment with the default B = 6 seeds (box between start and goal), and the
  same problem with B = 1 seed (baseline); `trajopt_per_seed_speedup` = 6 * t(B=1) / t(B=6), how
  much cheaper a seed is inside a batch;
- feasibility checks per second of the raw-timed result (limits at <= 2 ms, collisions at
  <= 0.01 rad joint steps) and of the untimed waypoints (positions and collisions only);
- raw-timing calls per second, and the timed segment's duration (TiPToP's dilation factor 0.2).

    .venv/bin/python bench/bench_trajopt.py [--quick]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from datafarm.planning.feasibility import check_trajectory
from datafarm.planning.geometry import make_primitives, table_halfspace
from datafarm.planning.timing import TimingConfig, time_scale
from datafarm.planning.trajopt import TrajOptConfig, optimize_trajectory
from datafarm.robot import HOME, fk, ik
from datafarm.robot.spheres import robot_spheres


def _ik_near(p: list[float], ref: torch.Tensor) -> torch.Tensor:
    T = fk(ref).clone()
    T[:3, 3] = torch.tensor(p, dtype=torch.float64)
    q, ok = ik(T[None], 12)
    q = q[0][ok[0]]
    return q[torch.argmin(torch.linalg.vector_norm(q - ref, dim=1))]


def _problem():
    home = torch.tensor(np.asarray(HOME))
    qa, qb = _ik_near([0.5, 0.3, 0.15], home), _ik_near([0.5, -0.3, 0.15], home)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.58, 0.0, 0.15], dtype=torch.float64)
    scene = make_primitives(boxes=[(T, torch.tensor([0.05, 0.05, 0.15]))], halfspaces=[table_halfspace()])
    return qa, qb, scene


def _best_time(fn: Callable[[], object], reps: int) -> float:
    """Smallest wall time (s) of `reps` calls after one warm-up call (the machine is shared)."""
    fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def run(quick: bool = False) -> dict[str, float]:
    torch.set_num_threads(1)
    robot_spheres()  # generated once per process (~10 s); not part of any timing
    qa, qb, scene = _problem()
    iters = 40 if quick else 120
    reps = 1 if quick else 3
    batch = TrajOptConfig(num_seeds=6, iterations=iters)
    single = TrajOptConfig(num_seeds=1, iterations=iters)
    t_batch = _best_time(lambda: optimize_trajectory(qa, qb, scene, batch), reps)
    t_single = _best_time(lambda: optimize_trajectory(qa, qb, scene, single), reps)
    result = optimize_trajectory(qa, qb, scene, batch)
    timed = time_scale(result.q.numpy(), TimingConfig())
    n_checks = 3 if quick else 10
    t_check = _best_time(lambda: check_trajectory(timed.q, timed.t, scene), n_checks)
    t_check_path = _best_time(
        lambda: check_trajectory(result.q, result.t, scene, check_derivatives=False), n_checks
    )
    t_timing = _best_time(lambda: time_scale(result.q.numpy()), n_checks)
    report = check_trajectory(timed.q, timed.t, scene)
    figures = {
        "trajopt_iterations": float(iters),
        "trajopt_s_per_segment_B6": t_batch,
        "trajopt_s_per_segment_B1": t_single,
        "trajopt_per_seed_speedup": 6 * t_single / t_batch,
        "trajopt_success": float(result.success),
        "feasibility_checks_per_s_timed": 1.0 / t_check,
        "feasibility_checks_per_s_path": 1.0 / t_check_path,
        "feasibility_samples_timed": float(report.num_collision_samples + report.num_derivative_samples),
        "timing_calls_per_s": 1.0 / t_timing,
        "timed_duration_s": timed.duration,
        "timed_max_velocity_ratio": report.max_velocity_ratio,
        "timed_feasible": float(report.feasible),
    }
    for key, value in figures.items():
        print(f"{key:34s} {value:10.4g}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
