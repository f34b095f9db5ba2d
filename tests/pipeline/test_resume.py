"""Resuming `generate`: a re-run continues after the seeds already tried, the dataset says when it
is complete, and (slow) a real `datafarm generate` killed with SIGKILL and interrupted with
SIGINT resumes to N with every committed episode read back once."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from datafarm.errors import DataError, OutputError
from datafarm.pipeline.generate import generate
from datafarm.planning.tamp import PlannerConfig

# A planner that never finds IK (TCP 20 cm above every grasp): each attempt fails fast.
NEVER_IK = PlannerConfig(min_tcp_height=0.2, max_skeletons=1, max_placements=1)


def _log_seeds(root: Path) -> list[int]:
    lines = (root / "meta" / "generate_log.jsonl").read_text().splitlines()
    return [json.loads(line)["seed"] for line in lines]


def _provenance(root: Path) -> dict:
    return json.loads((root / "meta" / "datafarm.json").read_text())


def test_a_rerun_tries_only_the_seeds_not_tried_yet(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    root = tmp_path / "d"
    first = generate("plate", n=1, seed=5, out=root, images=False, max_attempts=2, planner=NEVER_IK)
    assert [r.seed for r in first.attempts] == [5, 6] and _provenance(root)["complete"] is True
    again = generate("plate", n=1, seed=5, out=root, images=False, max_attempts=3, planner=NEVER_IK)
    assert [r.seed for r in again.attempts] == [7] and again.found == 0
    assert _log_seeds(root) == [5, 6, 7]
    done = generate("plate", n=1, seed=5, out=root, images=False, max_attempts=3, planner=NEVER_IK)
    assert done.attempts == () and _log_seeds(root) == [5, 6, 7]


def test_a_cut_log_line_is_dropped_and_the_seed_tried_again(tmp_path: Path) -> None:
    """A kill in the middle of writing the log leaves half a line: it is dropped on resume."""
    root = tmp_path / "d"
    generate("plate", n=1, seed=5, out=root, images=False, max_attempts=2, planner=NEVER_IK)
    log = root / "meta" / "generate_log.jsonl"
    lines = log.read_text().splitlines()
    log.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    again = generate("plate", n=1, seed=5, out=root, images=False, max_attempts=2, planner=NEVER_IK)
    assert [r.seed for r in again.attempts] == [6] and _log_seeds(root) == [5, 6]


def test_an_empty_interrupted_dataset_does_not_block_other_settings(tmp_path: Path) -> None:
    """No episode committed yet: another --task starts afresh instead of being refused."""
    root = tmp_path / "d"
    generate("plate", n=1, seed=5, out=root, images=False, max_attempts=1, planner=NEVER_IK)
    summary = generate("tray", n=1, seed=5, out=root, images=False, max_attempts=1, planner=NEVER_IK)
    assert summary.task == "tray" and _provenance(root)["config"]["task"] == "tray"
    assert _log_seeds(root) == [5]


HOLDER = """
import sys, time
from pathlib import Path
from datafarm.procs import exclusive_writer
with exclusive_writer(Path(sys.argv[1]), "test holder"):
    print("held", flush=True)
    time.sleep(120)
"""


def test_a_folder_another_live_run_writes_is_refused_until_that_run_dies(tmp_path: Path) -> None:
    root = tmp_path / "d"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(root)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        with pytest.raises(OutputError, match=f"^{root}: another `datafarm generate` is writing here; wait"):
            generate("tray", n=1, out=root, images=False, planner=NEVER_IK, max_attempts=1)
        assert list(root.iterdir()) == []  # refused before it wrote anything
    finally:
        holder.kill()  # SIGKILL: the lock goes with the process
        holder.wait(timeout=10)
    summary = generate("tray", n=1, out=root, images=False, planner=NEVER_IK, max_attempts=1)
    assert summary.failures and _log_seeds(root) == [0]


def test_a_planner_change_is_refused_once_episodes_exist(tmp_path: Path) -> None:
    from tests.export.test_lerobot import make_episode

    root = tmp_path / "d"
    generate("plate", n=2, seed=5, out=root, images=False, max_attempts=2, planner=NEVER_IK)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 0 and "complete" not in info  # LeRobot's file stays LeRobot's
    # commit one episode as generate would (its alignment record first), then change the planner
    import numpy as np

    from datafarm.export.lerobot import DatasetSpec, LeRobotWriter

    spec = DatasetSpec(cartesian=True, source_prefix="datafarm")
    writer = LeRobotWriter(root, spec, resume=True, provenance=_provenance(root))
    (root / "meta" / "alignment.jsonl").write_text(json.dumps({"seed": 7, "episode_index": 0}) + "\n")
    writer.add_episode(make_episode(np.random.default_rng(0), 0))
    other = PlannerConfig(min_tcp_height=0.19, max_skeletons=1, max_placements=1)
    with pytest.raises(
        DataError, match=r"holds 1 demonstrations generated with other settings: planner\.min_tcp_height"
    ):
        generate("plate", n=2, seed=5, out=root, images=False, max_attempts=4, planner=other)
    # the same settings resume after seed 7 (the committed episode's), keeping episode 0
    summary = generate("plate", n=2, seed=5, out=root, images=False, max_attempts=4, planner=NEVER_IK)
    assert summary.found == 1 and [r.seed for r in summary.attempts] == [8]
    assert _log_seeds(root) == [5, 6, 7, 8]


# ---------------------------------------------------------------- real processes, killed


def _committed(root: Path) -> int:
    try:
        return int(json.loads((root / "meta" / "info.json").read_text())["total_episodes"])
    except (OSError, ValueError, KeyError):
        return 0


def _start(root: Path, n: int) -> subprocess.Popen[str]:
    exe = Path(sys.executable).with_name("datafarm")
    argv = [
        str(exe),
        "generate",
        "--task",
        "tray",
        "--mode",
        "raw",
        "--n",
        str(n),
        "--no-images",
        "--out",
        str(root),
    ]
    # SIGINT at its default in the child even where this test runs in the background (a shell
    # starts background jobs with SIGINT ignored, and Python then never raises KeyboardInterrupt).
    return subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip


def _wait_for(root: Path, proc: subprocess.Popen[str], episodes: int, timeout: float = 400) -> None:
    deadline = time.monotonic() + timeout
    while _committed(root) < episodes:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no episode committed in time"
        time.sleep(0.2)


@pytest.mark.slow
def test_killed_and_interrupted_runs_resume_to_n(tmp_path: Path) -> None:
    """`datafarm generate --task tray --n 4`: SIGKILL right after its first commit, SIGINT right
    after the resumed run's next one, then a third run to the end; each run keeps what the last
    committed and the dataset holds 4 distinct episodes in seed order, each read back whole.
    (n = 4: with background encoding a success is committed when the next attempt is done, so
    a resumed run's last two commits come together; the SIGINT must find the run still going.)"""
    from datafarm.reference.readers import read_episodes

    root, N = tmp_path / "d", 4
    proc = _start(root, N)
    _wait_for(root, proc, 1)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert _provenance(root)["complete"] is False
    killed_at = _committed(root)

    proc = _start(root, N)
    _wait_for(root, proc, killed_at + 1)
    assert _committed(root) < N  # still running
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (killed_at, _committed(root), out, err)
    assert f"resuming {root}: found {killed_at} of {N} demonstrations" in out
    interrupted_at = _committed(root)
    # --no-images: the openpi camera warning comes first (once the run has started), then one line.
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("warning: ")]
    assert lines == [f"datafarm: {root}: interrupted with {interrupted_at} of {N} demonstrations committed; "
                     "run the same command again to resume"]  # fmt: skip
    assert err.startswith(f"warning: {root}: --format openpi targets openpi")
    assert "Traceback" not in err

    proc = _start(root, N)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert f"found {interrupted_at} of {N} demonstrations" in out
    assert _provenance(root)["complete"] is True

    eps = list(read_episodes(root))
    info = json.loads((root / "meta" / "info.json").read_text())
    assert len(eps) == info["total_episodes"] == N
    assert sum(e.num_frames for e in eps) == info["total_frames"]
    align = [json.loads(line) for line in (root / "meta" / "alignment.jsonl").read_text().splitlines()]
    assert [a["episode_index"] for a in align] == list(range(N))
    seeds = [a["seed"] for a in align]
    assert seeds == sorted(set(seeds))  # no episode twice, in seed order
    log = [json.loads(line) for line in (root / "meta" / "generate_log.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in log] == sorted({r["seed"] for r in log})  # every seed tried once
    assert [r["seed"] for r in log if r["outcome"] == "success"] == seeds
    assert [r["episode_index"] for r in log if r["outcome"] == "success"] == list(range(N))
