"""`datafarm demo`: the main job on the built-in data, end to end, with caching.

Stages, each into its own folder under `out` (default `runs/demo`):

1. `reference/`: the built-in synthetic teleoperation corpus (`reference.synthetic.build_corpus`);
   `negatives/`: raw-planner trajectories of `plate` and `tray` (`reference.negatives`, planned,
   not executed; `negatives` per task, seeds from 100000, disjoint from generation's);
2. `model/`: the reference models fitted on the corpus with the demo schedule (`reference.fit`),
   the encoder trained with the Fisher term against the negatives (the released checkpoint's
   objective; ``negatives=0``: the paper's self-supervised objective alone);
3. `<task>_<mode>/`: demonstrations of the task generated in `raw` and `datafarm` mode (and the
   three ablations with `ablations=True`), each a LeRobot dataset with its alignment record;
4. `report/`: the alignment report over the reference and every generated dataset.

Caching: a stage that finishes writes `out/stamps/<stage>.json` holding its inputs (its settings,
the datafarm version and the stamps of the stages it reads). A second run skips every stage whose
stamp matches what it would do now and whose output still exists; a stage that changed, and every
stage after it that reads it, runs again (replacing its output). An interrupted stage has no stamp,
so it runs again from scratch.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

from datafarm import __version__
from datafarm.errors import ConfigError
from datafarm.tasks.scenes import TASKS

ABLATIONS = ("no-joint", "no-style", "no-timing")
# The tasks the demo's negatives are planned on: `sort` stays out, so the report shows whether the
# separation carries to a task the encoder never saw as a negative (issue 21).
NEGATIVE_TASKS = ("plate", "tray")
Say = Callable[[str], None]


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs (defaults: fit in a few minutes, the whole demo inside ~15 minutes on 2 cores).

    episodes: reference corpus size; task, n: the task and successful demonstrations per mode;
    ablations: also generate the three ablation modes; images: record the camera images;
    negatives: raw plans per negative task (NEGATIVE_TASKS) for the encoder's Fisher term (0:
    none, the paper's self-supervised objective);
    workers: processes generating demonstrations side by side (`generate`'s; the default uses
    both cores of the reference machine). Workers do not change the data, so they are not
    part of any stage's cache key.
    """

    out: str = "runs/demo"
    task: str = "plate"
    n: int = 2
    episodes: int = 300
    seed: int = 0
    ablations: bool = False
    images: bool = True
    fmt: str = "v21"
    workers: int = 2
    negatives: int = 5

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"demo task must be one of {list(TASKS)}, got {self.task!r}")
        if self.workers < 1:
            raise ConfigError(f"demo needs workers >= 1, got {self.workers}")
        if self.n < 1 or self.episodes < 20:
            raise ConfigError(f"demo needs n >= 1 and episodes >= 20, got {self.n}, {self.episodes}")
        if self.negatives < 0:
            raise ConfigError(f"demo needs negatives >= 0, got {self.negatives}")

    @property
    def modes(self) -> tuple[str, ...]:
        return ("raw", *ABLATIONS, "datafarm") if self.ablations else ("raw", "datafarm")


@dataclass
class DemoResult:
    """Where everything went, which stages ran (others were reused) and seconds per stage."""

    root: Path
    reference: Path
    model: Path
    datasets: dict[str, Path]
    report: Path
    ran: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


def _stamp_path(root: Path, stage: str) -> Path:
    return root / "stamps" / f"{stage}.json"


def _read_stamp(root: Path, stage: str) -> dict[str, Any] | None:
    try:
        return json.loads(_stamp_path(root, stage).read_text())
    except (OSError, ValueError):
        return None


def _write_stamp(root: Path, stage: str, key: dict[str, Any]) -> None:
    path = _stamp_path(root, stage)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(key, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _up_to_date(root: Path, stage: str, key: dict[str, Any], output: Path) -> bool:
    return output.exists() and _read_stamp(root, stage) == key


def _stage(
    root: Path, stage: str, key: dict[str, Any], output: Path, work: Callable[[], None], result: DemoResult,
    say: Say,
) -> dict[str, Any]:  # fmt: skip
    """Run `work` unless the stage is up to date; returns the stamp (the key) for later stages."""
    key = {"stage": stage, "datafarm": __version__} | key
    if _up_to_date(root, stage, key, output):
        say(f"[{stage}] up to date, reusing {output}")
        return key
    say(f"[{stage}] running -> {output}")
    stamp = _stamp_path(root, stage)
    if stamp.exists():
        stamp.unlink()  # an interrupted run must not leave a stale stamp behind
    t0 = time.perf_counter()
    work()
    result.seconds[stage] = time.perf_counter() - t0
    result.ran.append(stage)
    _write_stamp(root, stage, key)
    return key


def run_demo(config: DemoConfig | None = None, say: Say = print) -> DemoResult:
    """Run (or reuse) every stage of the demo (see the module docstring)."""
    from datafarm.pipeline.generate import generate
    from datafarm.reference.fit import fit_reference
    from datafarm.reference.negatives import DEFAULT_FIRST_SEED, build_negatives
    from datafarm.reference.synthetic import build_corpus

    cfg = config or DemoConfig()
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    ref_dir, model_dir, report_dir = root / "reference", root / "model", root / "report"
    neg_dir = root / "negatives"
    datasets = {m: root / f"{cfg.task}_{m.replace('-', '_')}" for m in cfg.modes}
    result = DemoResult(root, ref_dir, model_dir, datasets, report_dir)

    def reference_work() -> None:
        with _progress() as bar:
            job = bar.add_task("synthesizing the reference corpus", total=cfg.episodes)
            summary = build_corpus(
                ref_dir, cfg.episodes, cfg.seed, overwrite=True,
                progress=lambda done: bar.update(job, completed=done),
            )  # fmt: skip
        say(summary.line())

    def negatives_work() -> None:
        with _progress() as bar:
            job = bar.add_task("planning negatives", total=cfg.negatives * len(NEGATIVE_TASKS))
            done: dict[str, int] = {}

            def tick(task: str, count: int) -> None:
                done[task] = count
                bar.update(job, completed=sum(done.values()))

            summary = build_negatives(neg_dir, NEGATIVE_TASKS, cfg.negatives, overwrite=True, progress=tick)
        say(f"negatives: {summary.episodes} raw plans of {', '.join(NEGATIVE_TASKS)} in {neg_dir}")

    negatives = neg_dir if cfg.negatives > 0 else None

    def model_work() -> None:
        fit_reference(
            ref_dir, model_dir, "demo", cfg.seed, overwrite=True, progress=True, negatives=negatives
        )

    ref_key = _stage(
        root, "reference", {"episodes": cfg.episodes, "seed": cfg.seed}, ref_dir / "meta" / "info.json",
        reference_work, result, say,
    )  # fmt: skip
    neg_key: dict[str, Any] | None = None
    if negatives is not None:
        neg_key = _stage(
            root, "negatives",
            {"tasks": list(NEGATIVE_TASKS), "n": cfg.negatives, "first_seed": DEFAULT_FIRST_SEED},
            neg_dir / "meta" / "info.json", negatives_work, result, say,
        )  # fmt: skip
    model_key = _stage(
        root, "model", {"reference": ref_key, "negatives": neg_key, "schedule": "demo", "seed": cfg.seed},
        model_dir / "model.json", model_work, result, say,
    )  # fmt: skip
    data_keys = {}
    for mode in cfg.modes:
        out = datasets[mode]
        key = {"model": model_key, "task": cfg.task, "mode": mode, "n": cfg.n, "seed": cfg.seed,
               "images": cfg.images, "format": cfg.fmt}  # fmt: skip

        def work(mode: str = mode, out: Path = out) -> None:
            with _progress() as bar:
                job = bar.add_task(f"{cfg.task} ({mode}): successes", total=cfg.n)
                summary = generate(
                    cfg.task, mode, cfg.n, cfg.seed, out, cfg.fmt, str(model_dir), images=cfg.images,
                    progress=lambda done, tried, rec: bar.update(
                        job, completed=done, description=f"{cfg.task} ({mode}): {tried} tried, successes"
                    ),
                    overwrite=True, workers=cfg.workers,
                )  # fmt: skip
            say(
                f"{cfg.task} ({mode}): {summary.successes} / {len(summary.attempts)} attempts succeeded "
                f"in {summary.wall_seconds:.0f} s; failures {summary.failures or 'none'}"
            )

        data_keys[mode] = _stage(root, f"generate_{mode}", key, out / "meta" / "info.json", work, result, say)

    def report_work() -> None:
        from datafarm.reference.bundle import ReferenceModel
        from datafarm.report import build_report

        summary = build_report(
            ReferenceModel.load(model_dir), ref_dir, datasets, report_dir, seed=cfg.seed, progress=say,
            overwrite=True,
        )  # fmt: skip
        for name, figures in summary.headline.items():
            say(f"  {name}: " + ", ".join(f"{k} {v:.3g}" for k, v in figures.items() if isinstance(v, float)))

    _stage(
        root, "report", {"data": data_keys, "model": model_key}, report_dir / "metrics.json", report_work,
        result, say,
    )  # fmt: skip
    return result


def _progress() -> Progress:
    """A rich progress bar: description, bar, done / total, elapsed."""
    return Progress("{task.description}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
