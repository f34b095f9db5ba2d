"""`datafarm replay`: play a dataset's recorded actions back, open loop, through DROID's interface.

This is the test that a dataset's labels do what they say: a policy that emits exactly the
recorded actions must reproduce the demonstration. For each episode of a dataset written by
`datafarm generate`:

1. the scene is rebuilt from the episode's generation seed (`meta/alignment.jsonl`) and the
   dataset's task (`meta/datafarm.json`);
2. the station is reset to the configuration the executor reset it to (`execution.q_start` in
   the alignment record; the first recorded joint position when a record has none) and holds
   it for the executor's preroll, as `datafarm.sim.execute.execute` started it (`start_robot`);
3. every recorded action is sent in turn at 15 Hz through `datafarm.sim.droid.run_frames`, with
   no plan and no feedback from the recording;
4. the rollout is recorded (without images) and scored with the task's rubric.

Each episode reports whether the replay succeeded, whether the recorded episode did (its
subgoals in `meta/generate_log.jsonl`; a generated dataset holds rubric successes only), the
replay's subgoals, and the joint drift |q_replay - q_recorded| (the largest joint's, per frame:
median and max over frames). `datafarm evaluate`'s replay policy reuses `replay_episode`.

`convention` replays with a wrong action convention, so that the check is seen to fail:
"absolute" sends the joint-velocity columns as absolute joint targets (how a reader that took
them for joint positions would play them), "inverted-gripper" sends 1 - gripper.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datafarm.errors import DataError, InputError
from datafarm.reference.episode import Episode
from datafarm.reference.readers import read_episodes
from datafarm.report.build import read_generate_log, read_jsonl
from datafarm.sim.droid import DroidRobot, run_frames
from datafarm.sim.execute import ExecutionConfig, start_configuration, start_robot
from datafarm.sim.recorder import Recorder, RecorderConfig
from datafarm.sim.station import Station
from datafarm.tasks.rubric import score
from datafarm.tasks.scenes import TASKS, sample_scene

CONVENTIONS = ("droid", "absolute", "inverted-gripper")


@dataclass(frozen=True)
class ReplayedEpisode:
    """One episode's replay: its index and seed, frames, the replay's and the recording's
    success, the replay's subgoals, and the joint drift (rad; max over joints, per frame)."""

    episode_index: int
    seed: int
    frames: int
    success: bool
    recorded_success: bool
    subgoals: dict[str, bool]
    drift_median: float
    drift_max: float

    @property
    def reproduced(self) -> bool:
        return self.success == self.recorded_success


@dataclass(frozen=True)
class ReplaySummary:
    """All replayed episodes of one dataset under one convention."""

    root: Path
    task: str
    convention: str
    episodes: tuple[ReplayedEpisode, ...]

    @property
    def reproduced_fraction(self) -> float:
        return float(np.mean([e.reproduced for e in self.episodes])) if self.episodes else float("nan")

    @property
    def median_drift(self) -> float:
        return float(np.median([e.drift_median for e in self.episodes])) if self.episodes else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {
            "root": str(self.root),
            "task": self.task,
            "convention": self.convention,
            "reproduced_fraction": self.reproduced_fraction,
            "median_drift": self.median_drift,
            "episodes": [asdict(e) | {"reproduced": e.reproduced} for e in self.episodes],
        }


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise DataError(f"{path}: not found (replay needs a dataset written by `datafarm generate`)")
    return read_jsonl(path)


def dataset_task(root: Path) -> str:
    """The task a generated dataset was made for (`meta/datafarm.json` config.task)."""
    path = root / "meta" / "datafarm.json"
    if not path.is_file():
        raise DataError(f"{path}: not found (replay needs a dataset written by `datafarm generate`)")
    try:
        task = json.loads(path.read_text())["config"]["task"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise DataError(f"{path}: field 'config.task' missing or not valid JSON") from None
    if task not in TASKS:
        raise DataError(f"{path}: config.task {task!r} is not a task ({list(TASKS)})")
    return str(task)


def episode_starts(root: Path) -> dict[int, tuple[int, np.ndarray | None]]:
    """episode_index -> (generation seed, the reset configuration (7,) or None), from
    `meta/alignment.jsonl`."""
    path = root / "meta" / "alignment.jsonl"
    out: dict[int, tuple[int, np.ndarray | None]] = {}
    for i, row in enumerate(_jsonl(path), start=1):
        if "episode_index" not in row or "seed" not in row:
            raise DataError(f"{path}: line {i}: fields 'episode_index' and 'seed' are needed")
        q = (row.get("execution") or {}).get("q_start")
        if q is not None and (len(q) != 7 or not all(isinstance(v, int | float) for v in q)):
            raise DataError(f"{path}: line {i}: field 'execution.q_start' must be 7 numbers")
        out[int(row["episode_index"])] = (int(row["seed"]), None if q is None else np.asarray(q, float))
    return out


def recorded_subgoals(root: Path) -> dict[int, dict[str, bool]]:
    """seed -> the recorded rubric subgoals of each successful attempt (`meta/generate_log.jsonl`;
    empty when the dataset has no log)."""
    path = root / "meta" / "generate_log.jsonl"
    if not path.is_file():
        return {}
    rows = [r for r in read_generate_log(path) if r["outcome"] == "success"]
    return {int(r["seed"]): dict(r.get("subgoals", {})) for r in rows}


def _episode_index(ep: Episode) -> int:
    match = re.search(r"ep(\d+)$", ep.source)
    if match is None:
        raise DataError(f"episode {ep.source!r}: cannot tell its episode index")
    return int(match.group(1))


def _sender(robot: DroidRobot, convention: str) -> Callable[[np.ndarray], None]:
    if convention == "droid":
        return robot.command
    if convention == "absolute":
        return lambda a: robot.set_target(a[:7], float(a[7]))
    return lambda a: robot.command(np.concatenate([a[:7], [1.0 - a[7]]]))


def replay_episode(
    ep: Episode,
    task: str,
    seed: int,
    convention: str = "droid",
    q_start: np.ndarray | None = None,
    config: ExecutionConfig | None = None,
) -> tuple[Episode, dict[str, bool]]:
    """Replay one recorded episode's actions open loop (module docstring) from reset
    configuration q_start (7,) (default: the first recorded joint position, in float32);
    returns the replay's recorded episode and its rubric subgoals."""
    if convention not in CONVENTIONS:
        raise InputError(f"--convention must be one of {list(CONVENTIONS)}, got {convention!r}")
    if ep.actions is None or ep.actions.shape[1] != 8:
        raise DataError(f"episode {ep.source!r}: field 'actions' must be (T, 8) to be replayed")
    actions = np.asarray(ep.actions, dtype=np.float64)
    station = Station(sample_scene(task, seed).objects)
    q0 = start_configuration(ep.joint_position[0]) if q_start is None else q_start
    robot = start_robot(station, q0, config or ExecutionConfig())
    with Recorder(station, ep.instruction, ep.source, RecorderConfig(images=False)) as rec:
        run_frames(robot, rec, lambda k: actions[k], ep.num_frames, apply=_sender(robot, convention))
        replayed = rec.finish()
    return replayed.episode, dict(score(task, replayed.trace).subgoals)


def replay_dataset(
    root: str | Path,
    episodes: Iterable[int] | None = None,
    convention: str = "droid",
    progress: Callable[[ReplayedEpisode], None] | None = None,
) -> ReplaySummary:
    """Replay the episodes (default: all) of the generated dataset at `root`."""
    root = Path(root)
    if convention not in CONVENTIONS:
        raise InputError(f"--convention must be one of {list(CONVENTIONS)}, got {convention!r}")
    task, starts, recorded = dataset_task(root), episode_starts(root), recorded_subgoals(root)
    wanted = None if episodes is None else set(episodes)
    missing = sorted((wanted or set()) - set(starts))
    if missing:
        raise InputError(f"{root}: no episode {missing[0]} (the dataset has {len(starts)})")
    out = []
    for ep in read_episodes(root):
        index = _episode_index(ep)
        if wanted is not None and index not in wanted:
            continue
        if index not in starts:
            raise DataError(f"{root / 'meta' / 'alignment.jsonl'}: no seed for episode {index}")
        seed, q_start = starts[index]
        result = _compare(ep, index, seed, q_start, task, convention, recorded)
        out.append(result)
        if progress is not None:
            progress(result)
    return ReplaySummary(root, task, convention, tuple(out))


def _compare(
    ep: Episode,
    index: int,
    seed: int,
    q_start: np.ndarray | None,
    task: str,
    convention: str,
    recorded: Mapping[int, dict[str, bool]],
) -> ReplayedEpisode:
    replayed, subgoals = replay_episode(ep, task, seed, convention, q_start)
    drift = np.abs(replayed.joint_position - ep.joint_position).max(axis=1)  # (T,)
    goals = recorded.get(seed)
    recorded_success = all(goals.values()) if goals else True  # only successes are written
    return ReplayedEpisode(
        index, seed, ep.num_frames, all(subgoals.values()), recorded_success, subgoals,
        float(np.median(drift)), float(drift.max()),
    )  # fmt: skip
