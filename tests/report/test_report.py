"""The alignment report: its metric functions on hand-made arrays, and a tiny report end to end.

End to end: a synthetic reference corpus (short episodes) and a ReferenceModel fitted on it with a
tiny schedule, both built in tmp_path; two "generated" datasets written with `LeRobotWriter`:
``teleop`` (other episodes of the synthetic corpus, LeRobot v3.0, a generate log with subgoals and
an alignment log) and ``lines`` (constant-speed joint-space lines with gripper events mid-motion,
v2.1, an older generate log without subgoals). The report must tell them apart where the
measurement can: configurations, endpoints, boundary speeds and c_traj. (The tiny encoder's
embedding does not separate constant-velocity lines from teleoperation, the known gap of issue 3,
so the embedding inside share is only range-checked.)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from scipy.stats import chi2, norm

from datafarm.errors import DataError, InputError
from datafarm.export.lerobot import DatasetSpec, LeRobotWriter
from datafarm.reference import ReferenceModel
from datafarm.reference.episode import Episode
from datafarm.reference.fit import fit_reference
from datafarm.reference.gmm import GMMConfig
from datafarm.reference.latent import LatentConfig
from datafarm.reference.operator import OperatorConfig
from datafarm.reference.synthetic import SynthConfig, build_corpus, droid_actions, synthesize
from datafarm.reference.train_encoder import CropSpec, EncoderTrainConfig
from datafarm.report import REFERENCE, ReportConfig, build_report, parse_data_args
from datafarm.report import build as report_build
from datafarm.report import metrics as m
from datafarm.robot.limits import HOME, LIMITS
from datafarm.tasks.rubric import SUBGOALS

FS = 15.0
LINE_SPEED = 0.6  # rad/s, the lines' constant joint speed
TINY_SYNTH = SynthConfig(operator=OperatorConfig(min_duration=4.0, max_duration=8.0))
TINY_ENCODER = EncoderTrainConfig(
    epochs=2, steps_per_epoch=4, batch_size=16, lr=3e-3, beta_warmup_epochs=1, crops_per_episode=2,
    max_window=96,
)  # fmt: skip
TINY_LATENT = LatentConfig(
    segments_per_episode=2,
    percentile_segments_per_episode=4,
    crops=CropSpec(crops_per_episode=2, max_window=96),
)
# Smaller KDEs and Monte Carlo than the defaults: the tiny report stays at a few seconds.
SMALL = ReportConfig(kde_points=600, level_samples=4000)
MAX_FRAMES = 3000
STAGE_SECONDS = {"plan": 2.0, "execute": 1.0, "render": 0.5, "write": 0.1}


# ---------------------------------------------------------------- unit tests: densities and contours


def test_hdr_level_of_a_gaussian_kde_holds_the_requested_mass() -> None:
    """For a KDE of N(0, I) samples, points drawn from the KDE itself fall inside the 95 % contour
    95 % of the time; the contour is about a circle of the smoothed Gaussian's 95 % radius."""
    rng = np.random.default_rng(0)
    kde = m.fit_kde(rng.normal(size=(2000, 2)))
    level = m.hdr_level(kde, 0.95, 20_000, seed=1)
    fresh = kde.resample(20_000, seed=np.random.default_rng(2)).T
    assert m.inside_share(kde, level, fresh) == pytest.approx(0.95, abs=0.006)
    # Scott's factor n^(-1/6) widens N(0, I) to N(0, (1 + h^2) I): its 95 % radius.
    h2 = 2000 ** (-1 / 3)
    radius = np.sqrt(chi2.ppf(0.95, 2) * (1 + h2))
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    assert m.inside_share(kde, level, 0.9 * radius * ring) == 1.0
    assert m.inside_share(kde, level, 1.1 * radius * ring) == 0.0
    # Samples of the unsmoothed N(0, I) lie inside slightly more often than 95 %.
    share_data = m.inside_share(kde, level, np.random.default_rng(3).normal(size=(20_000, 2)))
    assert share_data == pytest.approx(chi2.cdf(radius**2, 2), abs=0.01)


def test_contour_of_two_blobs_leaves_out_the_gap_between_them() -> None:
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal([-4, 0], 0.5, (500, 2)), rng.normal([4, 0], 0.5, (500, 2))])
    kde = m.fit_kde(pts)
    level = m.hdr_level(kde, 0.95, 10_000, seed=0)
    assert m.inside_share(kde, level, np.array([[-4.0, 0.0], [4.0, 0.0]])) == 1.0
    assert m.inside_share(kde, level, np.array([[0.0, 0.0]])) == 0.0
    assert np.isnan(m.inside_share(kde, level, np.zeros((0, 2))))


def test_a_density_needs_points_that_span_an_area() -> None:
    line = np.stack([np.arange(10.0), 2 * np.arange(10.0)], axis=1)
    with pytest.raises(InputError, match="line or a point"):
        m.fit_kde(line)
    with pytest.raises(InputError, match="at least 3 points"):
        m.fit_kde(np.zeros((2, 2)))
    with pytest.raises(InputError, match="mass"):
        m.hdr_level(m.fit_kde(np.random.default_rng(0).normal(size=(50, 2))), 1.0, 100, 0)


def test_cross_checked_share_is_the_contour_mass_for_alike_episodes() -> None:
    """40 'episodes' of 50 iid N(0, I) points: the two-fold episode-wise cross-check gives about
    the contour's mass (a little above: the KDE is wider than the data); an episode's points never
    sit on both sides of the split."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2000, 2))
    groups = np.repeat(np.arange(40), 50)
    a, b = m.episode_halves(groups, np.random.default_rng(1))
    assert len(a) + len(b) == 2000 and not set(groups[a]) & set(groups[b])
    assert len(set(groups[a])) == 20
    share = m.cross_checked_share(pts, groups, 0.95, 1000, 10_000, seed=1)
    assert 0.94 <= share <= 0.97
    assert 0.75 <= m.cross_checked_share(pts, groups, 0.8, 1000, 10_000, seed=1) <= 0.86


def test_pca_finds_the_axes_of_an_elongated_cloud() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, 3)) * [5.0, 2.0, 0.1]
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    pca = m.fit_pca(x @ R.T + [1.0, 2.0, 3.0])
    assert abs(pca.components[0] @ R[:, 0]) == pytest.approx(1.0, abs=1e-3)
    assert abs(pca.components[1] @ R[:, 1]) == pytest.approx(1.0, abs=1e-3)
    assert pca.explained == pytest.approx([25 / 29.01, 4 / 29.01], abs=0.01)
    assert np.allclose(pca.project([[1.0, 2.0, 3.0]]), 0.0, atol=0.05)


# ---------------------------------------------------------------- unit tests: events and speeds


def _hand_episode() -> tuple[np.ndarray, np.ndarray]:
    """60 frames at 15 Hz: at rest to frame 20, then joint 1 moves at 0.3 rad/s to frame 59.
    The gripper closes over frames 10-14 (arm at rest) and opens over frames 40-42 (arm moving)."""
    t = np.arange(60) / FS
    q = np.tile(HOME, (60, 1))
    q[:, 0] += 0.3 * np.clip(t - 20 / FS, 0.0, None)
    g = np.zeros(60)
    g[10:15] = np.linspace(0.2, 1.0, 5)
    g[15:40] = 1.0
    g[40:43] = [0.6, 0.3, 0.0]
    return q, g


def test_events_endpoints_boundary_speeds_and_strokes_of_a_hand_made_episode() -> None:
    q, g = _hand_episode()
    events = m.event_frames(g)
    assert events.tolist() == [[9, 14], [39, 42]]
    assert np.array_equal(m.endpoint_configs(q, events), q[[9, 39]])
    speeds = m.boundary_speeds(q, events, FS)
    assert speeds == pytest.approx([0.0, 0.0, 0.3, 0.3], abs=1e-9)
    assert m.strokes(len(q), events, min_frames=3).tolist() == [[0, 9], [14, 39], [42, 59]]
    assert m.strokes(len(q), events, min_frames=19).tolist() == [[14, 39]]
    assert m.boundary_speeds(q, m.event_frames(np.zeros(60)), FS).shape == (0,)
    assert m.strokes(60, np.zeros((0, 2)), 3).tolist() == [[0, 59]]


def test_stroke_durations_of_a_hand_made_episode() -> None:
    q, g = _hand_episode()
    durations = m.stroke_durations(len(q), m.event_frames(g), FS, min_frames=3)
    assert durations == pytest.approx([9 / FS, 25 / FS, 17 / FS])


def test_roc_auc_is_the_probability_that_a_source_sample_scores_higher() -> None:
    rng = np.random.default_rng(0)
    ref = rng.normal(size=4000)
    assert m.roc_auc(ref, ref + 100.0) == 1.0 and m.roc_auc(ref, ref - 100.0) == 0.0
    assert m.roc_auc(np.ones(5), np.ones(7)) == 0.5  # all ties count half
    assert m.roc_auc(np.array([0.0, 1.0]), np.array([1.0])) == 0.75  # one win, one tie
    # Two unit Gaussians d apart: AUC = Phi(d / sqrt(2)).
    d = 1.0
    auc = m.roc_auc(ref, rng.normal(size=4000) + d)
    assert auc == pytest.approx(norm.cdf(d / np.sqrt(2)), abs=0.015)
    assert np.isnan(m.roc_auc(np.zeros(0), ref))


def test_within_reference_range_reads_the_reference_percentiles() -> None:
    ref = np.arange(101.0)  # 5th and 95th percentiles 5 and 95
    inside = m.within_reference_range(ref, np.array([40.0, 50.0, 60.0]))
    assert inside == {"median": 50.0, "ref_lo": 5.0, "ref_hi": 95.0, "inside": True}
    above = m.within_reference_range(ref, np.array([96.0, 200.0]))
    assert above["inside"] is False and above["median"] > above["ref_hi"]
    with pytest.raises(InputError, match="reference"):
        m.within_reference_range(np.zeros(0), ref)


def test_a_gripper_that_stops_below_half_still_makes_events() -> None:
    """A grasp of a wide object: the gripper closes only to 0.4 (never crossing 0.5)."""
    g = np.r_[
        np.zeros(10), np.linspace(0.0, 0.4, 8), np.full(20, 0.4), np.linspace(0.4, 0.0, 8), np.zeros(10)
    ]
    assert len(m.event_frames(g)) == 2


def test_speed_profile_of_a_stroke_is_on_normalised_time() -> None:
    q, _ = _hand_episode()
    prof = m.speed_profile(q, (25, 55), FS, n_points=11)
    assert prof.shape == (11,) and prof == pytest.approx(np.full(11, 0.3), abs=1e-9)
    ramp = m.speed_profile(q, (0, 59), FS, n_points=60)
    assert ramp[0] == 0.0 and ramp[-1] == pytest.approx(0.3)


def test_histogram_bins_are_shared_and_counts_keep_every_sample() -> None:
    a, b = np.r_[-5.0, np.linspace(-1, 1, 98), 300.0], np.linspace(0.5, 2.0, 50)
    for scale in ("linear", "symlog"):
        edges = m.shared_bins([a, b], 20, scale)  # type: ignore[arg-type]
        assert len(edges) == 21 and np.all(np.diff(edges) > 0)
        assert sum(m.histogram(a, edges)) == 100 and sum(m.histogram(b, edges)) == 50
    log_edges = m.shared_bins([np.geomspace(1, 1000, 100)], 30, "log")
    assert np.allclose(np.diff(np.log(log_edges)), np.diff(np.log(log_edges))[0])


# ---------------------------------------------------------------- unit tests: generation outcomes, arguments


def _plate_log() -> list[dict[str, Any]]:
    """12 attempts: 10 successes (all subgoals), a rubric failure (5 of 7), a failure without subgoals."""
    names = SUBGOALS["plate"]
    rows: list[dict[str, Any]] = []
    for seed in range(12):
        row: dict[str, Any] = {"seed": seed, "outcome": "success", "detail": "", "seconds": STAGE_SECONDS,
                               "frames": 90, "subgoals": dict.fromkeys(names, True)}  # fmt: skip
        if seed == 3:
            row |= {"outcome": "rubric failure", "subgoals": {n: i < 5 for i, n in enumerate(names)}}
        if seed == 7:
            row = {
                "seed": seed,
                "outcome": "no IK",
                "detail": "grasp 2",
                "seconds": STAGE_SECONDS,
                "frames": 0,
            }
        rows.append(row)
    return rows


def test_task_outcomes_count_successes_progress_and_time_per_demo() -> None:
    out = m.task_outcomes(_plate_log())
    assert out["attempts"] == 12 and out["successes"] == 10
    assert out["success_rate"] == pytest.approx(10 / 12)
    assert out["progress"] == pytest.approx((10 + 5 / 7) / 11)  # the 'no IK' attempt logged no subgoals
    assert out["progress_attempts"] == 11
    assert out["seconds_per_demo"] == pytest.approx(12 * 3.6 / 10)
    assert out["seconds_per_demo_by_stage"]["plan"] == pytest.approx(2.4)
    assert out["failures"] == {"rubric failure": 1, "no IK": 1}
    assert out["subgoal_rates"]["items_spaced"] == pytest.approx(10 / 11)
    assert out["subgoal_rates"]["blue_toy_on_plate"] == 1.0
    none = m.task_outcomes([{"outcome": "no skeleton", "seconds": {"plan": 1.0}}])
    assert none["successes"] == 0 and np.isnan(none["seconds_per_demo"]) and np.isnan(none["progress"])


def test_parse_data_args() -> None:
    assert parse_data_args(["raw=runs/raw", "datafarm = runs/df"]) == {
        "raw": Path("runs/raw"),
        "datafarm": Path("runs/df"),
    }
    for bad, match in [
        (["raw"], "'raw': expected NAME=DIR"),
        (["=runs/raw"], "expected NAME=DIR"),
        (["raw="], "expected NAME=DIR"),
        (["a b=x"], "letters, digits"),
        ([f"{REFERENCE}=x"], "is the reference's"),
        (["raw=a", "raw=b"], "'raw=b': the name 'raw' is given twice"),
        ([], "at least one"),
    ]:
        with pytest.raises(InputError, match=match) as info:
            parse_data_args(bad)
        assert "\n" not in str(info.value)


def test_generate_log_errors_name_the_file_and_attempt(tmp_path: Path) -> None:
    path = tmp_path / "generate_log.jsonl"
    path.write_text('{"outcome": "success", "seconds": {"plan": 1.0}}\n{"outcome": "success"}\n')
    with pytest.raises(DataError, match=r"generate_log.jsonl: attempt 2: field 'seconds'"):
        report_build.read_generate_log(path)
    path.write_text('{"outcome": "success", "seconds": {}}\nnot json\n')
    with pytest.raises(DataError, match=r"generate_log.jsonl: line 2: not JSON"):
        report_build.read_generate_log(path)


# ---------------------------------------------------------------- end to end


def line_episode(k: int, rng: np.random.Generator) -> Episode:
    """90 frames of a constant-speed joint-space line from a posture off HOME, with a grasp (frames 30-33)
    and a release (60-63) while the arm keeps moving (clipped inside the joint limits)."""
    t = np.arange(90) / FS
    direction = rng.normal(size=7)
    direction /= np.linalg.norm(direction)
    start = HOME + rng.uniform(-1.0, 1.0, 7) * [2.0, 0.8, 2.0, 1.0, 2.0, 1.0, 2.0]  # a planner's IK pick
    q = start + LINE_SPEED * t[:, None] * direction
    q = np.clip(q, LIMITS.q_min + 0.05, LIMITS.q_max - 0.05)
    g = np.zeros(90)
    g[30:60] = 1.0
    g[30:33], g[60:63] = [0.33, 0.66, 1.0], [0.66, 0.33, 0.0]
    return Episode(q, g, t, instruction="pack the toys", source=f"lines:{k}", actions=droid_actions(q, g))


def _write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _lines_log() -> list[dict[str, Any]]:
    """15 attempts of an older log (no subgoals): 10 successes, 5 motion failures."""
    seconds = {"plan": 1.0, "execute": 0.5, "render": 0.0, "write": 0.1}
    outcomes = ["success"] * 10 + ["motion failure"] * 5
    return [
        {"seed": s, "outcome": o, "detail": "", "seconds": seconds, "frames": 90}
        for s, o in enumerate(outcomes)
    ]


def _execution_row(i: int) -> dict[str, Any]:
    """An alignment record whose execution entry has tracking errors (i + 1) x 1e-4 rad (median)
    and (i + 1) x 1e-3 rad (max) on joint j + 1 scaled by (j + 1)."""
    joints = np.arange(1, 8)
    return {
        "episode_index": i,
        "execution": {
            "tracking_error": {
                "frame_median": ((i + 1) * 1e-4 * joints).tolist(),
                "frame_max": ((i + 1) * 1e-3 * joints).tolist(),
                "physics_max": ((i + 1) * 1e-3 * joints).tolist(),
            },
            "executed_limits": {
                "velocity_ratio": [0.1 + 0.01 * i] * 7,
                "acceleration_ratio": [0.2 + 0.02 * i] * 7,
                "peak_acceleration_ratio": [0.9] * 7,
            },
            "saturated_frames": i % 2,
        },
    }


def test_execution_summary_of_alignment_records() -> None:
    out = m.execution_summary([_execution_row(i) for i in range(10)] + [{"episode_index": 10}])
    assert out is not None and out["episodes"] == 10
    np.testing.assert_allclose(out["frame_median"], 5.5e-4 * np.arange(1, 8))  # median of 1..10
    np.testing.assert_allclose(out["frame_max"], 10e-3 * np.arange(1, 8))
    assert out["velocity_ratio_max"] == pytest.approx(0.19)
    assert out["acceleration_ratio_max"] == pytest.approx(0.38)
    assert out["saturated_frames"] == 5
    assert m.execution_summary([{"episode_index": 0}]) is None


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("report_inputs")
    build_corpus(root / "ref", 60, seed=3, cfg=TINY_SYNTH)
    model = fit_reference(
        root / "ref", root / "model", seed=1, held_out_fraction=0.25, progress=False,
        encoder_config=TINY_ENCODER, latent_config=TINY_LATENT, gmm_config=GMMConfig(n_components=4),
    )  # fmt: skip
    teleop = LeRobotWriter(root / "teleop", DatasetSpec(version="v3.0"),
                           provenance={"config": {"task": "plate", "mode": "datafarm"}})  # fmt: skip
    teleop.add_episodes(list(synthesize(10, seed=5, cfg=TINY_SYNTH)))
    _write_jsonl(root / "teleop/meta/generate_log.jsonl", _plate_log())
    _write_jsonl(root / "teleop/meta/alignment.jsonl", [_execution_row(i) for i in range(10)])
    rng = np.random.default_rng(0)
    lines = LeRobotWriter(root / "lines", DatasetSpec(version="v2.1"),
                          provenance={"config": {"task": "tray", "mode": "raw"}})  # fmt: skip
    lines.add_episodes([line_episode(k, rng) for k in range(10)])
    _write_jsonl(root / "lines/meta/generate_log.jsonl", _lines_log())
    data = {"teleop": root / "teleop", "lines": root / "lines"}
    return {"root": root, "model": model, "reference": root / "ref", "data": data}


def _build(inputs: dict[str, Any], out: Path, **kw: Any) -> Any:
    return build_report(
        inputs["model"], inputs["reference"], inputs["data"], out, max_frames=MAX_FRAMES, config=SMALL, **kw
    )


@pytest.fixture(scope="module")
def report(inputs: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("report") / "REPORT"
    messages: list[str] = []
    summary = _build(inputs, out, seed=0, progress=messages.append)
    metrics = json.loads((out / "metrics.json").read_text())
    return {"out": out, "summary": summary, "metrics": metrics, "messages": messages}


def test_report_folder_holds_the_markdown_the_figures_and_the_metrics(report: dict[str, Any]) -> None:
    out = report["out"]
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([*report_build.FIGURES, "metrics.json", "report.md"])
    assert list(report["summary"].files) == names
    for fname in report_build.FIGURES:
        with Image.open(out / fname) as img:
            assert img.format == "PNG" and img.size[0] > 400 and img.size[1] > 300
    text = (out / "report.md").read_text()
    for fname in report_build.FIGURES:
        assert f"]({fname})" in text  # relative links
    assert "*c_traj of the segments" in text and "*C_traj" not in text  # symbols keep their case
    assert "*Moving frames projected" in text
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary folder left
    assert report["messages"][0].startswith("reading reference") and "figures" in report["messages"][-1]


def test_metrics_hold_the_headline_numbers_in_range(report: dict[str, Any]) -> None:
    metrics = report["metrics"]
    assert list(metrics["sources"]) == [REFERENCE, "teleop", "lines"]
    for name, src in metrics["sources"].items():
        for key in report_build.HEADLINE:
            assert key in src, (name, key)
        for key in ("config_inside_share", "embedding_inside_share", "endpoint_above_p99_share"):
            assert 0.0 <= src[key] <= 1.0, (name, key, src[key])
        assert src["c_traj_median"] > 0 and src["boundary_speed_median"] >= 0
        assert report["summary"].headline[name] == {k: src[k] for k in report_build.HEADLINE}
    ref = metrics["sources"][REFERENCE]
    assert ref["success_rate"] is None and ref["seconds_per_demo"] is None
    # The reference's own share (episode-wise cross-check of a 95 % contour). 60 short episodes do
    # not cover the reference as well as a real corpus does, so the tolerance is wide (the unit
    # test above checks the definition itself to 1 %); 300 episodes give 0.96 / 0.98.
    assert metrics["sanity"]["config_inside_share"] == ref["config_inside_share"]
    assert 0.8 <= metrics["sanity"]["config_inside_share"] <= 1.0
    assert 0.8 <= metrics["sanity"]["embedding_inside_share"] <= 1.0


def test_lines_score_apart_from_teleoperation(report: dict[str, Any], inputs: dict[str, Any]) -> None:
    src = report["metrics"]["sources"]
    tele, lines = src["teleop"], src["lines"]
    figures = {k: (tele[k], lines[k]) for k in report_build.HEADLINE[:6]}
    assert lines["config_inside_share"] < tele["config_inside_share"] - 0.2, figures
    assert tele["config_inside_share"] > 0.8, figures
    assert lines["endpoint_above_p99_share"] >= 0.9 and tele["endpoint_above_p99_share"] <= 0.5, figures
    assert lines["boundary_speed_median"] == pytest.approx(LINE_SPEED, abs=0.05), figures
    v_grip = inputs["model"].v_grip
    assert tele["boundary_speed_median"] < 2 * v_grip and src[REFERENCE]["boundary_speed_median"] < 2 * v_grip
    assert lines["c_traj_median"] > 2 * tele["c_traj_median"], figures
    assert lines["c_traj_above_p99_share"] > 0.5 > tele["c_traj_above_p99_share"], figures
    # The lines' speed profile is flat near LINE_SPEED (a few strokes slow where a joint limit clips
    # them); the teleoperation's is bell-shaped: slow at the gripper events, fast in between.
    prof = np.array(lines["speed_profile"]["median"])
    assert np.all(np.abs(prof[5:-5] - LINE_SPEED) < 0.05), prof
    bell = np.array(tele["speed_profile"]["median"])
    assert bell.max() > 3 * max(bell[0], bell[-1]), bell
    assert (
        lines["descriptors"]["straightness"]["median"] > 0.95 > tele["descriptors"]["straightness"]["median"]
    )
    # Separation from the reference's held-out segments: the lines stand apart, the teleoperation
    # (other episodes of the same corpus) does not; the calibration holds on the held-out ones.
    assert lines["c_traj_auc"] > 0.9 and abs(tele["c_traj_auc"] - 0.5) < 0.2, figures
    assert src[REFERENCE]["c_traj_auc"] is None
    sanity = report["metrics"]["sanity"]
    assert sanity["heldout_which"] == "held-out" and sanity["heldout_episodes"] > 0
    assert sanity["heldout_c_traj_under_p99_share"] > 0.9
    # Constant-speed lines accelerate only at their corners: their acceleration and jerk medians
    # lie below the teleoperation's range, which the teleoperation itself fills.
    aj_lines, aj_tele = lines["acceleration_jerk"], tele["acceleration_jerk"]
    assert aj_lines["total"] == aj_tele["total"] == 35
    assert aj_tele["inside"] >= 30 and aj_lines["inside"] < aj_tele["inside"], (aj_lines, aj_tele)
    assert lines["stroke_duration"]["n"] == lines["counts"]["strokes"]


def test_generation_outcomes_per_task_come_from_the_logs(report: dict[str, Any]) -> None:
    metrics = report["metrics"]
    plate, tray = metrics["tasks"]["plate"]["teleop"], metrics["tasks"]["tray"]["lines"]
    assert plate["mode"] == "datafarm" and tray["mode"] == "raw"
    assert plate["success_rate"] == pytest.approx(10 / 12) and plate["progress"] == pytest.approx(
        (10 + 5 / 7) / 11
    )
    assert tray["success_rate"] == pytest.approx(10 / 15) and tray["progress"] == 1.0
    assert tray["progress_attempts"] == 10
    assert plate["seconds_per_demo"] == pytest.approx(4.32) and tray["seconds_per_demo"] == pytest.approx(2.4)
    tele = metrics["sources"]["teleop"]
    assert (
        tele["success_rate"] == plate["success_rate"]
        and tele["seconds_per_demo"] == plate["seconds_per_demo"]
    )
    assert (
        tele["dataset"]["alignment_records"] == 10
        and metrics["sources"]["lines"]["dataset"]["alignment_records"] is None
    )
    assert tele["dataset"]["task"] == "plate" and tele["dataset"]["episodes"] == 10
    text = (report["out"] / "report.md").read_text()
    assert "| plate | teleop | datafarm | 12 | 83 % | 97 % | 4.32 |" in text
    # The execution records of the teleop source (the lines source has none).
    assert set(metrics["execution"]) == {"teleop"} and metrics["execution"]["teleop"]["episodes"] == 10
    assert "## Execution: tracking error and limits" in text
    assert "| teleop | 10 | 0.55 1.10 1.65 2.20 2.75 3.30 3.85 | 10.00 20.00" in text


def test_histograms_and_counts_in_the_metrics_agree(report: dict[str, Any], inputs: dict[str, Any]) -> None:
    """Every histogram in metrics.json counts each of its source's samples once."""
    metrics = report["metrics"]
    h = metrics["histograms"]
    for name, src in metrics["sources"].items():
        c = src["counts"]
        assert sum(h["c_traj"]["counts"][name]) == c["segments"] == src["c_traj"]["n"]
        assert sum(h["endpoint_c_conf"]["counts"][name]) == c["events"] == src["endpoint_c_conf"]["n"]
        assert sum(h["boundary_speed"]["counts"][name]) == 2 * c["events"] == src["boundary_speed"]["n"]
        assert sum(h["stroke_duration"]["counts"][name]) == c["strokes"] == src["stroke_duration"]["n"]
        for d in SMALL.descriptors:
            assert sum(h["descriptors"][d]["counts"][name]) == c["segments"]
        assert c["config_samples"] == min(c["moving_frames"], MAX_FRAMES)
    assert metrics["sources"]["lines"]["counts"]["events"] == 20  # 2 per episode
    assert metrics["model"]["percentiles"] == inputs["model"].percentiles
    assert (
        metrics["spaces"]["configurations"]["inside_share"]["lines"]
        == metrics["sources"]["lines"]["config_inside_share"]
    )


def test_same_seed_and_reloaded_bundle_give_the_same_numbers(
    report: dict[str, Any], inputs: dict[str, Any], tmp_path: Path
) -> None:
    """Rebuilt with the same seed from the saved bundle (what the CLI loads): identical metrics
    but for the creation time and the wall time. An existing folder is not replaced unasked."""
    again = tmp_path / "again"
    model = ReferenceModel.load(inputs["root"] / "model")
    build_report(model, inputs["reference"], inputs["data"], again, max_frames=MAX_FRAMES, config=SMALL)
    skip = ("created", "wall_seconds")
    first = {k: v for k, v in report["metrics"].items() if k not in skip}
    second = {k: v for k, v in json.loads((again / "metrics.json").read_text()).items() if k not in skip}
    assert first == second
    with pytest.raises(InputError, match="already exists"):
        _build(inputs, again, seed=0)


def test_a_failed_build_leaves_the_old_report_and_no_temporary_folder(
    inputs: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "REPORT"
    out.mkdir()
    (out / "report.md").write_text("old\n")

    def fail(metrics: dict[str, Any]) -> str:
        raise OSError("disk full")

    monkeypatch.setattr(report_build, "render_markdown", fail)
    with pytest.raises(OSError, match="disk full"):
        _build(inputs, out, seed=0, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["REPORT"]
    assert [p.name for p in out.iterdir()] == ["report.md"] and (out / "report.md").read_text() == "old\n"


def test_bad_sources_raise_one_line_errors(inputs: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(DataError, match="nowhere"):
        build_report(inputs["model"], inputs["reference"], {"x": tmp_path / "nowhere"}, tmp_path / "r")
    with pytest.raises(InputError, match="reference"):
        build_report(inputs["model"], inputs["reference"], {REFERENCE: inputs["reference"]}, tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_cli_report_takes_several_sources_after_one_data_flag(inputs: dict[str, Any], tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from datafarm.cli import app

    out = tmp_path / "R"
    data = [f"{name}={path}" for name, path in inputs["data"].items()]
    args = ["report", "--model", str(inputs["root"] / "model"), "--reference", str(inputs["reference"]),
            "--out", str(out), "--max-frames", "2000", "--data", *data]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(inputs["data"]) <= set(metrics["sources"])
    again = CliRunner().invoke(app, args)  # an existing report is not replaced without --overwrite
    assert again.exit_code != 0 and "overwrite" in str(again.exception)
