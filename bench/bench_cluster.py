"""Benchmark: generation throughput with 1 and 2 local processes and on a local Ray cluster, and
Ray's own overhead, to size a cluster run from measured figures.

1. Demonstrations per hour of `datafarm generate` (tray, raw, no images: the cheapest real
   attempts) with one process, `--workers 2` and `--ray local` with 2 CPUs, same seeds; the
   ratios against the one-process run (the baseline, measured in the same run).
2. Ray's overhead: starting the local cluster, starting the attempt actors (each loads
   datafarm and builds its planner hooks), and the round trip of a task that does nothing on a
   started actor, against the mean seconds of a real attempt.
3. The expected demonstrations per hour on 16 and 64 cores, from the measured per-attempt
   seconds with one core per attempt, the measured per-task overhead and the start-up costs
   (an extrapolation, labelled so: it assumes attempts do not slow each other down, which on a
   shared machine they do, see the 2-worker ratio).

    .venv/bin/python -m bench --only bench_cluster [--quick]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datafarm.pipeline.generate import generate

TASK = "tray"


def demos_per_hour(root: Path, n: int, **engine: Any) -> tuple[float, float, float]:
    """(demonstrations per hour, mean seconds per attempt summed over stages, successes per
    attempt) of one run."""
    t0 = time.perf_counter()
    out = generate(TASK, n=n, seed=0, out=root, images=False, max_attempts=n + 4, overwrite=True, **engine)
    wall = time.perf_counter() - t0
    per_attempt = float(np.mean([sum(r.seconds.values()) for r in out.attempts]))
    return 3600.0 * out.successes / wall, per_attempt, out.successes / len(out.attempts)


def ray_overhead(cpus: int) -> dict[str, float]:
    """Seconds to start a local cluster and 2 attempt actors; ms per no-op task round trip."""
    import ray

    from datafarm.pipeline.cluster import AttemptActor, connect
    from datafarm.planning.tamp import PlannerConfig

    t0 = time.perf_counter()
    connect("local", cpus)
    start_s = time.perf_counter() - t0
    try:
        from datafarm.export.formats import spec_for

        spec = spec_for("openpi", (), source_prefix="datafarm")
        remote = ray.remote(num_cpus=1)(AttemptActor)
        t0 = time.perf_counter()
        actors: list[Any] = [
            remote.remote(TASK, "raw", None, PlannerConfig(), spec, False) for _ in range(cpus)
        ]
        ray.get([a.ready.remote() for a in actors])
        actors_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        reps = 200
        for i in range(reps):
            ray.get(actors[i % len(actors)].ready.remote())
        rtt_ms = 1e3 * (time.perf_counter() - t0) / reps
    finally:
        ray.shutdown()
    return {"ray_start_s": start_s, "ray_actor_start_s": actors_s, "ray_task_round_trip_ms": rtt_ms}


def run(quick: bool = False) -> dict[str, float]:
    torch.set_num_threads(1)
    n = 2 if quick else 6
    figures: dict[str, float] = {"demonstrations": float(n)}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        one, per_attempt, success_share = demos_per_hour(root / "one", n)
        two, _, _ = demos_per_hour(root / "two", n, workers=2)
        ray2, _, _ = demos_per_hour(root / "ray", n, workers=2, ray="local")
    figures |= {
        "demos_per_hour_1_process": one,
        "demos_per_hour_2_workers": two,
        "demos_per_hour_ray_2_cpus": ray2,
        "two_workers_over_one": two / one,
        "ray_2_over_one": ray2 / one,
        "seconds_per_attempt_1_process": per_attempt,
    }
    figures |= ray_overhead(2)
    task_s = figures["ray_task_round_trip_ms"] / 1e3
    figures["ray_task_overhead_over_attempt"] = task_s / per_attempt
    figures["successes_per_attempt"] = success_share
    for cores in (16, 64):
        # Extrapolation: one attempt per core, each as long as here plus Ray's round trip.
        figures[f"expected_demos_per_hour_{cores}_cores_est"] = (
            3600.0 * cores * success_share / (per_attempt + task_s)
        )
    for k, v in figures.items():
        print(f"{k:>44}: {v:.4f}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv[1:])
