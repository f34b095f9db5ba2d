"""`fit_reference` / `datafarm fit`: a bundle from a synthetic corpus, its provenance and figures.

The fast tests fit a tiny schedule on a tiny corpus built in tmp_path. The slow test is the
issue's "Done when" check: the built-in corpus (300 episodes) fitted with the demo schedule
through the CLI, and c_traj separating reference motion from planner-like motion.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch
from rich.console import Console
from typer.testing import CliRunner

from datafarm.cli import app
from datafarm.errors import ConfigError, DataError, InputError
from datafarm.reference import ReferenceModel
from datafarm.reference.episode import resample
from datafarm.reference.fit import (
    c_conf_percentiles,
    figures_table,
    fit_reference,
    gripper_event_speed,
    gripper_events,
    load_reference,
    split_by_id,
)
from datafarm.reference.gmm import gather_moving_frames, joint_speed
from datafarm.reference.latent import LatentConfig, c_traj_percentiles
from datafarm.reference.operator import OperatorConfig
from datafarm.reference.readers import read_episodes
from datafarm.reference.synthetic import SynthConfig, build_corpus
from datafarm.reference.train_encoder import CropSpec, EncoderTrainConfig
from datafarm.robot.limits import LIMITS
from datafarm.trajectory.descriptors import DESCRIPTOR_GROUPS

FS = 15.0
N_EPISODES = 60
SEED = 1
# Short episodes (4-8 s) and a schedule of 8 steps: the fast tests check plumbing and numbers
# that do not depend on a well-trained encoder.
TINY_SYNTH = SynthConfig(operator=OperatorConfig(min_duration=4.0, max_duration=8.0))
TINY_CROPS = CropSpec(crops_per_episode=2, max_window=96)
TINY_ENCODER = EncoderTrainConfig(
    epochs=2, steps_per_epoch=4, batch_size=16, lr=3e-3, beta_warmup_epochs=1, crops_per_episode=2,
    max_window=96,
)  # fmt: skip
TINY_LATENT = LatentConfig(segments_per_episode=2, percentile_segments_per_episode=4, crops=TINY_CROPS)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("corpus") / "synth"
    build_corpus(root, N_EPISODES, seed=3, cfg=TINY_SYNTH)
    return root


@pytest.fixture(scope="module")
def fitted(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[ReferenceModel, Path]:
    out = tmp_path_factory.mktemp("bundle") / "model"
    model = fit_reference(
        corpus, out, seed=SEED, held_out_fraction=0.2, progress=False,
        encoder_config=TINY_ENCODER, latent_config=TINY_LATENT,
    )  # fmt: skip
    return model, out


def _split_q(model: ReferenceModel, corpus: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(training, held-out) 15 Hz joint positions, by the bundle's recorded held-out ids."""
    data = load_reference(corpus)
    held = set(model.provenance["heldout_sources"])
    train_q = [q for q, s in zip(data.q, data.sources, strict=True) if s not in held]
    held_q = [q for q, s in zip(data.q, data.sources, strict=True) if s in held]
    return train_q, held_q


def test_loaded_bundle_scores_like_the_fitted_model(fitted: tuple[ReferenceModel, Path]) -> None:
    model, out = fitted
    back = ReferenceModel.load(out)
    rng = np.random.default_rng(0)
    q_conf = torch.tensor(LIMITS.q_min + rng.uniform(0.2, 0.8, (4, 3, 7)) * (LIMITS.q_max - LIMITS.q_min))
    q = torch.tensor(np.cumsum(0.01 * rng.normal(size=(5, 60, 7)), axis=1) + model.gmm.means[0])
    t = torch.linspace(0.0, 4.0, 60, dtype=torch.float64).expand(5, 60).clone()
    with torch.no_grad():
        torch.testing.assert_close(back.c_conf(q_conf), model.c_conf(q_conf), rtol=0, atol=0)
        torch.testing.assert_close(back.c_traj(q, t), model.c_traj(q, t), rtol=0, atol=0)
    assert back.c_conf(q_conf).shape == (4, 3)
    q.requires_grad_(True)
    t.requires_grad_(True)
    c = back.c_traj(q, t)
    assert c.shape == (5,)
    gq, gt = torch.autograd.grad(c.sum(), [q, t])
    assert torch.isfinite(gq).all() and gq.abs().sum() > 0 and torch.isfinite(gt).all()
    assert back.gmm.n_components == 16  # the paper's p_conf
    assert back.v_grip == model.v_grip and back.percentiles == model.percentiles


def test_provenance_counts_equal_what_was_read(fitted: tuple[ReferenceModel, Path], corpus: Path) -> None:
    model, _ = fitted
    p = model.provenance
    stream = read_episodes(corpus)
    episodes = list(stream)
    assert p["episodes"] == len(episodes) == N_EPISODES
    assert p["frames"] == stream.report.frames == sum(ep.num_frames for ep in episodes)
    assert p["frames_15hz"] == sum(resample(ep, FS).num_frames for ep in episodes)
    assert p["train_episodes"] + p["heldout_episodes"] == N_EPISODES
    assert p["heldout_episodes"] == len(p["heldout_sources"]) > 0
    train_q, _ = _split_q(model, corpus)
    assert p["moving_frames"] == len(gather_moving_frames(train_q, FS)) > 0
    assert p["content_hash"] == load_reference(corpus).content_hash
    assert p["content_hash"] != load_reference(corpus, max_episodes=N_EPISODES - 1).content_hash
    assert p["seed"] == SEED and p["skipped"] == {}
    assert model.configs["fit"]["schedule"] == "custom"
    assert model.train_config.epochs == TINY_ENCODER.epochs and model.train_config.seed == SEED
    assert model.gmm_config.seed == SEED and model.latent_config.seed == SEED


def test_heldout_figures_are_recomputable_from_the_bundle(
    fitted: tuple[ReferenceModel, Path], corpus: Path
) -> None:
    model, out = fitted
    back = ReferenceModel.load(out)
    _, held_q = _split_q(model, corpus)
    for name in ("c_conf", "c_traj"):
        p = back.percentiles[name]
        assert p["p50"] <= p["p90"] <= p["p99"]
    assert c_traj_percentiles(back.cost, held_q, back.latent_config) == pytest.approx(
        back.percentiles["c_traj"], rel=1e-6
    )
    assert c_conf_percentiles(back.gmm, held_q) == pytest.approx(back.percentiles["c_conf"], rel=1e-9)
    r2 = back.metrics["heldout_r2"]
    assert set(r2) == {*DESCRIPTOR_GROUPS, "all"}
    assert all(v is None or v <= 1.0 for v in r2.values())
    console = Console(record=True, width=120)
    console.print(figures_table(back.metrics))
    text = console.export_text()
    assert all(f"descriptor R^2, {group}" in text for group in r2)
    assert f"{back.percentiles['c_traj']['p99']:.2f}" in text


def test_v_grip_is_the_joint_speed_next_to_gripper_events(
    fitted: tuple[ReferenceModel, Path], corpus: Path
) -> None:
    model, _ = fitted
    train_q, _ = _split_q(model, corpus)
    data = load_reference(corpus)
    held = set(model.provenance["heldout_sources"])
    train_g = [g for g, s in zip(data.gripper, data.sources, strict=True) if s not in held]
    v_grip, n_frames, n_events = gripper_event_speed(train_q, train_g)
    assert model.v_grip == pytest.approx(v_grip) and n_events > 0 and n_frames == 2 * n_events
    # The simulated operators slow down around gripper events, as DROID's do.
    moving_speed = np.concatenate([joint_speed(q) for q in train_q])
    assert model.v_grip < np.median(moving_speed[moving_speed > 0.02])


def test_gripper_events_bracket_each_run_of_gripper_motion() -> None:
    g = np.zeros(40)
    g[10:16] = np.linspace(0.1, 0.6, 6)  # closes between frames 9 and 15
    g[16:30] = 0.6
    g[30:33] = [0.4, 0.2, 0.0]  # opens between frames 29 and 32
    g[20] += 0.004  # sensor noise below the step threshold
    np.testing.assert_array_equal(gripper_events(g), [[9, 15], [29, 32]])
    # A joint trajectory whose speed is known at those frames: speed 0.1 * k rad/s at frame k.
    t = np.arange(40) / FS
    q = np.zeros((40, 7))
    q[:, 0] = 0.05 * t**2 * FS  # dq/dt = 0.1 * FS * t = 0.1 * k
    v, n_frames, n_events = gripper_event_speed([q], [g])
    expected = np.mean(joint_speed(q)[[9, 15, 29, 32]])
    assert (n_frames, n_events) == (4, 2) and v == pytest.approx(expected)
    assert expected == pytest.approx(0.1 * (9 + 15 + 29 + 32) / 4)
    assert np.isnan(gripper_event_speed([q], [np.zeros(40)])[0])


def test_split_by_id_is_seeded_stable_and_non_empty() -> None:
    ids = [f"droid:ep{i:06d}" for i in range(2000)]
    train, held = split_by_id(ids, 0.1, seed=0)
    assert len(train) + len(held) == 2000 and set(train).isdisjoint(held)
    assert 140 <= len(held) <= 260  # binomial(2000, 0.1): mean 200, sd 13.4
    _, again_held = split_by_id(ids, 0.1, seed=0)
    np.testing.assert_array_equal(held, again_held)
    assert not np.array_equal(held, split_by_id(ids, 0.1, seed=1)[1])
    # Reading fewer episodes keeps every episode on its side of the split.
    _, held_500 = split_by_id(ids[:500], 0.1, seed=0)
    np.testing.assert_array_equal(held_500, held[held < 500])
    small_train, small_held = split_by_id(ids[:3], 0.1, seed=0)
    assert len(small_held) >= 1 and len(small_train) >= 1
    with pytest.raises(ConfigError, match="held_out_fraction"):
        split_by_id(ids, 1.0, seed=0)


def test_fit_refuses_bad_requests_before_fitting(corpus: Path, tmp_path: Path) -> None:
    existing = tmp_path / "model"
    existing.mkdir()
    with pytest.raises(InputError, match="already exists"):
        fit_reference(corpus, existing, progress=False)
    with pytest.raises(ConfigError, match="schedule"):
        fit_reference(corpus, tmp_path / "m2", schedule="fast", progress=False)  # type: ignore[arg-type]
    with pytest.raises(DataError, match="2 usable episodes"):
        fit_reference(corpus, tmp_path / "m3", max_episodes=2, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]
    runner = CliRunner()
    result = runner.invoke(
        app, ["fit", "--reference", str(corpus), "--out", str(tmp_path / "m4"), "--schedule", "x"]
    )
    assert isinstance(result.exception, InputError) and "--schedule" in str(result.exception)
    result = runner.invoke(app, ["fit", "--reference", str(corpus), "--out", str(existing)])
    assert isinstance(result.exception, InputError)


# ---------------------------------------------------------------- the "Done when" check


def _time_optimal(waypoints: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Rest-to-rest straight joint-space moves through waypoints (K, 7), each timed with the
    trapezoidal path-speed profile that puts the limiting joint at its velocity and
    acceleration limits (what a time-optimal planner does): (q (N, 7), t (N,)) sampled at fs."""
    qs, ts, t0 = [], [], 0.0
    for qa, qb in itertools.pairwise(waypoints):
        d = qb - qa
        ad = np.maximum(np.abs(d), 1e-12)
        s_vel, s_acc = np.min(LIMITS.v_max / ad), np.min(LIMITS.a_max / ad)  # path-parameter limits
        t_acc = min(s_vel / s_acc, np.sqrt(1.0 / s_acc))  # triangle profile if the cruise is never reached
        s_vel = s_acc * t_acc
        T = 1.0 / s_vel + t_acc
        t = np.r_[np.arange(0.0, T, 1.0 / fs), T]
        s = np.where(
            t < t_acc,
            0.5 * s_acc * t**2,
            np.where(
                t < T - t_acc, 0.5 * s_acc * t_acc**2 + s_vel * (t - t_acc), 1 - 0.5 * s_acc * (T - t) ** 2
            ),
        )
        qs.append(qa + s[:-1, None] * d)
        ts.append(t0 + t[:-1])
        t0 += T
    return np.concatenate([*qs, waypoints[-1:]]), np.r_[np.concatenate(ts), t0]


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="known gap (issue 3): the demo-schedule encoder puts constant-velocity lines inside the "
    "reference cloud and time-optimal moves only 1.3-1.8x over p99; strict, so a fix shows up as XPASS",
)
def test_c_traj_separates_reference_motion_from_planner_motion(demo_bundle: tuple[Path, Path]) -> None:
    """`datafarm reference synth` then `datafarm fit` (demo schedule); on held-out reference
    segments of 75 frames (a planner segment at 15 Hz), c_traj is mostly under the model's
    99th percentile, while a constant-velocity straight line (at the segment's own mean joint
    speed, along its chord) and a time-optimal limit-scaled trajectory through its waypoints
    score far above it: every one over p99, and their median over twice p99."""
    corpus, out = demo_bundle  # built with `datafarm reference synth` + `datafarm fit` (conftest)
    model = ReferenceModel.load(out)
    p99 = model.percentiles["c_traj"]["p99"]
    _, held_q = _split_q(model, corpus)
    segments = [ep[s : s + 75] for ep in held_q for s in (0, (len(ep) - 75) // 2, len(ep) - 75)]
    lines = []
    for seg in segments:
        speed = np.linalg.norm(np.diff(seg, axis=0), axis=1).mean() * FS
        chord = (seg[-1] - seg[0]) / np.linalg.norm(seg[-1] - seg[0])
        lines.append(seg[0] + speed * (np.arange(75)[:, None] / FS) * chord)
    with torch.no_grad():
        c_ref = model.c_traj_resampled(torch.tensor(np.stack(segments))).numpy()
        c_line = model.c_traj_resampled(torch.tensor(np.stack(lines))).numpy()
        c_fast = []
        for seg in segments:  # timed at 100 Hz: c_traj resamples to 15 Hz itself
            q, t = _time_optimal(seg[[0, 25, 50, 74]], fs=100.0)
            c_fast.append(float(model.c_traj(torch.tensor(q)[None], torch.tensor(t)[None])[0]))
    c_opt = np.array(c_fast)
    figures = (
        f"p99 {p99:.1f}; reference under p99 {np.mean(c_ref < p99):.2f}; line min / median "
        f"{c_line.min():.1f} / {np.median(c_line):.1f}; time-optimal min / median {c_opt.min():.1f} / "
        f"{np.median(c_opt):.1f}"
    )
    assert np.mean(c_ref < p99) >= 0.9, figures
    assert c_opt.min() > p99 and np.median(c_opt) > 2 * p99, figures
    assert c_line.min() > p99 and np.median(c_line) > 2 * p99, figures
