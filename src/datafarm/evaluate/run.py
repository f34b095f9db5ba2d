"""`datafarm evaluate`: trials of one policy on one task, scored, with videos, resumable.

A run lives in `OUT/<task>/<policy label>/` (the label: `name` when given, else the policy's kind
and address or folder, e.g. `ws-gpu-box_8000`): `config.json` (the settings), `trials/NNNN.json`
(one per trial, written whole through a temporary name: the trial index, scene seed, the
replayed episode if any, status "ok" or "failed" with its reason, the subgoals met, success,
progress, steps (15 Hz frames), policy requests, wall and policy seconds, the video's path)
and `videos/NNNN.mp4` (the exterior camera, 7.5 fps by default: `video_every`). A trial whose
file exists is not run again (`retry_failed` re-runs the failed ones), so the same command
resumes an interrupted run and a larger --trials extends it; other settings are refused, naming
them. A served policy is known only by its address, so two checkpoints served in turn at one
address share a folder (the second would resume the first's trials): `name` tells them apart,
and with it a run resumes under the name even when the server comes back on another address.

The trials' scenes: evaluation seeds (`tasks.scenes.evaluation_seeds`, from `first_trial` on)
for a served or LeRobot policy; the recorded episodes' own seeds and starts for a replay policy,
or for any policy given `scenes=DATASET` (how a served replay is checked: `datafarm serve
--policy replay:DATASET` and `datafarm evaluate --policy ws://... --scenes DATASET`).

`OUT/summary.json` and `OUT/summary.md` are rebuilt from every run under OUT after each run: per
task and policy, trials, failed trials, success and progress (%) each with a 95 % Wilson interval
(`evaluate.stats`). A failed trial counts as unsuccessful with progress 0 (the policy did not
complete the task), and is counted in its own column; progress is the mean fraction of subgoals
met, its interval Wilson's over the number of trials (subgoals of one trial are not independent).
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datafarm.errors import ConfigError, DataError, InputError, OutputError, PolicyError
from datafarm.evaluate.env import EVAL_SUBGOALS, EVAL_TASKS, EnvConfig, Rollout, rollout
from datafarm.evaluate.policies import (
    REPLAY_CONVENTIONS,
    Policy,
    PolicySpec,
    check_available,
    load_policy,
    parse_policy,
)
from datafarm.evaluate.stats import wilson_interval
from datafarm.jsonutil import check_output_dir, write_json_atomic
from datafarm.pipeline.replay import dataset_task, episode_starts
from datafarm.rates import F_HZ
from datafarm.tasks.scenes import evaluation_seeds

RESUME_FIELDS = ("task", "policy", "scenes", "convention", "first_trial", "open_loop_horizon", "max_frames")
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")  # a --name: one file-name-safe folder


@dataclass(frozen=True)
class EvaluateConfig:
    """One run's settings (module docstring). task None: the replay or scenes dataset's task."""

    policy: str
    task: str | None = None
    trials: int = 20
    first_trial: int = 0
    scenes: str | None = None
    convention: str = "droid"
    open_loop_horizon: int = 8
    max_frames: int | None = None
    video: bool = True
    video_every: int = 2
    workers: int = 1
    retry_failed: bool = False
    name: str | None = None  # the run's folder label (the policy's own label when None)

    def __post_init__(self) -> None:
        parse_policy(self.policy)  # InputError naming --policy
        if self.name is not None and not NAME_PATTERN.fullmatch(self.name):
            raise InputError(
                f"--name must be letters, digits, '.', '_' or '-' (not starting with '.'), got {self.name!r}"
            )
        if self.trials < 1 or self.first_trial < 0 or self.workers < 1:
            raise ConfigError("need --trials >= 1, --first-trial >= 0 and --workers >= 1")
        if self.task is not None and self.task not in EVAL_TASKS:
            raise InputError(f"--task must be one of {list(EVAL_TASKS)}, got {self.task!r}")
        if self.convention not in REPLAY_CONVENTIONS:
            raise InputError(
                f"--convention must be one of {list(REPLAY_CONVENTIONS)}, got {self.convention!r}"
            )
        if self.convention != "droid" and parse_policy(self.policy).kind != "replay":
            raise InputError("--convention applies to replay:DATASET policies only")

    @property
    def spec(self) -> PolicySpec:
        return parse_policy(self.policy)

    def env(self) -> EnvConfig:
        return EnvConfig(self.open_loop_horizon, self.max_frames, self.video, self.video_every)


@dataclass(frozen=True)
class TrialSpec:
    """One trial: its index, scene seed, start (7 values) or None, the replayed episode or None."""

    index: int
    seed: int
    q_start: tuple[float, ...] | None
    episode_index: int | None


def scene_dataset(cfg: EvaluateConfig) -> str | None:
    """The dataset whose recorded scenes the trials use (module docstring), or None."""
    if cfg.scenes is not None:
        return cfg.scenes
    return cfg.spec.target if cfg.spec.kind == "replay" else None


def resolve_task(cfg: EvaluateConfig) -> str:
    """The task: --task, checked against the scenes dataset's task when there is one."""
    root = scene_dataset(cfg)
    if root is None:
        if cfg.task is None:
            raise InputError("--task is needed (plate, tray, sort or cloth)")
        return cfg.task
    task = dataset_task(Path(root))
    if cfg.task is not None and cfg.task != task:
        raise InputError(f"--task {cfg.task} but {root} holds {task} demonstrations")
    return task


def plan_trials(cfg: EvaluateConfig) -> list[TrialSpec]:
    """The trials of a run, in order (module docstring)."""
    root = scene_dataset(cfg)
    if root is None:
        return [
            TrialSpec(i, s, None, None) for i, s in enumerate(evaluation_seeds(cfg.trials, cfg.first_trial))
        ]
    starts = sorted(episode_starts(Path(root)).items())[cfg.first_trial : cfg.first_trial + cfg.trials]
    return [
        TrialSpec(i, seed, None if q is None else tuple(float(v) for v in q), index)
        for i, (index, (seed, q)) in enumerate(starts)
    ]


def run_dir(out: Path, task: str, cfg: EvaluateConfig) -> Path:
    label = (cfg.name or cfg.spec.name) + ("" if cfg.convention == "droid" else f"-{cfg.convention}")
    return out / task / label


def _settings(cfg: EvaluateConfig, task: str) -> dict[str, Any]:
    return asdict(cfg) | {"task": task}


def check_resume(folder: Path, settings: dict[str, Any]) -> None:
    """DataError when `folder` holds a run with other settings (RESUME_FIELDS), naming them."""
    path = folder / "config.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise DataError(f"{path}: not valid JSON") from None
    served_by_name = settings.get("name") is not None and parse_policy(settings["policy"]).kind == "ws"
    fields = [k for k in RESUME_FIELDS if not (served_by_name and k == "policy")]  # its address may change
    diffs = [f"{k} ({old.get(k)!r} there, {settings[k]!r} now)" for k in fields if old.get(k) != settings[k]]
    if diffs:
        raise DataError(f"{folder}: holds an evaluation with other settings: {'; '.join(diffs)}")


def trial_path(folder: Path, index: int) -> Path:
    return folder / "trials" / f"{index:04d}.json"


def pending_trials(folder: Path, trials: list[TrialSpec], retry_failed: bool) -> list[TrialSpec]:
    """The trials without a result on disk (and the failed ones, when retry_failed)."""
    out = []
    for t in trials:
        path = trial_path(folder, t.index)
        if path.is_file():
            try:
                status = json.loads(path.read_text()).get("status")
            except json.JSONDecodeError:
                status = None  # unreadable: run it again
            if status == "ok" or (status == "failed" and not retry_failed):
                continue
        out.append(t)
    return out


def trial_record(t: TrialSpec, task: str, policy: str, result: Rollout | str, wall: float) -> dict[str, Any]:
    """What `trials/NNNN.json` holds for a finished rollout or a failure's reason."""
    base = {
        "trial": t.index,
        "task": task,
        "policy": policy,
        "seed": t.seed,
        "episode_index": t.episode_index,
    }
    if isinstance(result, str):
        goals = dict.fromkeys(EVAL_SUBGOALS[task], False)
        return base | {"status": "failed", "reason": result, "subgoals": goals, "success": False,
                       "progress": 0.0, "steps": None, "requests": None, "wall_s": wall, "policy_s": None,
                       "video": None}  # fmt: skip
    return base | {"status": "ok", "reason": None, "subgoals": result.subgoals, "success": result.success,
                   "progress": result.progress, "steps": result.episode.num_frames,
                   "requests": result.requests, "wall_s": wall, "policy_s": result.policy_seconds,
                   "video": None}  # fmt: skip


class _Trials:
    """Runs trials with one policy, connected lazily and again after a failure."""

    def __init__(self, cfg: EvaluateConfig, task: str, folder: Path) -> None:
        self.cfg, self.task, self.folder = cfg, task, folder
        self.policy: Policy | None = None

    def run(self, t: TrialSpec) -> dict[str, Any]:
        start = time.perf_counter()
        result: Rollout | str
        try:
            if self.policy is None:
                self.policy = load_policy(self.cfg.spec, self.cfg.convention)
            q0 = None if t.q_start is None else np.asarray(t.q_start)
            result = rollout(self.task, t.seed, self.policy.infer, self.cfg.env(), q0)
        except (PolicyError, InputError) as exc:
            result = str(exc)
            self.close()  # a server that failed once is connected afresh for the next trial
        record = trial_record(t, self.task, self.cfg.policy, result, time.perf_counter() - start)
        if isinstance(result, Rollout) and result.video is not None:
            from datafarm.evaluate.video import write_mp4

            fps = F_HZ / self.cfg.video_every
            video = write_mp4(result.video, self.folder / "videos" / f"{t.index:04d}.mp4", fps)
            record["video"] = str(video.relative_to(self.folder))
        write_json_atomic(trial_path(self.folder, t.index), record)
        return record

    def close(self) -> None:
        if self.policy is not None:
            self.policy.close()
        self.policy = None


_WORKER: dict[str, _Trials] = {}


def _init_worker(cfg: EvaluateConfig, task: str, folder: Path) -> None:
    import signal

    import torch

    from datafarm.procs import die_with_parent

    die_with_parent()  # a parent killed with SIGKILL takes us with it (datafarm.procs)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent stops us
    torch.set_num_threads(1)
    _WORKER["trials"] = _Trials(cfg, task, folder)


def _worker_trial(t: TrialSpec) -> dict[str, Any]:
    return _WORKER["trials"].run(t)


def _records(cfg: EvaluateConfig, task: str, folder: Path, todo: list[TrialSpec]) -> Iterator[dict[str, Any]]:
    """Trial records as they finish: here one by one, or by cfg.workers spawned processes."""
    if cfg.workers == 1 or len(todo) <= 1:
        runner = _Trials(cfg, task, folder)
        try:
            yield from (runner.run(t) for t in todo)
        finally:
            runner.close()
        return
    import multiprocessing

    pool = multiprocessing.get_context("spawn").Pool(
        min(cfg.workers, len(todo)), _init_worker, (cfg, task, folder)
    )
    try:
        yield from pool.imap_unordered(_worker_trial, todo, chunksize=1)
    finally:
        pool.terminate()
        pool.join()


@dataclass(frozen=True)
class RunSummary:
    """One task/policy's figures (module docstring); intervals are (low, high) fractions."""

    task: str
    policy: str
    folder: str
    trials: int
    failed: int
    successes: int
    success: float
    success_ci: tuple[float, float]
    progress: float
    progress_ci: tuple[float, float]
    subgoal_rates: dict[str, float]
    failures: dict[str, int]
    wall_s_mean: float


def summarise(folder: Path, records: list[dict[str, Any]], task: str, policy: str) -> RunSummary:
    """The figures of one run's trial records."""
    n = len(records)
    wins = sum(bool(r["success"]) for r in records)
    progress = float(np.mean([r["progress"] for r in records])) if n else 0.0
    reasons: dict[str, int] = {}
    for r in records:
        if r["status"] == "failed":
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    rates = {
        g: float(np.mean([r["subgoals"][g] for r in records])) if n else 0.0 for g in EVAL_SUBGOALS[task]
    }
    return RunSummary(
        task, policy, str(folder), n, sum(reasons.values()), wins, wins / n if n else 0.0,
        wilson_interval(wins / n if n else 0.0, n), progress, wilson_interval(progress, n), rates, reasons,
        float(np.mean([r["wall_s"] for r in records])) if n else 0.0,
    )  # fmt: skip


def read_records(folder: Path) -> list[dict[str, Any]]:
    """Every trial record of a run, by trial index; DataError naming a file that is not JSON."""
    out = []
    for path in sorted((folder / "trials").glob("[0-9]*.json")):
        try:
            out.append(json.loads(path.read_text()))
        except json.JSONDecodeError:
            raise DataError(f"{path}: not valid JSON (delete it to run the trial again)") from None
    return out


def summary_table(rows: list[RunSummary]) -> str:
    """A markdown table of runs: success and progress in % with 95 % Wilson intervals."""
    lines = [
        "| task | policy | trials | failed | success % (95 % CI) | progress % (95 % CI) |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        s, p = r.success_ci, r.progress_ci
        lines.append(
            f"| {r.task} | {r.policy} | {r.trials} | {r.failed} | {100 * r.success:.0f} ({100 * s[0]:.0f}-"
            f"{100 * s[1]:.0f}) | {100 * r.progress:.1f} ({100 * p[0]:.0f}-{100 * p[1]:.0f}) |"
        )
    return "\n".join(lines) + "\n"


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from None


def write_summary(out: Path) -> list[RunSummary]:
    """Rebuild OUT/summary.json and OUT/summary.md from every run folder under OUT."""
    rows = []
    for cfg_path in sorted(out.glob("*/*/config.json")):
        folder = cfg_path.parent
        settings = json.loads(cfg_path.read_text())
        rows.append(summarise(folder, read_records(folder), settings["task"], folder.name))
    write_json_atomic(out / "summary.json", {"runs": [asdict(r) for r in rows]})
    _write_text_atomic(out / "summary.md", "# datafarm evaluate\n\n" + summary_table(rows))
    return rows


def evaluate(
    cfg: EvaluateConfig,
    out: str | Path,
    progress: Callable[[int, int, dict[str, Any] | None], None] | None = None,
) -> tuple[RunSummary, list[RunSummary]]:
    """Run the pending trials of `cfg` under `out`; returns this run's summary and every run's.

    progress(done, total, record): once before the first trial (record None), then per trial."""
    out = check_output_dir(Path(out))
    check_available(cfg.spec)
    task = resolve_task(cfg)
    trials = plan_trials(cfg)
    if not trials:
        raise DataError(f"{scene_dataset(cfg)}: no episodes to take scenes from")
    folder = run_dir(out, task, cfg)
    settings = _settings(cfg, task)
    check_resume(folder, settings)
    write_json_atomic(folder / "config.json", settings)
    todo = pending_trials(folder, trials, cfg.retry_failed)
    done = len(trials) - len(todo)
    if progress is not None:
        progress(done, len(trials), None)
    for record in _records(cfg, task, folder, todo):
        done += 1
        if progress is not None:
            progress(done, len(trials), record)
    wanted = {t.index for t in trials}
    mine = summarise(folder, [r for r in read_records(folder) if r["trial"] in wanted], task, folder.name)
    return mine, write_summary(out)
