"""The synthetic teleoperation corpus: limits, speeds, gripper events, tremor, submovements,
the speed-curvature law, the null-space pull, determinism, the CLI and the written dataset."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import find_peaks, welch
from typer.testing import CliRunner

from datafarm.cli import app
from datafarm.reference.episode import Episode, validate_episode
from datafarm.reference.operator import OperatorConfig, episode_script, min_jerk, sample_operator
from datafarm.reference.readers import read_episodes
from datafarm.reference.synthetic import SynthConfig, operator_pool, script_for, synthesize
from datafarm.robot import HOME, LIMITS

F = 15.0
SEED = 7
N_EP = 6


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    return list(synthesize(N_EP, seed=SEED))


def joint_speed(ep: Episode) -> np.ndarray:
    """||dq/dt||_2 per frame by central differences at 1/F, (T,)."""
    return np.linalg.norm(np.gradient(ep.joint_position, 1 / F, axis=0), axis=1)


def gripper_event_frames(g: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) frame of every run where the gripper position changes."""
    moving = np.abs(np.diff(g)) > 1e-6
    runs, k = [], 0
    while k < len(moving):
        if moving[k]:
            j = k
            while j < len(moving) and moving[j]:
                j += 1
            runs.append((k, j))
            k = j
        k += 1
    return runs


def test_episodes_are_valid_droid_like_records(episodes: list[Episode]) -> None:
    for i, ep in enumerate(episodes):
        validate_episode(ep)  # finite, 15 Hz, >= 2 s, inside the joint limits
        assert ep.source == f"synthetic:ep{i:06d}" and ep.instruction
        assert 8.0 <= ep.duration <= 40.0
        np.testing.assert_array_equal(ep.timestamp, np.arange(ep.num_frames) / F)
        np.testing.assert_allclose(ep.joint_position[0], HOME, atol=1e-9)
        vel = np.clip((ep.joint_position[1:] - ep.joint_position[:-1]) / 0.2, -1, 1)
        np.testing.assert_allclose(ep.actions[:-1, :7], vel)
        np.testing.assert_allclose(ep.actions[-1, :7], vel[-1])  # the last frame repeats
        assert ep.actions[:, 7].min() >= 0 and ep.actions[:, 7].max() <= 1
        assert ep.gripper_position.min() >= 0 and ep.gripper_position.max() <= 1
        assert ep.cartesian_position is not None and ep.cartesian_position.shape == (ep.num_frames, 6)
    durations = [ep.duration for ep in episodes]
    assert 10.0 <= float(np.median(durations)) <= 25.0  # DROID's median is 15-20 s


def test_joint_limits_respected(episodes: list[Episode]) -> None:
    for ep in episodes:
        q = ep.joint_position
        assert np.all(q >= LIMITS.q_min) and np.all(q <= LIMITS.q_max)
        v = np.abs(np.diff(q, axis=0)) * F  # (T-1, 7) per-joint speeds over one step
        assert np.all(v <= LIMITS.v_max * 0.9 + 1e-9)


def test_speeds_plausible(episodes: list[Episode]) -> None:
    speed = np.concatenate([joint_speed(ep) for ep in episodes])
    moving = speed[speed > 0.05]
    assert 0.15 <= float(np.median(moving)) <= 0.6, np.median(moving)
    assert float(np.percentile(speed, 99)) < 1.8
    assert float(np.median(speed)) > 0.05  # not a corpus of a still arm


def test_slow_near_gripper_events(episodes: list[Episode]) -> None:
    """Joint speed right before and after gripper events is about 0.07 rad/s (paper)."""
    around, closing_frames = [], []
    for ep in episodes:
        spd = joint_speed(ep)
        for first, last in gripper_event_frames(ep.gripper_position):
            around += [spd[max(first - 1, 0)], spd[min(last + 1, ep.num_frames - 1)]]
            closing_frames.append(last - first + 1)
    assert len(around) >= 2 * N_EP
    assert 0.03 <= float(np.mean(around)) <= 0.14, np.mean(around)
    assert max(closing_frames) <= 9  # the gripper closes within ~0.5 s (7.5 frames)


def test_tremor_in_band_and_amplitude() -> None:
    cfg = SynthConfig()
    pool = operator_pool(SEED, cfg)
    fs = 200.0
    for i in range(3):
        s = script_for(SEED, i, pool, cfg)
        t = np.arange(0.0, s.duration, 1 / fs)
        full = s.command(t)[:, :3]
        tremor = full - s.command(t, tremor=False)[:, :3]  # (N, 3)
        f, P = welch(tremor, fs=fs, nperseg=1024, axis=0)
        band = (f >= 8) & (f <= 12)
        assert P[band].sum() / P.sum() > 0.9
        f, P = welch(full, fs=fs, nperseg=1024, axis=0)
        assert P[band].mean() > 20 * P[(f >= 13) & (f <= 25)].mean()
        amplitude = np.sqrt(2) * tremor.std(axis=0)  # that of a sinusoid with the same RMS
        assert np.all((amplitude > 40e-6) & (amplitude < 230e-6)), amplitude
        assert (
            abs(float(amplitude.mean()) - pool[s.operator].tremor_amplitude)
            < 0.2 * pool[s.operator].tremor_amplitude
        )


def test_min_jerk_is_bell_shaped() -> None:
    u = np.linspace(0, 1, 1001)
    s = min_jerk(u)
    assert s[0] == 0 and s[-1] == 1 and min_jerk(np.array([-1.0, 2.0])).tolist() == [0.0, 1.0]
    v = np.gradient(s, u)
    assert abs(u[np.argmax(v)] - 0.5) < 1e-3 and abs(v.max() - 1.875) < 1e-3
    assert np.all(np.diff(v[:500]) > 0) and np.all(np.diff(v[501:]) < 0)


def test_submovements_per_second(episodes: list[Episode]) -> None:
    """Peaks of the recorded TCP speed (15 Hz): overlapping bell-shaped submovements."""
    rates = []
    for ep in episodes:
        assert ep.cartesian_position is not None
        v = np.linalg.norm(np.gradient(ep.cartesian_position[:, :3], 1 / F, axis=0), axis=1)
        peaks, _ = find_peaks(v, prominence=0.01)
        rates.append(len(peaks) / ep.duration)
    assert 0.5 <= float(np.median(rates)) <= 3.0, rates


def test_speed_curvature_law() -> None:
    """Slower on curvier paths: log speed falls with log curvature (the 2/3 power law: -1/3)."""
    cfg = SynthConfig()
    pool = operator_pool(SEED, cfg)
    fs, slopes = 200.0, []
    for i in range(6):
        s = script_for(SEED, i, pool, cfg)
        t = np.arange(0.0, s.duration, 1 / fs)
        x = s.command(t, tremor=False)[:, :3]
        v = np.gradient(x, 1 / fs, axis=0)
        a = np.gradient(v, 1 / fs, axis=0)
        speed = np.linalg.norm(v, axis=1)
        kappa = np.linalg.norm(np.cross(v, a), axis=1) / np.maximum(speed, 1e-9) ** 3
        m = (speed > 0.05) & (kappa > 0.5) & (kappa < 200)
        slopes.append(np.polyfit(np.log(kappa[m]), np.log(speed[m]), 1)[0])
    assert -0.6 <= float(np.median(slopes)) <= -0.08, slopes


def test_null_space_pulls_postures_toward_home(episodes: list[Episode]) -> None:
    """The arm's redundancy is one-dimensional, so the pull changes the posture a little but
    consistently: every episode ends up nearer HOME than with the null-space term off."""
    free = list(synthesize(N_EP, seed=SEED, null_space=False))
    d_null = np.array([np.linalg.norm(e.joint_position - HOME, axis=1).mean() for e in episodes])
    d_free = np.array([np.linalg.norm(e.joint_position - HOME, axis=1).mean() for e in free])
    assert np.all(d_null < d_free), (d_null, d_free)
    assert d_null.mean() < 0.99 * d_free.mean()
    # the same commands are tracked either way: the TCP paths agree
    for a, b in zip(episodes, free, strict=True):
        assert a.cartesian_position is not None and b.cartesian_position is not None
        assert np.abs(a.cartesian_position[:, :3] - b.cartesian_position[:, :3]).max() < 0.01


def test_deterministic_and_batch_independent(episodes: list[Episode]) -> None:
    again = list(synthesize(3, seed=SEED, start=2, batch_size=1))
    for a, b in zip(episodes[2:5], again, strict=True):
        np.testing.assert_array_equal(a.joint_position, b.joint_position)
        np.testing.assert_array_equal(a.gripper_position, b.gripper_position)
        assert a.instruction == b.instruction and a.source == b.source
    other = next(synthesize(1, seed=SEED + 1))
    assert other.num_frames != episodes[0].num_frames or not np.allclose(
        other.joint_position, episodes[0].joint_position
    )


def test_operators_differ_in_speed_and_hesitancy() -> None:
    cfg = OperatorConfig()
    op = sample_operator(np.random.default_rng(1), cfg)
    start = np.r_[0.36, 0.0, 0.356, 0.0, 0.0, 0.0]
    slow = replace(op, speed=0.7, hesitancy=1.0)
    fast = replace(op, speed=1.25, hesitancy=0.0)
    d_slow = [episode_script(np.random.default_rng(k), slow, 0, start, cfg).duration for k in range(8)]
    d_fast = [episode_script(np.random.default_rng(k), fast, 0, start, cfg).duration for k in range(8)]
    assert np.mean(d_slow) > 1.3 * np.mean(d_fast)
    pool = operator_pool(0, SynthConfig())
    speeds = [p.speed for p in pool]
    assert len(set(speeds)) == len(pool) and max(speeds) - min(speeds) > 0.3


def test_cli_synth_writes_a_labelled_deterministic_dataset(tmp_path: Path) -> None:
    runner = CliRunner()
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        res = runner.invoke(app, ["reference", "synth", "--episodes", "2", "--seed", "3", "--out", str(out)])
        assert res.exit_code == 0, res.output
        assert "wrote 2 synthetic episodes" in res.output
        outs.append(out)
    files = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*.parquet"))
    assert [str(f) for f in files] == [
        "data/chunk-000/episode_000000.parquet",
        "data/chunk-000/episode_000001.parquet",
    ]
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes()
    meta = json.loads((outs[0] / "meta/datafarm.json").read_text())
    assert meta["synthetic"] is True and "STAND-IN" in meta["description"] and meta["source"] == "synthetic"
    info = json.loads((outs[0] / "meta/info.json").read_text())
    assert "datafarm_source" not in info and info["codebase_version"] == "v2.1"
    back = list(read_episodes(outs[0]))
    ref = list(synthesize(2, seed=3))
    assert [e.source for e in back] == ["synthetic:ep000000", "synthetic:ep000001"]
    for a, b in zip(ref, back, strict=True):
        np.testing.assert_allclose(b.joint_position, a.joint_position, atol=1e-6)
        np.testing.assert_allclose(b.actions, a.actions, atol=1e-6)
        assert a.instruction == b.instruction
    res = runner.invoke(app, ["reference", "synth", "--episodes", "1", "--out", str(outs[0])])
    assert res.exit_code != 0  # refuses to overwrite without --overwrite
