"""`datafarm evaluate` on a recorded scripted pick (plate scene 3): the replay policy through the
DROID-interface environment reproduces `replay_episode` frame for frame, wrong conventions do
not lift the toy, bad chunks fail the trial, and the command line talks to a real server in a
subprocess, writes trials, videos and a summary, and resumes."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from datafarm.cli import app
from datafarm.errors import InputError, PolicyError
from datafarm.evaluate.env import EnvConfig, check_chunk, observation, rollout
from datafarm.evaluate.policies import ReplayPolicy, ReplaySource, parse_policy, replay_chunk, sent_actions
from datafarm.export.lerobot import DatasetSpec, LeRobotWriter
from datafarm.pipeline.replay import replay_episode
from datafarm.sim.execute import ExecutionResult, execute
from datafarm.sim.station import EXTERIOR_1, WRIST, Station
from datafarm.tasks.scenes import sample_scene
from tests.sim.test_execute import NO_IMAGES, PICK, _pick_plan, pick_configs  # noqa: F401

SEED = 3  # the scripted pick's scene (tests/sim/test_execute.py)


@pytest.fixture(scope="module")
def plate_station() -> Station:
    return Station(sample_scene("plate", SEED).objects)


@pytest.fixture(scope="module")
def pick(plate_station: Station, pick_configs: tuple[np.ndarray, np.ndarray]) -> ExecutionResult:  # noqa: F811
    result = execute(
        plate_station, _pick_plan(*pick_configs, PICK, PICK), "pick", "test:ep000000", None, NO_IMAGES
    )
    assert result.ok, result.failure
    return result


def _source(pick: ExecutionResult, convention: str = "droid") -> ReplaySource:
    return ReplaySource(0, SEED, pick.q_start, sent_actions(pick.recording.episode, convention))


def _no_video(frames: int) -> EnvConfig:
    return EnvConfig(max_frames=frames, video=False)


def test_replay_through_the_environment_is_replay_episode(pick: ExecutionResult) -> None:
    ep = pick.recording.episode
    policy = ReplayPolicy([_source(pick)])
    got = rollout("plate", SEED, policy.infer, _no_video(ep.num_frames), pick.q_start)
    want, subgoals = replay_episode(ep, "plate", SEED, q_start=pick.q_start)
    np.testing.assert_array_equal(got.episode.joint_position, want.joint_position)
    np.testing.assert_array_equal(got.episode.actions, ep.actions)
    assert got.subgoals == subgoals and got.subgoals["pink_toy_lifted"]
    assert got.requests == -(-ep.num_frames // 8)  # one request per 8 frames, the first at frame 0


@pytest.mark.parametrize("convention", ["positions", "inverted-gripper"])
def test_a_wrong_convention_does_not_lift_the_toy(pick: ExecutionResult, convention: str) -> None:
    policy = ReplayPolicy([_source(pick, convention)])
    got = rollout("plate", SEED, policy.infer, _no_video(pick.recording.num_frames), pick.q_start)
    assert not got.subgoals["pink_toy_lifted"] and got.progress == 0.0


def test_observation_is_openpis_droid_request(plate_station: Station) -> None:
    images = {EXTERIOR_1: np.full((180, 320, 3), 9, np.uint8), WRIST: np.zeros((180, 320, 3), np.uint8)}
    obs = observation(plate_station, images, "Place the toys", 5, 16)
    assert obs["observation/exterior_image_1_left"].shape == (224, 224, 3)
    assert obs["observation/exterior_image_1_left"][112, 112, 0] == 9
    assert obs["observation/wrist_image_left"].dtype == np.uint8
    np.testing.assert_array_equal(obs["observation/joint_position"], plate_station.arm_q())
    assert obs["observation/gripper_position"].shape == (1,) and obs["prompt"] == "Place the toys"
    assert (obs["datafarm/scene_seed"], obs["datafarm/frame"]) == (5, 16)


def test_bad_chunks_are_policy_errors() -> None:
    assert check_chunk({"actions": np.zeros((10, 8))}, 8).shape == (10, 8)
    with pytest.raises(PolicyError, match=r"bad action shape \(10, 7\)"):
        check_chunk({"actions": np.zeros((10, 7))}, 8)
    with pytest.raises(PolicyError, match=r"bad action shape \(4, 8\)"):
        check_chunk({"actions": np.zeros((4, 8))}, 8)
    nan = np.zeros((10, 8))
    nan[3, 5] = np.nan
    with pytest.raises(PolicyError, match=r"not finite \(row 3, entry 5\)"):
        check_chunk({"actions": nan}, 8)
    with pytest.raises(PolicyError, match="no 'actions'"):
        check_chunk({"act": 1}, 8)
    a = np.arange(16.0).reshape(2, 8)
    chunk = replay_chunk(a, 1, 4)  # the last row, then holds: zero velocity, the last gripper
    np.testing.assert_array_equal(chunk[0], a[1])
    assert not chunk[1:, :7].any() and (chunk[1:, 7] == a[1, 7]).all()
    with pytest.raises(InputError, match="--policy"):
        parse_policy("http://x")
    assert parse_policy("replay:/d/tray").name == "replay-tray"


# ---------------------------------------------------------------- the command line, a real server


@pytest.fixture(scope="module")
def dataset(pick: ExecutionResult, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The scripted pick written as a one-episode generated dataset (plate, scene seed 3)."""
    root = tmp_path_factory.mktemp("eval") / "pick"
    writer = LeRobotWriter(
        root, DatasetSpec(cartesian=True, source_prefix="datafarm"),
        provenance={"command": "generate", "config": {"task": "plate"}},
    )  # fmt: skip
    writer.add_episode(pick.recording.episode)
    row = {"episode_index": 0, "seed": SEED, "execution": {"q_start": [float(v) for v in pick.q_start]}}
    (root / "meta" / "alignment.jsonl").write_text(json.dumps(row) + "\n")
    return root


@pytest.fixture(scope="module")
def served(dataset: Path) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """`datafarm serve --policy replay:DATASET` in a subprocess, on a free port it prints."""
    exe = Path(sys.executable).parent / "datafarm"
    proc = subprocess.Popen(
        [str(exe), "serve", "--policy", f"replay:{dataset}", "--host", "127.0.0.1", "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("serving "), line
    yield line.split()[-1], proc
    proc.terminate()
    proc.wait(10)


def _evaluate(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["evaluate", *args])
    if result.exception and not isinstance(result.exception, SystemExit):
        return 2, f"{type(result.exception).__name__}: {result.exception}"
    return result.exit_code, result.output


def test_evaluate_through_a_served_replay(
    dataset: Path, served: tuple[str, subprocess.Popen[str]], pick: ExecutionResult, tmp_path: Path
) -> None:
    uri, _ = served
    frames = pick.recording.num_frames + 16  # past the recording: the policy holds
    args = ["--policy", uri, "--scenes", str(dataset), "--out", str(tmp_path), "--max-frames", str(frames)]
    code, output = _evaluate(*args)
    assert code == 0, output
    (folder,) = (tmp_path / "plate").iterdir()
    trial = json.loads((folder / "trials" / "0000.json").read_text())
    _, subgoals = replay_episode(pick.recording.episode, "plate", SEED, q_start=pick.q_start)
    assert trial["status"] == "ok" and trial["seed"] == SEED and trial["episode_index"] == 0
    assert trial["subgoals"] == subgoals and trial["subgoals"]["pink_toy_lifted"] and not trial["success"]
    assert trial["steps"] == frames and trial["progress"] == pytest.approx(1 / 7)
    with av.open(str(folder / trial["video"])) as video:
        assert video.streams.video[0].frames == -(-frames // 2)  # every 2nd frame, 7.5 fps
        assert (video.streams.video[0].height, video.streams.video[0].width) == (180, 320)
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert len(summary) == 1 and summary[0]["trials"] == 1 and summary[0]["successes"] == 0
    assert (
        summary[0]["progress"] == pytest.approx(1 / 7)
        and summary[0]["subgoal_rates"]["pink_toy_lifted"] == 1.0
    )
    assert "| plate |" in (tmp_path / "summary.md").read_text()
    before = (folder / "trials" / "0000.json").stat().st_mtime_ns
    code, output = _evaluate(*args)  # resumed: nothing left to run
    assert code == 0 and "found 1 of 1 trials" in output
    assert (folder / "trials" / "0000.json").stat().st_mtime_ns == before
    code, output = _evaluate(*args[:-1], str(frames + 1))
    assert code == 2 and "other settings: max_frames" in output


def _free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_a_gone_server_fails_the_trial_and_the_run_goes_on(dataset: Path, tmp_path: Path) -> None:
    args = ["--policy", f"ws://127.0.0.1:{_free_port()}", "--scenes", str(dataset), "--out", str(tmp_path)]
    code, output = _evaluate(*args, "--max-frames", "8")
    assert code == 0, output
    (trial_file,) = (tmp_path / "plate").glob("*/trials/0000.json")
    trial = json.loads(trial_file.read_text())
    assert trial["status"] == "failed" and "cannot connect to the policy server" in trial["reason"]
    assert trial["success"] is False and trial["progress"] == 0.0
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["failed"] == 1 and summary["success_ci"][1] == pytest.approx(0.7935, abs=1e-4)


def test_name_labels_a_served_policy_and_resumes_across_addresses(dataset: Path, tmp_path: Path) -> None:
    first, second = f"ws://127.0.0.1:{_free_port()}", f"ws://127.0.0.1:{_free_port()}"
    common = ["--scenes", str(dataset), "--out", str(tmp_path), "--max-frames", "8"]
    code, output = _evaluate("--policy", first, "--name", "ckpt-a", *common)  # no server: a failed trial
    assert code == 0, output
    assert (tmp_path / "plate" / "ckpt-a" / "trials" / "0000.json").is_file()
    code, output = _evaluate("--policy", second, "--name", "ckpt-a", *common)  # the server moved
    assert code == 0 and "found 1 of 1 trials\n" in output, output
    assert [r["policy"] for r in json.loads((tmp_path / "summary.json").read_text())["runs"]] == ["ckpt-a"]
    code, output = _evaluate("--policy", first, *common)  # unnamed: its own folder, by address
    assert code == 0 and (tmp_path / "plate" / f"ws-127.0.0.1_{first.rsplit(':', 1)[1]}").is_dir()
    code, output = _evaluate("--policy", first, *common)
    assert f"found 1 of 1 trials of the policy at {first} (a new checkpoint there needs --name)" in output
    code, output = _evaluate("--policy", first, "--name", "../up", *common)
    assert code == 2 and "--name must be letters, digits" in output and not (tmp_path.parent / "up").exists()


def test_bad_input_is_one_line(dataset: Path, tmp_path: Path) -> None:
    code, output = _evaluate("--policy", "grpc://x", "--out", str(tmp_path), "--task", "plate")
    assert code == 2 and "--policy must be ws://HOST:PORT" in output
    code, output = _evaluate("--policy", f"replay:{dataset}", "--task", "tray", "--out", str(tmp_path))
    assert code == 2 and "holds plate demonstrations" in output
    code, output = _evaluate("--policy", f"replay:{tmp_path}", "--out", str(tmp_path / "o"))
    assert code == 2 and "datafarm.json: not found" in output
    code, output = _evaluate("--policy", "lerobot:/nowhere", "--task", "plate", "--out", str(tmp_path / "l"))
    assert code == 2 and "the `lerobot` package is not installed" in output
    assert not (tmp_path / "l").exists()
