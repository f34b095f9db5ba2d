"""`datafarm replay`: recorded actions played back open loop reproduce the demonstration, and a
wrong action convention does not (so the check can fail)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from datafarm.cli import app, parse_indices
from datafarm.errors import DataError, InputError, OutputError
from datafarm.pipeline.replay import replay_dataset, replay_episode
from datafarm.sim.execute import ExecutionResult, execute
from datafarm.sim.station import Station
from datafarm.tasks.rubric import score
from datafarm.tasks.scenes import sample_scene
from tests.sim.test_execute import NO_IMAGES, PICK, _pick_plan, pick_configs  # noqa: F401

SCENE_SEED = 3  # the scene of the scripted pick in tests/sim/test_execute.py


@pytest.fixture(scope="module")
def plate_station() -> Station:
    return Station(sample_scene("plate", SCENE_SEED).objects)


@pytest.fixture(scope="module")
def scripted_pick(plate_station: Station, pick_configs: tuple[np.ndarray, np.ndarray]) -> ExecutionResult:  # noqa: F811
    result = execute(
        plate_station, _pick_plan(*pick_configs, PICK, PICK), "pick", "test:ep000000", None, NO_IMAGES
    )
    assert result.ok, result.failure
    return result


def test_replay_reproduces_the_execution_bit_for_bit(scripted_pick: ExecutionResult) -> None:
    ep = scripted_pick.recording.episode
    replayed, subgoals = replay_episode(ep, "plate", SCENE_SEED, q_start=scripted_pick.q_start)
    np.testing.assert_array_equal(replayed.joint_position, ep.joint_position)
    np.testing.assert_array_equal(replayed.gripper_position, ep.gripper_position)
    assert subgoals == dict(score("plate", scripted_pick.recording.trace).subgoals)
    assert subgoals["pink_toy_lifted"]


@pytest.mark.parametrize("convention", ["absolute", "inverted-gripper"])
def test_a_wrong_convention_does_not_reproduce_it(scripted_pick: ExecutionResult, convention: str) -> None:
    ep = scripted_pick.recording.episode
    replayed, subgoals = replay_episode(ep, "plate", SCENE_SEED, convention, scripted_pick.q_start)
    assert not subgoals["pink_toy_lifted"]
    assert np.abs(replayed.joint_position - ep.joint_position).max() > 0.05 or convention != "absolute"


def test_replay_needs_a_generated_dataset(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"datafarm\.json: not found"):
        replay_dataset(tmp_path)
    bad = CliRunner().invoke(app, ["replay", str(tmp_path), "--out", str(tmp_path)])
    assert isinstance(bad.exception, OutputError) and "is a folder" in str(bad.exception)
    bad = CliRunner().invoke(app, ["replay", str(tmp_path), "--episodes", "3-1"])
    assert isinstance(bad.exception, InputError) and "range '3-1' is empty" in str(bad.exception)
    with pytest.raises(InputError, match="--convention"):
        replay_dataset(tmp_path, convention="backwards")
    assert parse_indices("0-3,7") == [0, 1, 2, 3, 7]
    with pytest.raises(InputError, match="--episodes"):
        parse_indices("a-b")


@pytest.mark.slow
def test_generated_dataset_replays_through_the_cli(tmp_path: Path) -> None:
    """A real `generate` run (tray, raw, 2 demonstrations, no images), replayed by the command
    line: every episode reproduces its success, its drift at the dataset's float32 precision (the
    replay itself is exact, see above); with the gripper inverted none
    does (with absolute targets, likewise)."""
    ds = tmp_path / "tray"
    runner = CliRunner()
    gen = runner.invoke(app, ["generate", "--task", "tray", "--n", "2", "--out", str(ds), "--no-images"])
    assert gen.exit_code == 0, gen.output
    out = tmp_path / "replay.json"
    rep = runner.invoke(app, ["replay", str(ds), "--out", str(out)])
    assert rep.exit_code == 0, rep.output
    summary = json.loads(out.read_text())
    assert summary["task"] == "tray" and len(summary["episodes"]) == 2
    assert summary["reproduced_fraction"] == 1.0 and summary["median_drift"] < 0.01
    assert all(e["success"] and e["drift_max"] < 5e-7 for e in summary["episodes"])
    for convention in ("inverted-gripper", "absolute"):
        bad = tmp_path / f"{convention}.json"
        wrong = runner.invoke(
            app, ["replay", str(ds), "--episodes", "0-1", "--convention", convention, "--out", str(bad)]
        )
        assert wrong.exit_code == 0, wrong.output
        assert json.loads(bad.read_text())["reproduced_fraction"] <= 0.1, convention
    alignment = [json.loads(line) for line in (ds / "meta" / "alignment.jsonl").read_text().splitlines()]
    for row in alignment:
        tracking = row["execution"]["tracking_error"]
        assert max(tracking["frame_median"]) < 0.01 and len(tracking["frame_max"]) == 7
        assert max(row["execution"]["executed_limits"]["velocity_ratio"]) <= 1.0
