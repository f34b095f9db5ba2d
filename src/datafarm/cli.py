"""The one command-line interface: `datafarm <verb>`.

Each verb is a thin wrapper: it parses options and calls a function of its pipeline
stage. Errors that a user caused (`DatafarmError`) become a one-line message on stderr
and exit code 2 (`--debug` shows the traceback); nothing half-written is left behind (writers
rename temporary files). Options and the output folder are checked before a progress bar is
drawn or any work starts. Ctrl-C is one line and exit code 130.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import typer

from datafarm import __version__
from datafarm.errors import DatafarmError, InputError, RunInterruptedError

app = typer.Typer(
    name="datafarm",
    help="Distribution-aligned TAMP demonstrations for fine-tuning VLA models.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"datafarm {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
    debug: bool = typer.Option(False, "--debug", help="Show the traceback of an error."),
) -> None:
    """datafarm: generate, align, record and score robot demonstrations."""
    _DEBUG[0] = debug


_DEBUG = [False]


@contextmanager
def _interruptible(what: str) -> Iterator[None]:
    """Ctrl-C inside as `RunInterruptedError` (one line, exit 130) unless the stage said more itself."""
    try:
        yield
    except KeyboardInterrupt:
        raise RunInterruptedError(f"{what}: interrupted") from None


reference_app = typer.Typer(
    help="Reference corpora: the built-in synthetic teleoperation corpus.", no_args_is_help=True
)
app.add_typer(reference_app, name="reference")


@reference_app.command("synth")
def reference_synth(
    episodes: int = typer.Option(300, "--episodes", "-n", min=1, help="Number of episodes."),
    seed: int = typer.Option(0, "--seed", help="Corpus seed (same seed -> identical data)."),
    out: str = typer.Option(..., "--out", help="Dataset root (DIR/meta/info.json)."),
    fmt: str = typer.Option("v21", "--format", help="LeRobot layout: v21 (openpi) or v30."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a dataset already at --out."),
) -> None:
    """Build the synthetic teleoperation corpus (a stand-in for DROID) as a LeRobot dataset."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from datafarm.errors import InputError
    from datafarm.export.lerobot import check_dataset_root
    from datafarm.reference.synthetic import build_corpus

    versions = {"v21": "v2.1", "v30": "v3.0"}
    if fmt not in versions:
        raise InputError(f"--format must be one of {sorted(versions)}, got {fmt!r}")
    check_dataset_root(Path(out), overwrite)
    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with _interruptible(f"{out}: synthesizing the corpus"), Progress(*columns) as bar:
        task = bar.add_task("synthesizing episodes", total=episodes)
        summary = build_corpus(
            Path(out),
            episodes,
            seed,
            version=versions[fmt],
            overwrite=overwrite,
            progress=lambda done: bar.update(task, completed=done),
        )
    typer.echo(summary.line())


@app.command("scene")
def scene(
    task: str = typer.Option(..., "--task", help="Task: plate, tray or sort."),
    seed: int = typer.Option(0, "--seed", min=0, help="Scene seed (same seed -> same scene)."),
    out: str = typer.Option(..., "--out", help="PNG file to write (the three camera views side by side)."),
) -> None:
    """Render the three camera views (exterior 1, exterior 2, wrist) of a task's initial scene."""
    from datafarm.sim.render import save_png, station_views
    from datafarm.sim.station import Station
    from datafarm.tasks.scenes import sample_scene

    spec = sample_scene(task, seed)
    station = Station(spec.objects)
    path = save_png(station_views(station.model, station.data), out)
    typer.echo(f"{spec.task} seed {spec.seed}: {spec.instruction!r} -> {path}")


FIT_SKIP_HELP = (
    "Invalid episodes (under 2 s, NaN, outside the joint limits, wrong fps...): --skip-invalid skips "
    "them and counts them by reason (printed and in the bundle), --strict stops at the first. "
    "Default: skip on a large corpus (RLDS, or 1,000 or more episodes in meta/info.json), strict "
    "on a smaller one."
)


@app.command("fit")
def fit(
    reference: str = typer.Option(..., "--reference", help="Reference dataset (LeRobot v2.1/v3.0 or RLDS)."),
    out: str = typer.Option(..., "--out", help="ReferenceModel bundle folder to write."),
    schedule: str = typer.Option("demo", "--schedule", help="Encoder schedule: paper (60 x 800) or demo."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split, the GMM, the encoder and the latent fit."),
    max_episodes: int | None = typer.Option(None, "--max-episodes", min=3, help="Read at most N episodes."),
    skip_invalid: bool | None = typer.Option(None, "--skip-invalid/--strict", help=FIT_SKIP_HELP),
    include_unsuccessful: bool = typer.Option(
        False,
        "--include-unsuccessful",
        help="Keep episodes the dataset flags unsuccessful (is_episode_successful false, as DROID's "
        "LeRobot port keeps its failed teleoperation episodes); by default they are left out and counted.",
    ),
    max_train_frames: int = typer.Option(
        1_000_000, "--max-train-frames", min=1, help="15 Hz frames of training episodes kept for E_phi."
    ),
    max_gmm_frames: int = typer.Option(
        1_000_000, "--max-gmm-frames", min=1, help="Moving frames kept for p_conf (paper: 987,631)."
    ),
    processes: int = typer.Option(
        1,
        "--processes",
        min=1,
        help="Encoder training processes (torch.distributed: gloo on CPU, NCCL on GPU).",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace a bundle already at --out (never anything else)."
    ),
    negatives: str | None = typer.Option(
        None, "--negatives", help="Planner trajectories (`datafarm negatives`): train with the Fisher term."
    ),
) -> None:
    """Fit the reference models (p_conf, E_phi, N(mu, Sigma)) and save a ReferenceModel bundle.

    The corpus is read once, streamed: memory is bounded by --max-train-frames and
    --max-gmm-frames (reproducible samples by a hash of the episode ids; a corpus under them is
    used whole). The detected layout and columns, the success filter and the skipped episodes
    are printed and recorded in the bundle. Without --negatives the encoder's objective is the
    paper's self-supervised one."""
    from datafarm.reference.fit import SCHEDULES, fit_reference
    from datafarm.reference.stream import SampleConfig

    if schedule not in SCHEDULES:
        from datafarm.errors import InputError

        raise InputError(f"--schedule must be one of {list(SCHEDULES)}, got {schedule!r}")
    sample = SampleConfig(max_train_frames=max_train_frames, max_gmm_frames=max_gmm_frames)
    with _interruptible(f"fitting {out}"):
        fit_reference(
            reference, out, schedule, seed, max_episodes,  # type: ignore[arg-type]
            skip_invalid=skip_invalid, include_unsuccessful=include_unsuccessful,
            overwrite=overwrite, negatives=negatives, sample_config=sample, processes=processes,
        )  # fmt: skip


@app.command("probe")
def probe_cmd(
    model: str = typer.Option(..., "--model", help="ReferenceModel bundle folder (`datafarm fit`)."),
    reference: str = typer.Option(..., "--reference", help="The reference dataset the bundle was fitted on."),
    planner: str | None = typer.Option(
        None,
        "--planner",
        help="Raw planner trajectories the model was not trained on (`datafarm negatives`).",
    ),
    episodes: int = typer.Option(32, "--episodes", min=1, help="Probe episodes per family."),
    seed: int = typer.Option(0, "--seed", min=0, help="Probe seed (same seed -> same probes)."),
    out: str | None = typer.Option(None, "--out", help="JSON file to write the figures to."),
) -> None:
    """Score planner motion the model never saw (constant-velocity lines, minimum-jerk moves,
    TOPP-RA paths, raw planner output with human jitter added) against its c_traj p99."""
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from datafarm.jsonutil import check_output_file, write_json_atomic
    from datafarm.reference.probes import (
        TARGET_ABOVE_P99,
        TARGET_REFERENCE_UNDER_P99,
        ProbeConfig,
        probe_model,
    )

    target = check_output_file(Path(out)) if out is not None else None
    report = probe_model(model, reference, planner, ProbeConfig(episodes=episodes, seed=seed))
    table = Table(title=f"datafarm probe {model} ({report.reference_episodes} reference episodes)")
    for col in ("motion", "windows", "above p99", "target", "median c_traj", "AUC"):
        table.add_column(col, justify="left" if col == "motion" else "right")
    for r in report.results:
        if r.family == "reference":
            goal = f"<= {1 - TARGET_REFERENCE_UNDER_P99:.0%}"
        else:
            goal = f">= {TARGET_ABOVE_P99[r.family]:.0%}"
        table.add_row(
            r.family,
            str(r.n_windows),
            f"{r.share_above_p99:.1%}",
            goal,
            f"{r.c_traj_median:.3g}",
            f"{r.auc:.3f}",
        )
    Console().print(table)
    if target is not None:
        write_json_atomic(target, report.to_dict())
        typer.echo(f"wrote {target}")


@app.command("negatives")
def negatives_cmd(
    tasks: str = typer.Option("plate,tray,sort", "--tasks", help="Comma-separated tasks: plate, tray, sort."),
    n: int = typer.Option(20, "--n", min=1, help="Planned trajectories per task."),
    seed: int | None = typer.Option(None, "--seed", min=0, help="First scene seed (default 100000)."),
    out: str = typer.Option(..., "--out", help="Dataset root (DIR/meta/info.json)."),
    max_attempts: int | None = typer.Option(
        None, "--max-attempts", min=1, help="Seeds to try per task (4 n)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a dataset datafarm wrote at --out."),
) -> None:
    """Plan raw-planner trajectories (not executed, not rendered) as negatives for `fit --negatives`."""
    from datafarm.export.lerobot import check_dataset_root
    from datafarm.reference.negatives import DEFAULT_FIRST_SEED, build_negatives
    from datafarm.tasks.scenes import TASKS

    names = [t.strip() for t in tasks.split(",") if t.strip()]
    bad = [t for t in names if t not in TASKS]
    if bad or not names:
        raise InputError(f"--tasks must name tasks of {list(TASKS)}, got {tasks!r}")
    check_dataset_root(Path(out), overwrite)
    first = DEFAULT_FIRST_SEED if seed is None else seed
    with _interruptible(f"{out}: planning negatives"):
        summary = build_negatives(
            out, names, n, first, max_attempts=max_attempts, overwrite=overwrite,
            progress=lambda task, done: typer.echo(f"{task}: {done}/{n}", err=True),
        )  # fmt: skip
    typer.echo(summary.line())


FORMAT_HELP = "openpi (LeRobot v2.1, openpi's DROID names) or lerobot (LeRobot v3.0, its DROID names, mp4)."


@app.command("generate")
def generate_cmd(
    task: str = typer.Option(..., "--task", help="Task: plate, tray or sort."),
    mode: str = typer.Option(
        "raw", "--mode", help="Planner mode: raw, no-joint, no-style, no-timing or datafarm."
    ),
    n: int = typer.Option(20, "--n", min=1, help="Successful demonstrations to write."),
    seed: int = typer.Option(0, "--seed", min=0, help="First generation seed."),
    out: str = typer.Option(..., "--out", help="Dataset root (DIR/meta/info.json)."),
    fmt: str = typer.Option("openpi", "--format", help=FORMAT_HELP),
    model: str | None = typer.Option(
        None, "--model", help="ReferenceModel bundle (needed by the alignment modes; raw: record only)."
    ),
    no_images: bool = typer.Option(False, "--no-images", help="Record without the camera images."),
    max_attempts: int | None = typer.Option(None, "--max-attempts", min=1, help="Seeds to try (4 n)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace a dataset datafarm wrote at --out (never anything else)."
    ),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="Processes running attempts (1); with --ray: Ray workers (1 per CPU)."
    ),
    ray: str | None = typer.Option(
        None, "--ray", help="Ray cluster to run on: 'local' starts one here, 'auto' or HOST:PORT joins one."
    ),
    retime: str = typer.Option(
        "paper", "--retime", help="Retiming: paper (16 x 500 Adam steps) or fast (halving, ~8x less time)."
    ),
) -> None:
    """Generate demonstrations: scene -> TAMP plan -> MuJoCo execution -> rubric -> LeRobot dataset.

    An interrupted run is resumed by the same command: it keeps the episodes committed at --out
    and goes on to --n (different settings are refused, naming them). The dataset is the same,
    byte for byte, with one process and with --ray under the same OMP_NUM_THREADS (the files that
    record wall times, meta/generate_log.jsonl and meta/alignment.jsonl, excepted).
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn
    from rich.table import Table

    from datafarm.export.formats import openpi_camera_warning
    from datafarm.pipeline.generate import generate
    from datafarm.sim.recorder import IMAGE_FEATURES

    columns = ("{task.description}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    bar = Progress(*columns)
    job = bar.add_task(f"{task} ({mode}): successes", total=n)
    started: list[bool] = []

    found, clock = [0], [time.perf_counter()]

    def on_start(count: int) -> None:  # every option and --out checked: the bar may open
        found[0], clock[0] = count, time.perf_counter()
        # After the checks, so that a refused command stays one line.
        warning = openpi_camera_warning(fmt, () if no_images else tuple(IMAGE_FEATURES.values()), out)
        if warning:
            typer.echo(warning, err=True)
        if count:
            typer.echo(f"resuming {out}: found {count} of {n} demonstrations")
        bar.update(job, completed=count)
        bar.start()
        started.append(True)

    def on_attempt(done: int, tried: int, rec: object) -> None:
        per_hour = 3600.0 * (done - found[0]) / max(time.perf_counter() - clock[0], 1e-9)
        what = f"{task} ({mode}): {tried} tried, {per_hour:.0f} demos/h, successes"
        bar.update(job, completed=done, description=what)

    try:
        with _interruptible(f"{out}: generating"):
            summary = generate(
                task, mode, n, seed, out, fmt, model, images=not no_images, progress=on_attempt,
                max_attempts=max_attempts, overwrite=overwrite, on_start=on_start,
                workers=workers if workers is not None else (0 if ray else 1), ray=ray, retime=retime,
            )  # fmt: skip
    finally:
        if started:
            bar.stop()
    table = Table(title=f"datafarm generate {task} --mode {mode} -> {summary.root}")
    table.add_column("item")
    table.add_column("value", justify="right")
    if summary.found:
        table.add_row("found (resumed)", str(summary.found))
    table.add_row("successes", f"{summary.successes} / {len(summary.attempts)} attempts")
    for reason, count in sorted(summary.failures.items()):
        table.add_row(f"failed: {reason}", str(count))
    table.add_row("wall time", f"{summary.wall_seconds:.1f} s")
    for stage, secs in summary.per_demo().items():
        table.add_row(f"{stage} per demo", f"{secs:.2f} s")
    Console().print(table)


@app.command("replay")
def replay_cmd(
    dataset: str = typer.Argument(..., help="A dataset written by `datafarm generate`."),
    episodes: str | None = typer.Option(
        None, "--episodes", help="Episode indices to replay, e.g. 0,2,5 or 0-9 (default: all)."
    ),
    convention: str = typer.Option(
        "droid", "--convention", help="droid; a wrong one shows the check fail: absolute, inverted-gripper."
    ),
    out: str | None = typer.Option(None, "--out", help="Also write the results as JSON to this file."),
) -> None:
    """Replay recorded actions open loop through DROID's interface; score the rubric, report the drift."""
    from rich.console import Console
    from rich.table import Table

    from datafarm.jsonutil import check_output_file, write_json_atomic
    from datafarm.pipeline.replay import replay_dataset

    wanted = parse_indices(episodes) if episodes is not None else None
    if out is not None:
        check_output_file(Path(out))
    summary = replay_dataset(dataset, wanted, convention, progress=lambda e: typer.echo(_replay_line(e)))
    table = Table(title=f"datafarm replay {dataset} ({summary.task}, convention {convention})")
    for col in ("episodes", "reproduced", "replay successes", "median drift (rad)", "max drift (rad)"):
        table.add_column(col, justify="right")
    eps = summary.episodes
    table.add_row(
        str(len(eps)), f"{sum(e.reproduced for e in eps)} ({100 * summary.reproduced_fraction:.0f} %)",
        str(sum(e.success for e in eps)), f"{summary.median_drift:.2e}",
        f"{max((e.drift_max for e in eps), default=float('nan')):.2e}",
    )  # fmt: skip
    Console().print(table)
    if out is not None:
        write_json_atomic(Path(out), summary.to_dict())


def _replay_line(e: object) -> str:
    from datafarm.pipeline.replay import ReplayedEpisode

    assert isinstance(e, ReplayedEpisode)
    met = sum(e.subgoals.values())
    return (
        f"episode {e.episode_index} (seed {e.seed}): {'success' if e.success else 'failure'} "
        f"({met}/{len(e.subgoals)} subgoals; recorded {'success' if e.recorded_success else 'failure'}), "
        f"drift median {e.drift_median:.1e} rad, max {e.drift_max:.1e} rad"
    )


@app.command("evaluate")
def evaluate_cmd(
    policy: str = typer.Option(..., "--policy", help="ws://HOST:PORT, replay:DATASET or lerobot:PATH."),
    out: str = typer.Option(..., "--out", help="Folder for trials, videos and the summary."),
    task: str | None = typer.Option(
        None, "--task", help="plate, tray, sort or cloth (evaluation only); default: the dataset's."
    ),
    trials: int = typer.Option(20, "--trials", min=1, help="Trials (scenes) to run."),
    first_trial: int = typer.Option(0, "--first-trial", min=0, help="Skip this many scenes first."),
    scenes: str | None = typer.Option(
        None, "--scenes", help="Take the scenes from this generated dataset's episodes (default: eval seeds)."
    ),
    convention: str = typer.Option(
        "droid",
        "--convention",
        help="Replay only; a wrong one shows the check fail: positions, inverted-gripper.",
    ),
    open_loop_horizon: int = typer.Option(8, "--open-loop-horizon", min=1, help="Chunk rows per request."),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="15 Hz frames per trial."),
    no_video: bool = typer.Option(False, "--no-video", help="Write no mp4 of the exterior camera."),
    video_every: int = typer.Option(2, "--video-every", min=1, help="Film every N-th frame (2: 7.5 fps)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes running trials side by side."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Run failed trials on disk again."),
    name: str | None = typer.Option(
        None,
        "--name",
        help="Label of this policy's results (default: its kind and address or folder). Give each "
        "checkpoint served at one address its own, or a second one resumes the first's trials.",
    ),
) -> None:
    """Score a policy on a task in simulation through DROID's interface (openpi's DROID client).

    Re-running the same command resumes it; the summary covers every run under --out."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from datafarm.evaluate.run import EvaluateConfig, evaluate, summary_table

    cfg = EvaluateConfig(
        policy, task, trials, first_trial, scenes, convention, open_loop_horizon, max_frames,
        not no_video, video_every, workers, retry_failed, name,
    )  # fmt: skip
    bar = Progress("{task.description}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    job = bar.add_task("trials", total=trials)

    def on_trial(done: int, total: int, rec: dict | None) -> None:
        if rec is None:
            if done:
                unnamed = cfg.spec.kind == "ws" and name is None
                hint = f" of the policy at {policy} (a new checkpoint there needs --name)" if unnamed else ""
                typer.echo(f"resuming {out}: found {done} of {total} trials{hint}")
            bar.update(job, completed=done, total=total)
            bar.start()
            return
        what = "success" if rec["success"] else ("failed: " + rec["reason"] if rec["reason"] else "failure")
        bar.console.print(f"trial {rec['trial']} (seed {rec['seed']}): {what}, {rec['wall_s']:.0f} s")
        bar.update(job, completed=done)

    try:
        with _interruptible(f"{out}: evaluating"):
            mine, runs = evaluate(cfg, out, on_trial)
    finally:
        bar.stop()
    Console().print(summary_table([mine]))
    typer.echo(f"trials in {mine.folder}; every run under {out}: {Path(out) / 'summary.md'} ({len(runs)})")


@app.command("serve")
def serve_cmd(
    policy: str = typer.Option(..., "--policy", help="replay:DATASET or lerobot:PATH."),
    host: str = typer.Option("0.0.0.0", "--host", help="Address to listen on."),
    port: int = typer.Option(8000, "--port", min=0, help="Port (0: any free one, printed)."),
    convention: str = typer.Option(
        "droid", "--convention", help="Replay only: droid, positions, inverted-gripper."
    ),
) -> None:
    """Serve a policy over openpi's websocket protocol (for `datafarm evaluate --policy ws://...`)."""
    from datafarm.evaluate.serve import serve_policy

    server = serve_policy(policy, host, port, convention)
    typer.echo(f"serving {policy} on ws://{host}:{server.socket.getsockname()[1]}")
    sys.stdout.flush()
    with _interruptible(f"serving {policy}"):
        server.serve_forever()


def parse_indices(text: str) -> list[int]:
    """Episode indices from "0,2,5" or "0-9" (or both, "0-3,7"); InputError naming --episodes."""
    out: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise InputError(f"--episodes: {part!r} is not an index or a range like 0-9")
        lo, hi = int(match.group(1)), int(match.group(2) or match.group(1))
        if hi < lo:
            raise InputError(f"--episodes: range {part.strip()!r} is empty")
        out.extend(range(lo, hi + 1))
    return out


@app.command("report", context_settings={"allow_extra_args": True})
def report_cmd(
    ctx: typer.Context,
    model: str = typer.Option(..., "--model", help="ReferenceModel bundle (from `datafarm fit`)."),
    reference: str = typer.Option(..., "--reference", help="The reference dataset the model was fit on."),
    data: str = typer.Option(
        ..., "--data", help="NAME=DIR of a generated dataset; more NAME=DIR may follow it."
    ),
    out: str = typer.Option(..., "--out", help="Report folder (report.md, figures, metrics.json)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the frame subsampling."),
    max_frames: int = typer.Option(20_000, "--max-frames", min=100, help="Frames per source in the PCA."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a report already at --out."),
) -> None:
    """The alignment report: PCA of configurations and of trajectory embeddings, costs, speeds, success.

    Example: datafarm report --model M --reference REF --out R --data raw=D1 datafarm=D2
    """
    from rich.console import Console

    from datafarm.reference.bundle import ReferenceModel
    from datafarm.report import build_report, parse_data_args

    sources = parse_data_args([data, *ctx.args])
    summary = build_report(
        ReferenceModel.load(model), Path(reference), sources, Path(out), max_frames=max_frames, seed=seed,
        progress=typer.echo, overwrite=overwrite,
    )  # fmt: skip
    Console().print(summary.table())
    typer.echo(f"report written to {Path(out) / 'report.md'} (numbers in {Path(out) / 'metrics.json'})")


@app.command("demo")
def demo_cmd(
    out: str = typer.Option("runs/demo", "--out", help="Folder for the corpus, model, datasets and report."),
    task: str = typer.Option("plate", "--task", help="Task: plate, tray or sort."),
    n: int = typer.Option(2, "--n", min=1, help="Successful demonstrations per mode."),
    episodes: int = typer.Option(300, "--episodes", min=20, help="Reference corpus size."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of every stage."),
    ablations: bool = typer.Option(False, "--ablations", help="Also generate the three ablation modes."),
    no_images: bool = typer.Option(False, "--no-images", help="Record without the camera images."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes generating demonstrations."),
    negatives: int = typer.Option(
        5,
        "--negatives",
        min=0,
        help="Raw plans per task (plate, tray) the encoder is trained against (0: none).",
    ),
) -> None:
    """The main job on the built-in data: corpus -> reference model -> raw and datafarm data -> report.

    Stages whose inputs did not change since the last run are reused (see `out/stamps/`).
    """
    from datafarm.pipeline.demo import DemoConfig, run_demo

    cfg = DemoConfig(
        out, task, n, episodes, seed, ablations, images=not no_images, workers=workers, negatives=negatives
    )
    result = run_demo(cfg, say=typer.echo)
    typer.echo(f"reference corpus: {result.reference}")
    typer.echo(f"reference model:  {result.model}")
    for mode, path in result.datasets.items():
        typer.echo(f"dataset ({mode}): {path}")
    typer.echo(f"report:           {result.report / 'report.md'} (numbers in metrics.json)")
    ran = ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items()) or "nothing (all up to date)"
    typer.echo(f"ran: {ran}")


@app.command("convert")
def convert_cmd(
    src: str = typer.Argument(..., help="A dataset datafarm wrote."),
    fmt: str = typer.Option(..., "--format", help=FORMAT_HELP),
    out: str = typer.Option(..., "--out", help="The new dataset's root."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a dataset datafarm wrote at --out."),
) -> None:
    """Rewrite a dataset in another --format without re-simulating (all or nothing at --out)."""
    from datafarm.export.convert import convert

    with _interruptible(f"{out}: converting"):
        summary = convert(src, fmt, out, overwrite=overwrite)
    if summary.warning:
        typer.echo(summary.warning, err=True)
    typer.echo(summary.line())


@app.command("export-openpi")
def export_openpi_cmd(
    dataset: str = typer.Argument(
        ..., help="A dataset in the openpi format (datafarm generate --format openpi)."
    ),
    repo_id: str = typer.Option(
        ..., "--repo-id", help="The name openpi will read it by, e.g. me/plate_datafarm."
    ),
    copy: bool = typer.Option(False, "--copy", help="Copy the dataset instead of linking it."),
) -> None:
    """Place a dataset under $HF_LEROBOT_HOME/REPO_ID for openpi; print its config and norm-stats command."""
    from datafarm.export.openpi import export_openpi

    placed = export_openpi(dataset, repo_id, copy=copy)
    if placed.warning:
        typer.echo(placed.warning, err=True)
    typer.echo(f"{placed.how}: {placed.target}")
    typer.echo("add to openpi's src/openpi/training/config.py (_CONFIGS):")
    typer.echo("\n".join(placed.config_lines))
    typer.echo(
        f"then, in openpi (optional: the config reuses DROID's statistics): {placed.norm_stats_command}"
    )


def run() -> None:
    """Console-script entry point: run the app, turning DatafarmError into one line and exit 2
    (RunInterruptedError: exit 130); with --debug the traceback is shown instead."""
    try:
        app()
    except RunInterruptedError as exc:
        if _DEBUG[0]:
            raise
        print(f"datafarm: {exc}", file=sys.stderr)
        sys.exit(130)
    except DatafarmError as exc:
        if _DEBUG[0]:
            raise
        print("datafarm: error: " + " ".join(str(exc).split()), file=sys.stderr)  # one line, always
        sys.exit(2)
