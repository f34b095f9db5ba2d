"""`generate`: option checks, the failure accounting and run files, and (slow) a real dataset."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.pipeline.generate import GenerateConfig, generate
from datafarm.planning.tamp import PlannerConfig
from datafarm.tasks.scenes import EVAL_SEED_START


def test_alignment_modes_without_a_model_are_refused_with_a_clear_message(tmp_path: Path) -> None:
    for mode in ("no-joint", "no-style", "no-timing", "datafarm"):
        with pytest.raises(ConfigError, match=f"--mode {mode} needs --model"):
            generate("plate", mode=mode, n=1, out=tmp_path / "d")
    with pytest.raises(InputError, match="--mode must be one of"):
        generate("plate", mode="aligned", n=1, out=tmp_path / "d")
    assert not (tmp_path / "d").exists()


def test_bad_options_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--task"):
        GenerateConfig(task="stack")
    with pytest.raises(InputError, match="--format"):
        GenerateConfig(task="plate", fmt="v20")
    with pytest.raises(InputError, match="--workers"):
        GenerateConfig(task="plate", workers=0)
    with pytest.raises(InputError, match="generation seeds"):
        generate("plate", n=2, seed=EVAL_SEED_START - 1, out=tmp_path / "d")


def test_failures_are_counted_logged_and_the_config_saved(tmp_path: Path) -> None:
    """A planner that can never find IK (TCP 20 cm above every grasp) fails every seed as 'no IK';
    nothing is written but the run files, and each attempt is logged with its reason."""
    torch.set_num_threads(1)
    planner = PlannerConfig(min_tcp_height=0.2, max_skeletons=1, max_placements=1)
    root = tmp_path / "d"
    summary = generate("plate", n=1, seed=5, out=root, images=False, max_attempts=2, planner=planner)
    assert summary.successes == 0
    assert summary.failures == {"no IK": 2}
    assert [r.seed for r in summary.attempts] == [5, 6]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 0 and info["fps"] == 15
    prov = json.loads((root / "meta" / "datafarm.json").read_text())
    assert prov["config"]["task"] == "plate" and prov["config"]["mode"] == "raw"
    assert prov["planner"]["min_tcp_height"] == 0.2
    log = [json.loads(line) for line in (root / "meta" / "generate_log.jsonl").read_text().splitlines()]
    assert [row["outcome"] for row in log] == ["no IK", "no IK"]
    assert (root / "meta" / "alignment.jsonl").read_text() == ""  # no episode, no record
    assert summary.stage_seconds["plan"] > 0 and summary.stage_seconds["write"] == 0


def test_worker_processes_log_every_attempt_in_seed_order(tmp_path: Path) -> None:
    """The same never-IK planner with 2 worker processes: 3 attempts, logged in seed order."""
    planner = PlannerConfig(min_tcp_height=0.2, max_skeletons=1, max_placements=1)
    root = tmp_path / "d"
    summary = generate(
        "plate", n=1, seed=5, out=root, images=False, max_attempts=3, planner=planner, workers=2
    )
    assert summary.successes == 0 and summary.failures == {"no IK": 3}
    log = [json.loads(line) for line in (root / "meta" / "generate_log.jsonl").read_text().splitlines()]
    assert [row["seed"] for row in log] == [5, 6, 7]
    # How the run was spread is not provenance: the same dataset has the same meta/datafarm.json.
    assert "workers" not in json.loads((root / "meta" / "datafarm.json").read_text())["config"]


@pytest.mark.slow
def test_two_workers_write_the_same_dataset_as_one(tmp_path: Path) -> None:
    """Tray seeds 0 and 1 (each plans in seconds) with 1 and with 2 worker processes: the same
    episodes in the same order, the same frames."""
    from datafarm.reference.readers import read_episodes

    torch.set_num_threads(1)  # the workers' setting: the same floating-point paths
    eps = {}
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        summary = generate("tray", n=2, seed=0, out=root, images=False, max_attempts=3, workers=workers)
        assert summary.successes == 2
        eps[workers] = list(read_episodes(root))
        lines = (root / "meta" / "alignment.jsonl").read_text().splitlines()
        assert [json.loads(line)["episode_index"] for line in lines] == [0, 1]
    assert [e.source for e in eps[1]] == [e.source for e in eps[2]]
    for a, b in zip(eps[1], eps[2], strict=True):
        assert a.num_frames == b.num_frames
        np.testing.assert_allclose(a.joint_position, b.joint_position, atol=1e-6)


@pytest.mark.slow
def test_generate_writes_a_readable_dataset(tmp_path: Path) -> None:
    from datafarm.reference.readers import read_episodes

    torch.set_num_threads(1)
    root = tmp_path / "plate"
    summary = generate("plate", n=1, seed=0, out=root, images=True, max_attempts=3)
    assert summary.successes == 1
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["fps"] == 15 and info["robot_type"] == "panda" and info["codebase_version"] == "v2.1"
    feats = info["features"]
    for key in ("exterior_image_1_left", "exterior_image_2_left", "wrist_image_left"):
        assert feats[key]["dtype"] == "image" and feats[key]["shape"] == [180, 320, 3]
    assert feats["joint_position"]["shape"] == [7] and feats["actions"]["shape"] == [8]
    table = pq.read_table(root / "data" / "chunk-000" / "episode_000000.parquet")
    T = table.num_rows
    q = np.array(table.column("joint_position").to_pylist(), dtype=np.float32)
    actions = np.array(table.column("actions").to_pylist(), dtype=np.float32)
    assert q.shape == (T, 7) and actions.shape == (T, 8)
    assert np.abs(actions[:, :7]).max() <= 1.0
    t = np.array(table.column("timestamp").to_pylist())
    np.testing.assert_allclose(np.diff(t), 1 / 15, atol=1e-4)
    (ep,) = list(read_episodes(root))
    assert ep.num_frames == T and ep.instruction == "Place the toys on the plate with no collisions"
    np.testing.assert_allclose(ep.joint_position, q, atol=1e-6)


def test_cli_generate_refuses_alignment_modes_without_a_model(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from datafarm.cli import app

    result = CliRunner().invoke(
        app, ["generate", "--task", "plate", "--mode", "no-style", "--out", str(tmp_path / "d")]
    )
    assert result.exit_code != 0
    assert isinstance(result.exception, ConfigError)
    assert "needs --model" in str(result.exception)
    assert not (tmp_path / "d").exists()


def _children(pid: int) -> list[int]:
    """Live (not zombie) child processes of `pid` (Linux /proc)."""
    path = Path(f"/proc/{pid}/task/{pid}/children")
    kids = [int(k) for k in path.read_text().split()] if path.exists() else []
    return [k for k in kids if _alive(k)]


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from /proc")
def test_sigterm_to_a_two_worker_run_stops_its_workers(tmp_path: Path) -> None:
    """`kill` of a run with worker processes exits 128 + SIGTERM and takes the workers with it,
    while they are still planning (raw tray seeds take seconds to minutes each)."""
    script = (
        "from datafarm.pipeline.generate import generate\n"
        f"generate('tray', n=20, out={str(tmp_path / 'd')!r}, images=False, workers=2)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 120
        while len(_children(proc.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
        kids = _children(proc.pid)
        assert len(kids) >= 2, "the workers did not start"
        time.sleep(10.0)  # past the workers' start-up: they are planning
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 30
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not any(_alive(k) for k in kids)
    finally:
        proc.kill()
