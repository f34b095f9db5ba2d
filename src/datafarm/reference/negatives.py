"""Planner negatives: raw-planner trajectories written as a dataset (`datafarm negatives`).

The authors' shipped encoder was trained with a Fisher discriminant against planner output
(issue 21; provenance of the released checkpoint as recorded by ``abhaybd/DataFarm-PyRoki``,
``src/datafarm_pyroki/assets/provenance.json``: "fingerprint regression + Fisher discriminant
(within/between latent scatter) on balanced DROID/cuTAMP batches"). This module makes the
planner side of those batches: for seeded scenes of each task the raw planner (no alignment
hooks, `plan_task` with the default `PlannerConfig`) is run, and the plan is written, not
executed or rendered, as one episode of our LeRobot layout:

- every `ArmSegment` is placed on one time line after the previous step;
- a `GripperStep` holds the arm still for its ``settle`` seconds while the gripper position
  moves linearly from its previous value to the commanded one;
- the time line is resampled to 15 Hz (`datafarm.reference.episode.resample`); actions are
  DROID's convention (`droid_actions`), the gripper position serving as the trigger.

The dataset's provenance (``meta/datafarm.json``) records the tasks, the seeds
planned, the planner configuration and the failures by reason; it is rewritten after every
episode with ``"complete": false`` until the run ends.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datafarm.errors import ConfigError, InputError
from datafarm.rates import F_HZ
from datafarm.reference.episode import Episode, resample
from datafarm.reference.synthetic import droid_actions
from datafarm.trajectory.plan import ArmSegment, GripperStep

SOURCE_PREFIX = "negatives"
DESCRIPTION = "raw-planner trajectories (planned, not executed), the negatives of `datafarm fit --negatives`"
# Seeds of negatives start here unless told otherwise, away from `datafarm generate`'s seed 0 ..
DEFAULT_FIRST_SEED = 100_000


def plan_timeline(steps: Sequence[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plan's steps (ArmSegment / GripperStep) on one time line -> (t (K,), q (K, 7), g (K,)).

    Arm segments follow each other (a segment's first knot, equal to the previous end, is
    dropped); a gripper step adds one knot ``settle`` s later with the arm still and the gripper
    at its commanded position. t is strictly increasing from 0.
    """
    ts: list[np.ndarray] = []
    qs: list[np.ndarray] = []
    gs: list[np.ndarray] = []
    t_end, g_now = 0.0, 0.0
    for step in steps:
        if isinstance(step, ArmSegment):
            t = np.asarray(step.t, dtype=np.float64)
            q = np.asarray(step.q, dtype=np.float64)
            keep = slice(1, None) if ts else slice(None)
            ts.append(t_end + (t - t[0])[keep])
            qs.append(q[keep])
            gs.append(np.full(len(ts[-1]), g_now))
            t_end = float(ts[-1][-1]) if len(ts[-1]) else t_end
        elif isinstance(step, GripperStep):
            if not qs:
                raise InputError("plan_timeline: a gripper step before the first arm segment")
            g_now = float(step.position)
            ts.append(np.array([t_end + max(float(step.settle), 1.0 / F_HZ)]))
            qs.append(qs[-1][-1:].copy() if len(qs[-1]) else np.concatenate(qs)[-1:])
            gs.append(np.array([g_now]))
            t_end = float(ts[-1][0])
    t_all, q_all, g_all = np.concatenate(ts), np.concatenate(qs), np.concatenate(gs)
    assert q_all.shape == (len(t_all), 7) and np.all(np.diff(t_all) > 0)
    return t_all, q_all, g_all


def plan_episode(steps: Sequence[Any], source: str, instruction: str = "", fs: float = F_HZ) -> Episode:
    """One plan (its steps) as a 15 Hz `Episode` with DROID-convention actions (see module doc)."""
    t, q, g = plan_timeline(steps)
    ep15 = resample(Episode(q, g, t, instruction=instruction, source=source), fs)
    q15, g15 = np.asarray(ep15.joint_position), np.asarray(ep15.gripper_position)
    return Episode(
        q15, g15, ep15.timestamp - ep15.timestamp[0], instruction, source, actions=droid_actions(q15, g15)
    )


@dataclass(frozen=True)
class NegativesSummary:
    """What `build_negatives` wrote: episodes per task, seeds planned and failures by reason."""

    root: Path
    episodes: dict[str, int]
    seeds: dict[str, list[int]]
    failures: dict[str, int]
    frames: int
    wall_s: float

    def line(self) -> str:
        per_task = ", ".join(f"{k} {v}" for k, v in self.episodes.items())
        fail = sum(self.failures.values())
        return (
            f"wrote {sum(self.episodes.values())} raw-planner episodes ({per_task}; {fail} seeds "
            f"failed to plan), {self.frames:,} frames, to {self.root} in {self.wall_s:.1f} s"
        )


def _plan_one(task: str, seed: int, planner: Any) -> tuple[Episode | None, str]:
    """Plan one seeded scene raw -> (episode, "") or (None, failure reason)."""
    from datafarm.planning.tamp import PlanFailure, plan_task
    from datafarm.tasks.scenes import sample_scene

    scene = sample_scene(task, seed)
    result = plan_task(scene, planner)
    if isinstance(result, PlanFailure):
        return None, result.reason
    source = f"{SOURCE_PREFIX}:{task}:raw:seed{seed:06d}"
    return plan_episode(result.plan.steps, source, scene.instruction), ""


def _provenance(
    tasks: Sequence[str],
    n: int,
    first_seed: int,
    seeds: dict[str, list[int]],
    failures: dict[str, int],
    planner: Any,
    complete: bool,
) -> dict[str, Any]:
    """The dataset's ``meta/datafarm.json``; ``complete`` is False until the last task is done."""
    return {
        "negatives": True,
        "description": DESCRIPTION,
        "mode": "raw",
        "tasks": list(tasks),
        "n_per_task": n,
        "first_seed": first_seed,
        "seeds": seeds,
        "failures": failures,
        "planner": asdict(planner),
        "fs": F_HZ,
        "complete": complete,
    }


def build_negatives(
    out: str | Path,
    tasks: Sequence[str],
    n: int,
    first_seed: int = DEFAULT_FIRST_SEED,
    *,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int], None] | None = None,
) -> NegativesSummary:
    """Plan n raw trajectories per task over seeds first_seed, first_seed + 1, ... and write them.

    A seed whose plan fails is counted and the next one tried, at most ``max_attempts``
    (default 4 n) per task. progress(task, episodes written so far) after each episode.
    """
    from datafarm.export.lerobot import DatasetSpec, LeRobotWriter, check_dataset_root
    from datafarm.planning.tamp import PlannerConfig
    from datafarm.tasks.scenes import TASKS

    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        raise InputError(f"tasks must be a non-empty subset of {list(TASKS)}, got {list(tasks)}")
    if n < 1 or first_seed < 0:
        raise ConfigError(f"n must be >= 1 and the first seed >= 0, got {n}, {first_seed}")
    attempts = max_attempts or 4 * n
    check_dataset_root(Path(out), overwrite)
    planner = PlannerConfig()
    t0 = time.perf_counter()
    seeds: dict[str, list[int]] = {t: [] for t in tasks}
    failures: dict[str, int] = {}
    writer: LeRobotWriter | None = None
    for task in tasks:
        for seed in range(first_seed, first_seed + attempts):
            if len(seeds[task]) == n:
                break
            ep, reason = _plan_one(task, seed, planner)
            if ep is None:
                failures[f"{task}:{reason}"] = failures.get(f"{task}:{reason}", 0) + 1
                continue
            if writer is None:
                spec = DatasetSpec(source_prefix=SOURCE_PREFIX)
                writer = LeRobotWriter(out, spec, overwrite=overwrite)
            writer.add_episodes([ep])
            seeds[task].append(seed)
            writer.write_provenance(_provenance(tasks, n, first_seed, seeds, failures, planner, False))
            if progress is not None:
                progress(task, len(seeds[task]))
    if writer is None:
        raise InputError(f"{out}: no seed of {list(tasks)} planned; nothing written ({failures})")
    writer.write_provenance(_provenance(tasks, n, first_seed, seeds, failures, planner, True))
    frames = writer.total_frames
    counts = {t: len(s) for t, s in seeds.items()}
    return NegativesSummary(Path(out), counts, seeds, failures, frames, time.perf_counter() - t0)


__all__ = [
    "DEFAULT_FIRST_SEED",
    "DESCRIPTION",
    "SOURCE_PREFIX",
    "NegativesSummary",
    "build_negatives",
    "plan_episode",
    "plan_timeline",
]
