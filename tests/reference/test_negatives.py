"""Planner negatives: the plan -> episode conversion, `datafarm negatives`, `fit --negatives`.

The fit tests use planner-like negatives written directly (constant-velocity joint lines), so
that they do not need the planner; the slow test runs the real raw planner on 2 seeds.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from datafarm import cli
from datafarm.cli import app
from datafarm.export.lerobot import DatasetSpec, LeRobotWriter
from datafarm.reference import ReferenceModel
from datafarm.reference.episode import Episode
from datafarm.reference.fit import auc, fit_reference, load_reference
from datafarm.reference.latent import LatentConfig
from datafarm.reference.negatives import plan_episode, plan_timeline
from datafarm.reference.operator import OperatorConfig
from datafarm.reference.readers import read_episodes
from datafarm.reference.synthetic import SynthConfig, build_corpus, droid_actions
from datafarm.reference.train_encoder import CropSpec, EncoderTrainConfig, sample_segments
from datafarm.robot.limits import LIMITS
from datafarm.trajectory.plan import ArmSegment, GripperStep

SEED = 1
Q0 = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.8])
TINY_SYNTH = SynthConfig(operator=OperatorConfig(min_duration=4.0, max_duration=8.0))
# 4 x 10 steps: measured (seeds 0-3 of this fit, 30 held-out lines) without negatives 0-54 %
# of lines above the reference's c_traj p99 and AUC 0.83-0.91; with them 93-100 % and AUC >= 0.996.
SMALL_ENCODER = EncoderTrainConfig(
    epochs=4, steps_per_epoch=10, batch_size=32, lr=3e-3, beta_warmup_epochs=1, crops_per_episode=2,
    max_window=96, crops_per_negative=4,
)  # fmt: skip
TINY_LATENT = LatentConfig(
    segments_per_episode=2,
    percentile_segments_per_episode=4,
    crops=CropSpec(crops_per_episode=2, max_window=96),
)


def joint_lines(n: int, seed: int) -> list[np.ndarray]:
    """n constant-velocity joint lines (60-120 frames at 15 Hz, 0.2-0.5 rad/s) inside the limits."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < n:
        T = int(rng.integers(60, 121))
        d = rng.normal(size=7)
        v = d / np.linalg.norm(d) * rng.uniform(0.2, 0.5)
        q = Q0 + rng.normal(scale=0.2, size=7) + np.outer(np.arange(T) / 15.0, v)  # (T, 7)
        if np.all(q > LIMITS.q_min + 0.05) and np.all(q < LIMITS.q_max - 0.05):
            out.append(q)
    return out


def write_lines(root: Path, qs: list[np.ndarray]) -> Path:
    writer = LeRobotWriter(root, DatasetSpec(source_prefix="lines"))
    for i, q in enumerate(qs):
        g = np.zeros(len(q))
        t = np.arange(len(q)) / 15.0
        writer.add_episodes([Episode(q, g, t, "line", f"lines:{i}", actions=droid_actions(q, g))])
    return root


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("corpus") / "synth"
    build_corpus(root, 60, seed=3, cfg=TINY_SYNTH)
    return root


@pytest.fixture(scope="module")
def negatives(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_lines(tmp_path_factory.mktemp("neg") / "lines", joint_lines(12, 5))


def _fit(corpus: Path, out: Path, negatives: Path | None) -> ReferenceModel:
    return fit_reference(
        corpus, out, seed=SEED, held_out_fraction=0.2, progress=False,
        encoder_config=SMALL_ENCODER, latent_config=TINY_LATENT, negatives=negatives,
    )  # fmt: skip


def _segment_costs(model: ReferenceModel, episodes: list[np.ndarray], seed: int) -> np.ndarray:
    """c_traj of 4 planner-length segments (50-95 frames) per episode."""
    rng = np.random.default_rng(seed)
    windows = sample_segments(np.array([len(e) for e in episodes]), 4, 50, 95, rng)
    out = []
    with torch.no_grad():
        for e, s, n in windows:
            q = torch.from_numpy(episodes[e][s : s + n][None])  # (1, n, 7)
            out.append(float(model.c_traj_resampled(q)[0]))
    return np.array(out)


def test_plan_timeline_holds_the_arm_through_gripper_steps() -> None:
    t = np.linspace(0.0, 1.0, 11)
    q_a = Q0 + np.outer(t, np.full(7, 0.1))  # (11, 7)
    q_b = q_a[-1] + np.outer(t, np.full(7, -0.2))
    steps = [ArmSegment(t, q_a), GripperStep(1.0, settle=0.6), ArmSegment(2 * t, q_b)]
    tt, q, g = plan_timeline(steps)
    assert len(tt) == 11 + 1 + 10 and np.all(np.diff(tt) > 0)
    assert tt[11] == pytest.approx(1.6) and tt[-1] == pytest.approx(3.6)
    np.testing.assert_array_equal(q[11], q_a[-1])  # held still while the gripper closes
    np.testing.assert_array_equal(g, np.r_[np.zeros(11), np.ones(11)])
    ep = plan_episode(steps, "negatives:test")
    assert ep.num_frames == int(np.floor(3.6 * 15 + 1e-6)) + 1
    np.testing.assert_allclose(np.diff(ep.timestamp), 1 / 15.0)
    frame = round(1.3 * 15)  # halfway through the gripper step: the arm still, the gripper moving
    np.testing.assert_allclose(ep.joint_position[frame], q_a[-1], atol=1e-12)
    assert 0.0 < ep.gripper_position[frame] < 1.0
    assert ep.actions is not None and ep.actions.shape == (ep.num_frames, 8)


def test_fit_with_negatives_separates_held_out_lines(corpus: Path, negatives: Path, tmp_path: Path) -> None:
    plain = _fit(corpus, tmp_path / "plain", None)
    fisher = _fit(corpus, tmp_path / "fisher", negatives)
    assert plain.objective == "self-supervised" and plain.provenance["negatives"] is None
    assert fisher.objective == "fisher"
    rec = fisher.provenance["negatives"]
    data = load_reference(negatives)
    assert rec["path"] == str(negatives.resolve()) and rec["content_hash"] == data.content_hash
    assert rec["episodes"] == 12 and rec["train_episodes"] + len(rec["validation_sources"]) == 12
    # the saved bundle says the same
    loaded = ReferenceModel.load(tmp_path / "fisher")
    assert loaded.objective == "fisher" and loaded.provenance["negatives"] == rec
    assert ReferenceModel.load(tmp_path / "plain").objective == "self-supervised"
    hist = fisher.metrics["encoder_history"]
    assert all(h["heldout_silhouette"] is not None and h["heldout_probe"] is not None for h in hist)
    best = max(range(len(hist)), key=lambda i: hist[i]["heldout_silhouette"])
    assert fisher.metrics["encoder_best_epoch"] == best
    # the Gaussian is fitted on reference windows only: as many as without negatives
    assert fisher.latent.n_samples == plain.latent.n_samples
    # held-out reference segments against lines never seen in training
    ref = load_reference(corpus)
    held = set(plain.provenance["heldout_sources"])
    held_q = [q for q, s in zip(ref.q, ref.sources, strict=True) if s in held]
    lines = joint_lines(30, 99)
    figures = {}
    for name, model in (("plain", plain), ("fisher", fisher)):
        c_ref, c_neg = _segment_costs(model, held_q, 0), _segment_costs(model, lines, 0)
        p99 = model.metrics["percentiles"]["c_traj"]["p99"]
        figures[name] = (float((c_neg > p99).mean()), auc(c_neg, c_ref))
    assert figures["fisher"][0] >= figures["plain"][0] + 0.3, figures
    assert figures["fisher"][1] >= 0.98 and figures["fisher"][1] >= figures["plain"][1] + 0.05, figures


def _run_cli(
    argv: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> tuple[int, str]:
    """The console entry point (errors -> one line on stderr, exit 2) -> (exit code, stderr)."""
    monkeypatch.setattr(sys, "argv", ["datafarm", *argv])
    with pytest.raises(SystemExit) as exc:
        cli.run()
    code = exc.value.code
    return (code if isinstance(code, int) else 1), capsys.readouterr().err


def test_cli_fit_refuses_missing_negatives(
    corpus: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    argv = [
        "fit",
        "--reference",
        str(corpus),
        "--out",
        str(tmp_path / "m"),
        "--negatives",
        str(tmp_path / "no"),
    ]
    code, err = _run_cli(argv, capsys, monkeypatch)
    assert code == 2 and str(tmp_path / "no") in err
    assert not (tmp_path / "m").exists()


def test_cli_negatives_refuses_unknown_task(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    code, err = _run_cli(
        ["negatives", "--tasks", "plate,cook", "--out", str(tmp_path / "n")], capsys, monkeypatch
    )
    assert code == 2 and "cook" in err
    assert not (tmp_path / "n").exists()


@pytest.mark.slow
def test_cli_negatives_writes_planned_trajectories(tmp_path: Path) -> None:
    out = tmp_path / "neg"
    result = CliRunner().invoke(
        app, ["negatives", "--tasks", "plate", "--n", "2", "--seed", "7", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    prov = json.loads((out / "meta" / "datafarm.json").read_text())
    assert prov["negatives"] is True and prov["mode"] == "raw" and prov["tasks"] == ["plate"]
    assert prov["complete"] is True
    assert len(prov["seeds"]["plate"]) == 2 and min(prov["seeds"]["plate"]) >= 7
    episodes = list(read_episodes(out))
    assert len(episodes) == 2
    for ep in episodes:
        np.testing.assert_allclose(np.diff(ep.timestamp), 1 / 15.0, atol=1e-4)
        assert np.all(ep.joint_position >= LIMITS.q_min - 1e-3) and np.all(
            ep.joint_position <= LIMITS.q_max + 1e-3
        )
        # a pick and place closes the gripper once and opens it again
        assert ep.gripper_position.max() > 0.9 and ep.gripper_position[-1] < 0.1
        speed = np.linalg.norm(np.diff(ep.joint_position, axis=0), axis=1) * 15.0
        assert speed.max() > 0.05  # the arm moves


@pytest.mark.slow
def test_fit_with_planner_negatives_separates_unseen_plans(tmp_path: Path) -> None:
    """Issue 21 on a smaller run: the demo schedule on 150 built-in episodes, negatives from 5
    raw plans each of plate and tray; held-out raw plans of all three tasks (other seeds, sort
    never among the negatives), the same plans with a held-out reference episode's
    high-frequency residual added, and constant-velocity lines. Measured here (1 thread, these
    segments): 97.2 %, 88.9 % and 93.1 % above the reference's c_traj p99, AUC 0.999 / 0.985 /
    0.998; the same fit without negatives 13.9 %, 19.4 %, 0.6 % (AUC 0.84 / 0.82 / 0.63);
    held-out reference segments 100 % under p99 (98.1 % without)."""
    from datafarm.reference.discriminant import add_reference_residual
    from datafarm.reference.negatives import build_negatives

    build_corpus(tmp_path / "ref", 150, seed=0)
    build_negatives(tmp_path / "neg", ["plate", "tray"], 5, 100_000)
    build_negatives(tmp_path / "eval", ["plate", "tray", "sort"], 3, 200_000)
    ref, plans = load_reference(tmp_path / "ref"), load_reference(tmp_path / "eval").q
    with torch.random.fork_rng(devices=[]):
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            model = fit_reference(
                tmp_path / "ref", tmp_path / "model", schedule="demo", seed=0, progress=False,
                negatives=tmp_path / "neg",
            )  # fmt: skip
        finally:
            torch.set_num_threads(threads)
    held = set(model.provenance["heldout_sources"])
    held_q = [q for q, s in zip(ref.q, ref.sources, strict=True) if s in held]
    rng = np.random.default_rng(0)
    sources = {
        "plans": plans,
        "jittered plans": [add_reference_residual(q, held_q, 5, rng) for q in plans],
        "lines": joint_lines(40, 99),
    }
    p99 = model.metrics["percentiles"]["c_traj"]["p99"]
    c_ref = _segment_costs(model, held_q, 1)
    assert (c_ref <= p99).mean() >= 0.97
    floors = {"plans": 0.94, "jittered plans": 0.8, "lines": 0.85}
    for name, eps in sources.items():
        c = _segment_costs(model, eps, 1)
        assert (c > p99).mean() >= floors[name], (name, (c > p99).mean())
        assert auc(c, c_ref) >= 0.97, (name, auc(c, c_ref))
