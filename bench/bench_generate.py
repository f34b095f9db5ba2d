"""Bench of the raw-TAMP pipeline: planning success, execution success, seconds per stage.

For each task and generation seed: plan (`plan_task`), then execute the solved plan twice on a
fresh station, once recording without images (the baseline, scored with the rubric) and, for
the first `image_seeds` seeds, once more with the three cameras (for the render time and the
ratio of execution wall time with images to without); the write stage is timed by writing the
successes into a v2.1 dataset in a temporary folder. Targets (issue 4): >= 98 % of scenes
solved, >= 95 % of solved plans executed successfully. Printed: per task the planning success,
execution success, mean seconds per attempt for plan / execute / render / write, and the
same-run ratio of execution wall time with images to without.

    .venv/bin/python bench/bench_generate.py            # 50 seeds per task
    .venv/bin/python bench/bench_generate.py --quick    # 5 seeds per task
    .venv/bin/python bench/bench_generate.py --tasks plate --seeds 50   # one task (run tasks in parallel)
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from datafarm.export.lerobot import DatasetSpec, LeRobotWriter
from datafarm.planning.tamp import PlanFailure, plan_task
from datafarm.sim.execute import execute
from datafarm.sim.recorder import IMAGE_FEATURES, RecorderConfig
from datafarm.sim.station import Station
from datafarm.tasks.rubric import score
from datafarm.tasks.scenes import TASKS, generation_seeds, sample_scene


def bench_task(task: str, seeds: range, root: Path, image_seeds: int = 3) -> dict[str, float]:
    """Figures of one task over `seeds` (see the module docstring)."""
    spec = DatasetSpec(image_keys=tuple(IMAGE_FEATURES.values()), cartesian=True)
    writer = LeRobotWriter(root / task, spec)
    plan_s, exec_s, render_s, write_s, plain_s, imaged_plain_s = [], [], [], [], [], []
    solved = succeeded = 0
    reasons: dict[str, int] = {}
    for i, seed in enumerate(seeds):
        scene = sample_scene(task, seed)
        t0 = time.perf_counter()
        result = plan_task(scene)
        plan_s.append(time.perf_counter() - t0)
        if isinstance(result, PlanFailure):
            reasons[result.reason] = reasons.get(result.reason, 0) + 1
            print(f"{task} seed {seed}: {result.reason}: {result.detail}", flush=True)
            continue
        solved += 1
        plain = execute(
            Station(scene.objects), result.plan, scene.instruction, recorder=RecorderConfig(images=False)
        )
        plain_s.append(plain.wall_seconds)
        ok = plain.failure is None and score(task, plain.recording.trace).success
        if i < image_seeds:
            ex = execute(
                Station(scene.objects), result.plan, scene.instruction, recorder=RecorderConfig(images=True)
            )
            exec_s.append(ex.wall_seconds - ex.render_seconds)
            render_s.append(ex.render_seconds)
            imaged_plain_s.append(plain.wall_seconds)
            if ok:
                t1 = time.perf_counter()
                writer.add_episode(ex.recording.episode, images=ex.recording.images)
                write_s.append(time.perf_counter() - t1)
        if ok:
            succeeded += 1
        else:
            kind = plain.failure.kind if plain.failure is not None else "rubric"
            reasons[f"execution {kind}"] = reasons.get(f"execution {kind}", 0) + 1
            print(f"{task} seed {seed}: execution {kind}", flush=True)
        print(f"{task} seed {seed}: plan {plan_s[-1]:.1f} s, execute {plain.wall_seconds:.1f} s", flush=True)
    n = len(seeds)
    out = {
        f"{task}_planning_success": solved / n,
        f"{task}_execution_success_of_solved": succeeded / solved if solved else float("nan"),
        f"{task}_plan_s": float(np.mean(plan_s)),
        f"{task}_plan_s_max": float(np.max(plan_s)),
        f"{task}_execute_no_images_s": float(np.mean(plain_s)) if plain_s else float("nan"),
        f"{task}_execute_s": float(np.mean(exec_s)) if exec_s else float("nan"),
        f"{task}_render_s": float(np.mean(render_s)) if render_s else float("nan"),
        f"{task}_write_s": float(np.mean(write_s)) if write_s else float("nan"),
        f"{task}_exec_images_vs_plain_ratio": (
            float(np.sum(np.add(exec_s, render_s)) / np.sum(imaged_plain_s))
            if imaged_plain_s
            else float("nan")
        ),
    }
    print(f"{task}: failures {reasons}")
    return out


def run(
    quick: bool = False, tasks: tuple[str, ...] = TASKS, num_seeds: int | None = None
) -> dict[str, float]:
    """Bench every task over 5 (quick) or 50 generation seeds from 0; prints and returns the figures."""
    torch.set_num_threads(1)
    seeds = generation_seeds(num_seeds or (5 if quick else 50))
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            figures |= bench_task(task, seeds, Path(tmp))
    for key, value in figures.items():
        print(f"{key:45s} {value:10.3f}")
    return figures


def _arg(name: str) -> str | None:
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else None


if __name__ == "__main__":
    tasks_arg, seeds_arg = _arg("--tasks"), _arg("--seeds")
    run(
        quick="--quick" in sys.argv,
        tasks=tuple(tasks_arg.split(",")) if tasks_arg else TASKS,
        num_seeds=int(seeds_arg) if seeds_arg else None,
    )
