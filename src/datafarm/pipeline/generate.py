"""`datafarm generate`: scene -> TAMP plan -> MuJoCo execution with recording -> rubric -> LeRobot dataset.

For generation seeds `seed, seed + 1, ...` (evaluation seeds are never used: `generation_seeds`
raises before reaching them) each attempt samples the task's initial scene, plans it
(`datafarm.planning.tamp.plan_task`), executes the timed plan in a fresh `Station` through
DROID's 15 Hz action interface, recording the actions it sends (`datafarm.sim.execute.execute`),
and scores the recording's
trace with the task's rubric. Only rubric successes are written to the dataset
(`LeRobotWriter.add_episode`, committed atomically one by one); every failure is counted by
reason ("no skeleton", "no placement", "no IK", "motion failure", "execution failure",
"rubric failure") and logged with its detail. The run stops at `n` successes or after
`max_attempts` attempts (default 4 n). With `workers` > 1, attempts run in that many spawned
processes (one core each), which plan, execute, score and encode (`prepare_episode`); this
process commits their outcomes in seed order. With `ray` (`datafarm generate --ray`), actors on
a Ray cluster run the attempts instead (`datafarm.pipeline.cluster`), committed here in the same
way. However the attempts were spread, the dataset is byte for byte the same under the same
BLAS/OpenMP thread settings (`datafarm.pipeline.cluster`; the two files that record wall times,
`meta/generate_log.jsonl` and `meta/alignment.jsonl`, excepted). With one worker, a success's
images are encoded in a background thread (`background_encoding`) while the next attempt plans
and executes (PNG encoding and planning both run mostly outside the GIL), and it is committed
when that attempt is done (or at once when it was the last one needed); the dataset is byte for
byte the one that encoding in the foreground writes.

Time is accounted per stage: plan (the planner), execute (physics and capture, minus
rendering), render (the cameras), write (the dataset: encoding, in the background thread's own
wall time when it ran there, and committing). The run configuration is saved beside
the dataset as `DIR/meta/datafarm.json` (the writer's provenance file) and the per-attempt log
as `DIR/meta/generate_log.jsonl`.

Resuming: the dataset is marked incomplete (`"complete": false` in `meta/datafarm.json`, not in
`info.json`, which LeRobot readers check) until the run ends. The same command on a dataset it
left behind (killed, interrupted, out of disk) resumes it: the settings that decide its content
(`RESUME_FIELDS`, the planner configuration, datafarm's version) must be those it was started
with (otherwise DataError naming the fields), the episodes `meta/info.json` commits are kept,
what an interrupted commit wrote beyond them is dropped (`LeRobotWriter(resume=True)`), the
alignment records and the log are cut to match, and the run continues with the seed after the
last one logged, to `n` successes in all. Every episode's alignment record is written before
the episode is committed, so a committed episode always has one. A run that has committed no
episode yet is restarted under any settings. Ctrl-C raises `RunInterruptedError` (exit 130).
One run writes a folder at a time: a second `generate` on a folder that a live run holds
(`procs.exclusive_writer`, a lock that goes with its process) is refused with OutputError
before it writes anything, where two would have committed the same seeds twice.

Modes (`datafarm.pipeline.alignment`): `raw`, the three ablations and `datafarm`; every mode but
`raw` needs `model` (a `ReferenceModel` bundle), which `raw` uses only to fill in the alignment
record. Each written episode's alignment record goes to `DIR/meta/alignment.jsonl` (one JSON
object per line, with its `episode_index`, `seed` and `execution`: the tracking error of the
executed motion per joint and its ratios to the joint limits, `ExecutionResult.record`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Generator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datafarm import __version__
from datafarm.align.retime import retime_preset
from datafarm.errors import ConfigError, DataError, DatafarmError, InputError, RunInterruptedError
from datafarm.export.formats import DEFAULT_FORMAT, check_format, spec_for
from datafarm.export.lerobot import (
    PROVENANCE_PATH,
    DatasetSpec,
    LeRobotWriter,
    PreparedEpisode,
    check_dataset_root,
    prepare_episode,
    read_json_object,
)
from datafarm.jsonutil import json_safe
from datafarm.pipeline.alignment import (
    MODES,
    PlannerHooks,
    alignment_record,
    check_mode,
    planner_hooks,
)
from datafarm.planning.tamp import PlanFailure, PlannerConfig, plan_task
from datafarm.procs import exclusive_writer
from datafarm.reference.bundle import ReferenceModel
from datafarm.reference.episode import Episode
from datafarm.sim.execute import ExecutionConfig, ExecutionResult, execute
from datafarm.sim.recorder import IMAGE_FEATURES, RecorderConfig
from datafarm.sim.station import Station
from datafarm.tasks.cloth import CLOTH_TASK
from datafarm.tasks.rubric import score
from datafarm.tasks.scenes import TASKS, generation_seeds, sample_scene

log = logging.getLogger(__name__)

STAGES = ("plan", "execute", "render", "write")
# A dataset's files that record wall times (per-attempt seconds, the aligners' clocks), so the
# only ones that differ between otherwise identical runs (README, "Reproducibility").
WALL_TIME_FILES = ("meta/generate_log.jsonl", "meta/alignment.jsonl")
# GenerateConfig fields that decide a dataset's content: a resumed run must share them
# (n, max_attempts and workers may change: the dataset holds the first successes in seed order).
RESUME_FIELDS = ("task", "mode", "seed", "fmt", "images", "model", "retime")
RESUME_DEFAULTS = {"retime": "paper"}  # of fields that datasets written before them lack


@dataclass(frozen=True)
class GenerateConfig:
    """What one `generate` run does (see the module docstring)."""

    task: str
    mode: str = "raw"
    n: int = 20
    seed: int = 0
    fmt: str = DEFAULT_FORMAT
    images: bool = True
    max_attempts: int | None = None
    overwrite: bool = False
    model: str | None = None
    workers: int = 1
    ray: str | None = None
    retime: str = "paper"

    def __post_init__(self) -> None:
        if self.task == CLOTH_TASK:
            raise InputError(
                "--task cloth is evaluation-only: the planner cannot fold cloth, so there are no "
                "demonstrations to generate (score a policy on it with `datafarm evaluate --task cloth`)"
            )
        if self.task not in TASKS:
            raise InputError(f"--task must be one of {list(TASKS)}, got {self.task!r}")
        if self.mode not in MODES:
            raise InputError(f"--mode must be one of {list(MODES)}, got {self.mode!r}")
        check_format(self.fmt)
        if self.n < 1:
            raise InputError(f"--n must be >= 1, got {self.n}")
        if self.workers < (0 if self.ray else 1):
            raise InputError(f"--workers must be >= 1, got {self.workers}")
        retime_preset(self.retime)  # ConfigError naming the presets
        if self.ray is not None and not self.ray.strip():
            raise InputError("--ray needs an address, or 'local' to start a cluster on this machine")
        if self.max_attempts is not None and self.max_attempts < self.n:
            raise ConfigError(f"--max-attempts ({self.max_attempts}) must be >= --n ({self.n})")

    @property
    def attempts(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 4 * self.n


@dataclass(frozen=True)
class AttemptRecord:
    """One seed's outcome: "success" or a failure reason, its detail and seconds per stage."""

    seed: int
    outcome: str
    detail: str
    seconds: dict[str, float]
    frames: int = 0
    subgoals: dict[str, bool] = field(default_factory=dict)
    episode_index: int | None = None


@dataclass(frozen=True)
class GenerateSummary:
    """The run's result: successes, failures by reason, attempts, wall time and time per stage."""

    task: str
    mode: str
    root: Path
    successes: int
    failures: dict[str, int]
    attempts: tuple[AttemptRecord, ...]
    wall_seconds: float
    stage_seconds: dict[str, float] = field(default_factory=dict)
    found: int = 0  # episodes the dataset already held (a resumed run); `successes` are this run's

    def per_demo(self) -> dict[str, float]:
        """Seconds per successful demonstration, per stage (all attempts' time charged)."""
        k = max(1, self.successes)
        return {s: v / k for s, v in self.stage_seconds.items()}


# ---------------------------------------------------------------- one attempt


def _stage_times(plan_s: float, ex: ExecutionResult | None, write_s: float) -> dict[str, float]:
    render = ex.render_seconds if ex is not None else 0.0
    return {
        "plan": plan_s,
        "execute": (ex.wall_seconds - render) if ex is not None else 0.0,
        "render": render,
        "write": write_s,
    }


@dataclass(frozen=True)
class AttemptOutcome:
    """One attempt, ready to be written: its record, and on success the episode encoded for the
    dataset (`prepare_episode`) and its alignment record (without the episode index)."""

    record: AttemptRecord
    prepared: PreparedEpisode | None = None
    alignment: dict[str, Any] | None = None
    # Set instead of `prepared` when the episode is being encoded in the background: the
    # encoding and its wall seconds (`_finish_encoding` waits for it).
    encoding: Future[tuple[PreparedEpisode, float]] | None = None


def _timed_prepare(
    episode: Episode, images: Mapping[str, np.ndarray] | None, spec: DatasetSpec
) -> tuple[PreparedEpisode, float]:
    t0 = time.perf_counter()
    return prepare_episode(episode, images, spec), time.perf_counter() - t0


def _finish_encoding(outcome: AttemptOutcome) -> AttemptOutcome:
    """The outcome with its background encoding done (its seconds charged to "write"). An error
    in the encoder thread is raised here: a DatafarmError as it is, anything else as a one-line
    DataError naming the seed."""
    if outcome.encoding is None:
        return outcome
    try:
        prepared, seconds = outcome.encoding.result()
    except DatafarmError:
        raise
    except Exception as exc:
        seed = outcome.record.seed
        raise DataError(f"seed {seed}: encoding its episode failed: {type(exc).__name__}: {exc}") from exc
    rec = outcome.record
    rec = dataclasses.replace(rec, seconds=rec.seconds | {"write": rec.seconds["write"] + seconds})
    return dataclasses.replace(outcome, record=rec, prepared=prepared, encoding=None)


def attempt(
    task: str,
    seed: int,
    spec: DatasetSpec | None,
    images: bool,
    hooks: PlannerHooks,
    mode: str = "raw",
    model: ReferenceModel | None = None,
    execution: ExecutionConfig | None = None,
    encoder: ThreadPoolExecutor | None = None,
) -> AttemptOutcome:
    """Plan, execute and score one seed's demonstration; on success encode it for `spec` (the
    dataset's; None: do not encode), in `encoder`'s thread when one is given (the outcome's
    `encoding`). Nothing is written: `generate` commits outcomes in seed order, whichever
    process ran them. The "write" time is the encoding's.
    """
    hooks.clock.reset()
    scene = sample_scene(task, seed)
    t0 = time.perf_counter()
    result = plan_task(
        scene, hooks.planner, hooks.endpoint_cost, hooks.extra_path_cost, hooks.retimer, hooks.endpoint_refine
    )
    plan_s = time.perf_counter() - t0
    if isinstance(result, PlanFailure):
        times = _stage_times(plan_s, None, 0.0)
        return AttemptOutcome(AttemptRecord(seed, result.reason, result.detail, times))
    station = Station(scene.objects)
    source = f"datafarm:{task}:{mode}:seed{seed:06d}"
    ex = execute(station, result.plan, scene.instruction, source, execution, RecorderConfig(images=images))
    if ex.failure is not None:
        times = _stage_times(plan_s, ex, 0.0)
        return AttemptOutcome(AttemptRecord(seed, "execution failure", ex.failure.reason, times))
    rubric = score(task, ex.recording.trace)
    if not rubric.success:
        detail = "unmet subgoals: " + ", ".join(rubric.failed())
        times = _stage_times(plan_s, ex, 0.0)
        failed = AttemptRecord(seed, "rubric failure", detail, times, subgoals=dict(rubric.subgoals))
        return AttemptOutcome(failed)
    record = alignment_record(result, model, mode, hooks.clock.seconds)
    alignment = json_safe(record | {"seed": seed, "execution": ex.record()})
    attempt_record = AttemptRecord(
        seed, "success", "", _stage_times(plan_s, ex, 0.0), ex.recording.num_frames, dict(rubric.subgoals)
    )
    return encode_outcome(attempt_record, ex.recording.episode, ex.recording.images, spec, alignment, encoder)


def encode_outcome(
    record: AttemptRecord,
    episode: Episode,
    images: Mapping[str, np.ndarray] | None,
    spec: DatasetSpec | None,
    alignment: dict[str, Any],
    encoder: ThreadPoolExecutor | None = None,
) -> AttemptOutcome:
    """A successful attempt's outcome with its episode encoded for `spec` (None: not encoded),
    here or, given `encoder`, in its thread; the encoding's seconds are added to "write"."""
    if spec is None:
        return AttemptOutcome(record, None, alignment)
    if encoder is not None:
        return AttemptOutcome(
            record, alignment=alignment, encoding=encoder.submit(_timed_prepare, episode, images, spec)
        )
    prepared, seconds = _timed_prepare(episode, images, spec)
    record = dataclasses.replace(
        record, seconds=record.seconds | {"write": record.seconds["write"] + seconds}
    )
    return AttemptOutcome(record, prepared, alignment)


# ---------------------------------------------------------------- worker processes

# Each worker process builds its planner hooks once (`_init_worker`) and then runs attempts.
_WORKER: dict[str, Any] = {}


def _init_worker(
    task: str,
    mode: str,
    model: str | ReferenceModel | None,
    planner: PlannerConfig | None,
    spec: DatasetSpec,
    images: bool,
    retime: str = "paper",
) -> None:
    """Build this worker's planner hooks once; model: a bundle's path or the loaded bundle;
    retime: the retiming preset (`retime_preset`)."""
    import signal
    import threading

    import torch

    from datafarm.procs import die_with_parent

    die_with_parent()  # a parent killed with SIGKILL takes us with it (datafarm.procs)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent stops us
    torch.set_num_threads(1)  # one core per worker
    reference = ReferenceModel.load(model) if isinstance(model, str) else model
    _WORKER.update(
        task=task, mode=mode, model=reference, spec=spec, images=images,
        hooks=planner_hooks(mode, reference, planner, retiming=retime_preset(retime)),
    )  # fmt: skip


def _worker_attempt(seed: int) -> AttemptOutcome:
    w = _WORKER
    return attempt(w["task"], seed, w["spec"], w["images"], w["hooks"], w["mode"], w["model"])


def _outcomes(
    seeds: Sequence[int],
    workers: int,
    run_here: Callable[[int], AttemptOutcome],
    init_args: tuple[Any, ...],
    ray: str | None = None,
) -> Generator[AttemptOutcome, None, None]:
    """Outcomes of `seeds` in seed order: run here one by one, by `workers` processes (each
    takes the next seed when it is free), or by actors on the Ray cluster at `ray`
    (`datafarm.pipeline.cluster`). Closing the iterator stops the workers."""
    if ray is not None:
        from datafarm.pipeline.cluster import ray_outcomes

        yield from ray_outcomes(seeds, ray, workers, init_args)
        return
    if workers == 1:
        yield from (run_here(s) for s in seeds)
        return
    import multiprocessing
    import signal
    import threading

    # spawn: fresh interpreters (no forked torch/OpenMP or GL state); the pool is terminated
    # as soon as the caller has its successes, so seeds still running are abandoned.
    pool = multiprocessing.get_context("spawn").Pool(workers, _init_worker, init_args)
    # SIGTERM (`kill`, a batch scheduler's cancel) would end this process without the `finally`
    # below and leave the workers planning until they next write to it; as SystemExit it stops them.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _exit_on_signal) if main else None
    try:
        yield from pool.imap(_worker_attempt, seeds, chunksize=1)
    finally:
        pool.terminate()
        pool.join()
        if main:
            signal.signal(signal.SIGTERM, previous)


def _exit_on_signal(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


# ---------------------------------------------------------------- the run


# How a run was spread over processes or a cluster: not part of the provenance, which is the same
# (byte for byte) for the same dataset however it was run.
ENGINE_FIELDS = ("workers", "ray")


def _provenance(cfg: GenerateConfig, planner: PlannerConfig) -> dict[str, Any]:
    config = {k: v for k, v in asdict(cfg).items() if k not in ENGINE_FIELDS}
    return {
        "datafarm_version": __version__,
        "command": "generate",
        "config": config,
        "planner": json.loads(json.dumps(asdict(planner), default=str)),
        "complete": False,
    }


# ---------------------------------------------------------------- resuming

_OPTION_NAMES = {"fmt": "--format", "images": "images (--no-images)"}


def _differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The settings in which this run's provenance `new` differs from the dataset's `old`."""
    diffs = []
    before, now = old.get("config") or {}, new["config"]
    for key in RESUME_FIELDS:
        a, b = before.get(key, RESUME_DEFAULTS.get(key)), now[key]
        if key == "model" and a is not None and b is not None:
            a, b = str(Path(a).resolve()), str(Path(b).resolve())
        if a != b:
            diffs.append(f"{_OPTION_NAMES.get(key, '--' + key)} ({a!r} there, {b!r} now)")
    p_old, p_new = old.get("planner") or {}, new["planner"]
    diffs += [f"planner.{k}" for k in sorted(set(p_old) | set(p_new)) if p_old.get(k) != p_new.get(k)]
    if old.get("datafarm_version") != new["datafarm_version"]:
        diffs.append(
            f"datafarm version ({old.get('datafarm_version')!r} there, {new['datafarm_version']!r} now)"
        )
    return diffs


def _open_dataset(
    root: Path, spec: DatasetSpec, provenance: dict[str, Any], overwrite: bool
) -> LeRobotWriter:
    """This run's writer: a new dataset, the one at `root` replaced (`overwrite`), or resumed."""
    kind = check_dataset_root(root, overwrite=True)  # OutputError: a file, unwritable, not ours
    if kind != "datafarm" or overwrite:
        return LeRobotWriter(root, spec, overwrite=overwrite, provenance=provenance)
    old = read_json_object(root / PROVENANCE_PATH)
    if old.get("command") != "generate":
        what = "the synthetic reference corpus" if old.get("synthetic") else f"command {old.get('command')!r}"
        raise DataError(
            f"{root}: holds a dataset `datafarm generate` did not write ({PROVENANCE_PATH}: {what}); "
            "--overwrite replaces it"
        )
    info = root / "meta" / "info.json"
    committed = int(read_json_object(info).get("total_episodes", 0)) if info.is_file() else 0
    diffs = _differences(old, provenance)
    if diffs and committed:
        raise DataError(
            f"{root}: holds {committed} demonstrations generated with other settings: "
            f"{'; '.join(diffs[:5])}{f'; and {len(diffs) - 5} more' if len(diffs) > 5 else ''}; "
            "run with those to resume it, or pass --overwrite"
        )
    return LeRobotWriter(root, spec, overwrite=bool(diffs), resume=not diffs, provenance=provenance)


def _json_lines(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """(line, object) for each line of `path` that parses (a kill can cut the last one short)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if isinstance(obj, dict):
            out.append((line, obj))
    return out


def _write_lines_atomic(path: Path, lines: Sequence[str]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(line + "\n" for line in lines))
    os.replace(tmp, path)


def _reconcile_run_files(meta: Path, committed: int) -> int | None:
    """Cut `alignment.jsonl` and `generate_log.jsonl` to the `committed` episodes (records of an
    interrupted commit dropped; a committed success whose log line was lost gets one back);
    returns the last seed tried (None: none)."""
    records: dict[int, tuple[str, dict[str, Any]]] = {}
    for line, obj in _json_lines(meta / "alignment.jsonl"):
        if isinstance(obj.get("episode_index"), int) and obj["episode_index"] < committed:
            records.setdefault(obj["episode_index"], (line, obj))
    if len(records) != committed:
        raise DataError(
            f"{meta / 'alignment.jsonl'}: records {len(records)} of the {committed} committed episodes"
        )
    log = [
        (line, obj) for line, obj in _json_lines(meta / "generate_log.jsonl")
        if isinstance(obj.get("seed"), int)
        and (obj.get("outcome") != "success" or (obj.get("episode_index") or 0) < committed)
    ]  # fmt: skip
    logged = {obj.get("episode_index") for _, obj in log if obj.get("outcome") == "success"}
    for index, (_, obj) in records.items():
        if index not in logged:
            lost = AttemptRecord(int(obj["seed"]), "success", "log line lost in an interruption",
                                 dict.fromkeys(STAGES, 0.0), episode_index=index)  # fmt: skip
            log.append((json.dumps(asdict(lost)), asdict(lost)))
    log.sort(key=lambda item: item[1]["seed"])
    _write_lines_atomic(meta / "alignment.jsonl", [records[i][0] for i in sorted(records)])
    _write_lines_atomic(meta / "generate_log.jsonl", [line for line, _ in log])
    return max((obj["seed"] for _, obj in log), default=None)


# ---------------------------------------------------------------- the run


def generate(
    task: str,
    mode: str = "raw",
    n: int = 20,
    seed: int = 0,
    out: str | Path = "dataset",
    fmt: str = DEFAULT_FORMAT,
    model: str | None = None,
    images: bool = True,
    progress: Callable[[int, int, AttemptRecord], None] | None = None,
    max_attempts: int | None = None,
    overwrite: bool = False,
    planner: PlannerConfig | None = None,
    workers: int = 1,
    background_encoding: bool = True,
    on_start: Callable[[int], None] | None = None,
    ray: str | None = None,
    retime: str = "paper",
) -> GenerateSummary:
    """Generate `n` successful demonstrations of `task` into the LeRobot dataset at `out`.

    background_encoding: with one worker, encode each success's images in a background thread
    while the next attempt runs (the module docstring); False: encode before the next attempt.

    workers: processes that run attempts side by side (`_outcomes`; 1: all in this process).
    ray: run the attempts on a Ray cluster instead: "local" starts one on this machine with
    `workers` CPUs (0: all cores), an address connects to a running one (`workers` actors, 0:
    one per CPU); see `datafarm.pipeline.cluster`. retime: the retiming preset of the modes that
    retime ("paper": the paper's 16 x 500 Adam steps; "fast": `RetimeConfig.fast`). Outcomes
    are committed in seed order whichever worker finished first, so the dataset holds the first
    `n` successes in seed order, as with one worker, byte for byte under the same thread
    settings (`meta/generate_log.jsonl` and `meta/alignment.jsonl` record wall times and differ;
    `meta/datafarm.json` leaves out how the run was spread).
    A dataset this function left unfinished at `out` is resumed (the module docstring);
    `overwrite` replaces a dataset datafarm wrote instead. on_start(found) is called once every
    check has passed, with the episodes found there (0 for a new dataset), before the first
    attempt; progress(successes, attempts, record) after every attempt (successes include the
    found ones, attempts are this run's). Raises InputError / ConfigError / OutputError on bad
    options or output folders and DataError on a dataset that cannot be resumed (before
    anything is written), RunInterruptedError on Ctrl-C.
    """
    cfg = GenerateConfig(
        task, mode, n, seed, fmt, images, max_attempts, overwrite, model, workers, ray, retime
    )  # fmt: skip
    check_mode(mode, model is not None)
    seeds = generation_seeds(cfg.attempts, seed)  # InputError if they would reach evaluation seeds
    if ray is not None and ray != "local":
        from datafarm.pipeline.cluster import check_reachable

        check_reachable(ray)  # ConfigError now, not after the model has loaded
    spec = spec_for(fmt, tuple(IMAGE_FEATURES.values()) if images else (), source_prefix="datafarm")
    root = Path(out)
    check_dataset_root(root, overwrite=True)  # a file, unwritable or not ours: before the model loads
    reference = ReferenceModel.load(model) if model is not None else None
    hooks = planner_hooks(mode, reference, planner, retiming=retime_preset(retime))
    provenance = _provenance(cfg, hooks.planner)
    with exclusive_writer(root, "`datafarm generate`"):  # OutputError now if another run writes here
        writer = _open_dataset(root, spec, provenance, overwrite)
        found = writer.total_episodes
        last = _reconcile_run_files(root / "meta", found)
        remaining = [s for s in seeds if last is None or s > last]
        if on_start is not None:
            on_start(found)
        start = time.perf_counter()
        try:
            records = _run(writer, cfg, remaining, hooks, reference, planner, background_encoding, progress)
        except KeyboardInterrupt:
            raise RunInterruptedError(
                f"{root}: interrupted with {writer.total_episodes} of {n} demonstrations committed; "
                "run the same command again to resume"
            ) from None
        writer.write_provenance(provenance | {"complete": True})
        failures = Counter(r.outcome for r in records if r.outcome != "success")
        stages = {k: sum(r.seconds[k] for r in records) for k in STAGES}
        successes = sum(r.outcome == "success" for r in records)
        return GenerateSummary(
            task, mode, root, successes, dict(failures), tuple(records), time.perf_counter() - start, stages,
            found=found,
        )  # fmt: skip


def _run(
    writer: LeRobotWriter,
    cfg: GenerateConfig,
    seeds: Sequence[int],
    hooks: PlannerHooks,
    reference: ReferenceModel | None,
    planner: PlannerConfig | None,
    background_encoding: bool,
    progress: Callable[[int, int, AttemptRecord], None] | None,
) -> list[AttemptRecord]:
    """Run attempts over `seeds` and commit them in seed order until the dataset holds `cfg.n`
    episodes; returns this run's attempt records."""
    task, mode, spec, images, meta = cfg.task, cfg.mode, writer.spec, cfg.images, writer.root / "meta"
    records: list[AttemptRecord] = []
    successes = writer.total_episodes
    if successes >= cfg.n or not seeds:
        return records
    here = cfg.workers == 1 and cfg.ray is None
    encoder = ThreadPoolExecutor(1, "datafarm-encode") if background_encoding and here else None

    def run_here(s: int) -> AttemptOutcome:
        return attempt(task, s, spec, images, hooks, mode, reference, encoder=encoder)

    # Ray's workers get the loaded model (through its object store); local processes its path.
    model: str | ReferenceModel | None = reference if cfg.ray is not None else cfg.model
    init = (task, mode, model, planner, spec, images, cfg.retime)
    outcomes = _outcomes(seeds, cfg.workers, run_here, init, cfg.ray)
    pending: AttemptOutcome | None = None  # a success still encoding in the background
    with (
        (meta / "generate_log.jsonl").open("a") as log_file,
        (meta / "alignment.jsonl").open("a") as align_file,
    ):

        def commit(out_s: AttemptOutcome) -> None:
            nonlocal successes
            rec = out_s.record
            if out_s.prepared is not None:
                t0 = time.perf_counter()
                index = writer.total_episodes  # its record goes first: a committed episode has one
                _append_line(align_file, json.dumps((out_s.alignment or {}) | {"episode_index": index}))
                (index,) = writer.add_prepared([out_s.prepared])
                seconds = rec.seconds | {"write": rec.seconds["write"] + time.perf_counter() - t0}
                rec = dataclasses.replace(rec, episode_index=index, seconds=seconds)
            records.append(rec)
            successes += rec.outcome == "success"
            _append_line(log_file, json.dumps(asdict(rec)))
            if rec.outcome != "success":
                log.info("seed %d: %s: %s", rec.seed, rec.outcome, rec.detail)
            if progress is not None:
                progress(successes, len(records), rec)

        try:
            for out_s in outcomes:
                if pending is not None:
                    commit(_finish_encoding(pending))
                    pending = None
                if out_s.encoding is not None:
                    pending = out_s
                else:
                    commit(out_s)
                if successes + (pending is not None) >= cfg.n:
                    break
            if pending is not None:
                commit(_finish_encoding(pending))
                pending = None
        finally:
            outcomes.close()
            if encoder is not None:
                encoder.shutdown(wait=True, cancel_futures=True)
    return records


def _append_line(fh: Any, line: str) -> None:
    fh.write(line + "\n")
    fh.flush()
    os.fsync(fh.fileno())
