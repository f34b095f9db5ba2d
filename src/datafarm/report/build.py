"""`datafarm report`: how close generated datasets are to the reference, as a self-contained folder.

`build_report` reads the reference dataset and every generated dataset (LeRobot v2.1 / v3.0 via
`datafarm.reference.readers.read_episodes`: ours or DROID's port; at most
``ReportConfig.max_episodes`` valid episodes each, invalid ones skipped and counted), resamples
them to 15 Hz and measures, per source (the reference is the source named ``reference``):

1. **Joint configurations** (the paper's Figure 3a): the moving frames (joint speed over
   0.02 rad/s, the frames p_conf is fitted on) of every source, a seeded subsample of at most
   ``max_frames`` each, projected on the first two principal components of the *reference's*
   moving frames. A Gaussian KDE (Scott's bandwidth) per source; the reference's outer contour
   is the boundary of its 95 % highest-density region (see `datafarm.report.metrics`), from a
   KDE of at most ``kde_points`` reference points. ``config_inside_share``: the share of a
   source's points inside that contour. The reference's own share, the sanity figure (about
   0.95 for a reference that covers its distribution), is an episode-wise two-fold cross-check:
   the contour of half the reference episodes, the share of the other half's points inside.
2. **Trajectory embeddings** (Figure 3b): every source, the reference included, is cut into
   the same kind of segments: ``segments_per_episode`` windows per episode of U{50..95} frames
   (the planner-segment length at 15 Hz, the windows the model's latent Gaussian and c_traj
   percentiles were fitted on; at most ``max_segments`` per source), drawn with the seeded rng.
   Not strokes between gripper events: equal windows keep segment length out of the comparison
   and make c_traj comparable with the model's percentiles. Embedded by
   ``model.cost.embed_resampled``; PCA of the reference embeddings, KDE and inside share as in 1.
3. **c_traj** of those segments (``c_traj_median``, share above the model's p99).
4. **Endpoints**: the configurations at the first frame of every gripper event;
   ``endpoint_above_p99_share`` is the share with c_conf above ``model.percentiles["c_conf"]["p99"]``.
5. **Speeds**: stroke speed profiles over normalised time (strokes between gripper events) and
   boundary speeds (joint speed at both frames of every gripper event, the frames ``v_grip``
   is the mean of; ``boundary_speed_median``).
6. **Descriptors** of the segments (`datafarm.trajectory.descriptors`, ``ReportConfig.descriptors``).
7. **Generation** (per task): success rate, progress and seconds per demonstration from
   ``meta/generate_log.jsonl``; the task and mode from ``meta/datafarm.json``; the number of
   records in ``meta/alignment.jsonl`` when present.

The folder: ``report.md`` (relative PNG links), the PNGs, and ``metrics.json`` with every number
the figures and tables show (non-finite values as null). It is built in a hidden temporary
folder beside ``out`` and renamed into place when complete: a failure leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
import uuid
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.table import Table

from datafarm import __version__
from datafarm.errors import ConfigError, DataError, InputError
from datafarm.jsonutil import json_safe as _json_safe
from datafarm.reference.bundle import ReferenceModel
from datafarm.reference.episode import resample
from datafarm.reference.gmm import MOVING_SPEED_THRESHOLD, moving_frames
from datafarm.reference.readers import read_episodes
from datafarm.reference.train_encoder import sample_segments, window_descriptors
from datafarm.report import metrics as m
from datafarm.report.figures import (
    DensityPanel,
    density_figure,
    descriptor_figure,
    histogram_figure,
    speed_figure,
)
from datafarm.report.markdown import fmt, render_markdown
from datafarm.trajectory.descriptors import DESCRIPTOR_GROUPS, DESCRIPTOR_NAMES

REFERENCE = "reference"
DEFAULT_MAX_FRAMES = 20_000
DEFAULT_DESCRIPTORS = (
    "speed_mean",
    "straightness",
    "sparc",
    "submov_per_sec",
    "spec_centroid",
    "frac_moving",
)
# The descriptors whose medians are held against the reference's 5-95 % range: an alignment that
# buys its c_traj with speed jitter shows here (issue 21).
ACCEL_JERK = DESCRIPTOR_GROUPS["acceleration_jerk"]
METRICS_FILE = "metrics.json"
REPORT_FILE = "report.md"
# file -> (section title, caption)
FIGURES = {
    "config_pca.png": (
        "Joint configurations (Figure 3a)",
        "moving frames projected on the reference's first two principal components, KDE contours",
    ),
    "embedding_pca.png": (
        "Trajectory embeddings (Figure 3b)",
        "encoder embeddings of 50-95-frame segments on the reference's first two principal components",
    ),
    "c_traj.png": ("Trajectory cost c_traj", "c_traj of the segments with the model's p50 / p90 / p99"),
    "endpoints_c_conf.png": (
        "Endpoints: c_conf at gripper events",
        "c_conf of the configurations at gripper events with the model's p99",
    ),
    "speeds.png": ("Speeds", "stroke speed profiles and boundary speeds with the model's v_grip"),
    "descriptors.png": ("Motion descriptors", "descriptors of the segments"),
    "stroke_durations.png": ("Stroke durations", "durations of the strokes between gripper events"),
}
HEADLINE = (
    "config_inside_share",
    "embedding_inside_share",
    "endpoint_above_p99_share",
    "c_traj_median",
    "c_traj_above_p99_share",
    "c_traj_auc",
    "boundary_speed_median",
    "success_rate",
    "progress",
    "seconds_per_demo",
)
DEFINITIONS = {
    "config_inside_share": "share of the source's moving frames (joint speed > 0.02 rad/s; a seeded "
    "subsample of at most max_frames), projected on the first 2 principal components of the reference's "
    "moving frames, inside the reference's outer contour {x : p_ref(x) >= lambda}: p_ref a Gaussian KDE "
    "(Scott's bandwidth) of at most kde_points reference points, lambda such that the region holds "
    "contour_mass of p_ref's probability (Monte Carlo with level_samples draws). The reference's own share "
    "is an episode-wise two-fold cross-check: KDE and contour fitted on the points of half its episodes, "
    "the share of the other half's points inside, both ways round.",
    "embedding_inside_share": "as config_inside_share, for the encoder embeddings E_phi of segments "
    "(segments_per_episode windows of U{50..95} frames per episode at 15 Hz, for every source), projected on "
    "the first 2 principal components of the reference's embeddings",
    "endpoint_above_p99_share": "share of the configurations at the first frame of each gripper event (a "
    "run of gripper motion, steps > 0.01 per frame, total change >= 0.05) with c_conf above the model's p99",
    "c_traj_median": "median c_traj (squared Mahalanobis distance of E_phi to N(mu, Sigma)) of the segments",
    "c_traj_above_p99_share": "share of the segments with c_traj above the model's c_traj p99",
    "c_traj_auc": "ROC AUC of c_traj between the reference's held-out segments (the segments of the "
    "episodes the model's provenance lists as held out; all reference segments when none of them is in "
    "the reference read) and the source's segments: the probability that a source segment costs more "
    "than a reference one, ties half (Mann-Whitney U / (n_source n_reference)); 0.5 no separation, "
    "1 complete",
    "stroke_duration": "seconds from the first to the last frame of each stroke between gripper events",
    "acceleration_jerk": "for each of the 35 acceleration and jerk descriptors (acc_mean, acc_std, acc_max, "
    "jerk_mean, jerk_max of joints 1-7) of the segments: the source's median against the reference "
    "segments' 5-95 % range; a median above the 95th percentile means speed jitter",
    "boundary_speed_median": "median joint speed ||dq/dt||_2 (rad/s) at the last frame before and the first "
    "frame after each gripper event (the frames whose mean is the model's v_grip)",
    "success_rate": "successful attempts / attempts in meta/generate_log.jsonl",
    "progress": "mean fraction of rubric subgoals met per attempt (attempts without logged subgoals: 1 for a "
    "success, left out for a failure)",
    "seconds_per_demo": "all logged attempts' seconds (plan + execute + render + write) / successes",
    "speed_profile": "joint speed over normalised time of strokes between gripper events (median, 25 and "
    "75 %)",
    "tracking_error": "|q_measured - q_planned| per joint at the recorded frames of the executed "
    "demonstrations (the plan executed through DROID's 15 Hz joint-velocity interface): the median over "
    "episodes of each episode's median, and the largest over episodes of each episode's max; executed "
    "velocity and acceleration (the change of measured velocity over a 15 Hz period) as ratios to the "
    "joint limits; frames whose action saturated at |v| = 1",
}


@dataclass(frozen=True)
class ReportConfig:
    """What the report measures and how much of each source it reads (see the module docstring).

    contour_mass: probability inside the reference's outer contour. kde_points: most points a
    KDE is fitted on. level_samples: Monte Carlo draws for a contour level. max_episodes: valid
    episodes read per source (None: all). segments_per_episode, segment_min_frames,
    segment_max_frames: the segment windows. max_segments: per source (None: all).
    descriptors: names from `datafarm.trajectory.descriptors.DESCRIPTOR_NAMES` to histogram.
    n_bins: histogram bins. min_stroke_frames: shorter strokes have no speed profile.
    batch_size: segments per encoder call.
    """

    contour_mass: float = 0.95
    kde_points: int = 2000
    level_samples: int = 10_000
    max_episodes: int | None = 1000
    segments_per_episode: int = 8
    segment_min_frames: int = 50
    segment_max_frames: int = 95
    max_segments: int | None = 4000
    descriptors: tuple[str, ...] = DEFAULT_DESCRIPTORS
    n_bins: int = 40
    min_stroke_frames: int = 10
    batch_size: int = 256

    def __post_init__(self) -> None:
        if not 0 < self.contour_mass < 1:
            raise ConfigError(f"ReportConfig.contour_mass must lie in (0, 1), got {self.contour_mass}")
        if self.kde_points < 3 or self.level_samples < 100 or self.n_bins < 2 or self.batch_size < 1:
            raise ConfigError(
                "ReportConfig: kde_points >= 3, level_samples >= 100, n_bins >= 2, batch_size >= 1"
            )
        if not 3 <= self.segment_min_frames <= self.segment_max_frames or self.segments_per_episode < 1:
            raise ConfigError(
                "ReportConfig: 3 <= segment_min_frames <= segment_max_frames, segments_per_episode >= 1"
            )
        for name, v in (("max_episodes", self.max_episodes), ("max_segments", self.max_segments)):
            if v is not None and v < 1:
                raise ConfigError(f"ReportConfig.{name} must be >= 1 or None, got {v}")
        unknown = [d for d in self.descriptors if d not in DESCRIPTOR_NAMES]
        if unknown or not self.descriptors:
            raise ConfigError(f"ReportConfig.descriptors: unknown names {unknown} (or none given)")


@dataclass(frozen=True)
class ReportSummary:
    """What `build_report` wrote: the folder, the headline numbers per source, files, wall time."""

    out: Path
    headline: dict[str, dict[str, float | None]]
    files: tuple[str, ...]
    wall_seconds: float

    def table(self) -> Table:
        """The headline numbers as a rich table (one row per source)."""
        table = Table(title=f"datafarm report -> {self.out}")
        table.add_column("source")
        for key in HEADLINE:
            table.add_column(key.replace("_", " "), justify="right")
        for name, row in self.headline.items():
            table.add_row(name, *(fmt(row.get(k)) for k in HEADLINE))
        return table


# ---------------------------------------------------------------- arguments


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def parse_data_args(args: Sequence[str]) -> dict[str, Path]:
    """``["raw=runs/raw", "datafarm=runs/df"]`` -> {name: Path}, in order.

    InputError (one line, naming the argument) for a missing ``=``, an empty or odd name
    (letters, digits, ``_ . -``), the reserved name ``reference``, a repeated name, or no
    arguments at all.
    """
    if not args:
        raise InputError("--data: give at least one NAME=DIR")
    out: dict[str, Path] = {}
    for arg in args:
        name, sep, folder = arg.partition("=")
        name, folder = name.strip(), folder.strip()
        if not sep or not name or not folder:
            raise InputError(f"--data {arg!r}: expected NAME=DIR")
        if not _NAME.match(name):
            raise InputError(f"--data {arg!r}: NAME may hold letters, digits, '_', '.', '-' only")
        if name == REFERENCE:
            raise InputError(f"--data {arg!r}: the name {REFERENCE!r} is the reference's; pick another")
        if name in out:
            raise InputError(f"--data {arg!r}: the name {name!r} is given twice")
        out[name] = Path(folder)
    return out


# ---------------------------------------------------------------- reading sources


@dataclass(frozen=True)
class Source:
    """One dataset at 15 Hz: q per episode (T_i, 7), gripper per episode (T_i,), and its meta."""

    name: str
    root: Path
    q: list[np.ndarray]
    gripper: list[np.ndarray]
    read: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    episode_ids: tuple[str, ...] = ()  # each episode's source id (e.g. "synthetic:ep000002")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: cannot be read as JSON ({exc})") from None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The JSON objects of a .jsonl file, one per non-empty line (DataError naming file and line)."""
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: line {lineno}: not JSON ({exc})") from None
        if not isinstance(row, dict):
            raise DataError(f"{path}: line {lineno}: expected a JSON object")
        rows.append(row)
    return rows


def read_generate_log(path: Path) -> list[dict[str, Any]]:
    """The attempts of ``meta/generate_log.jsonl``; each needs ``outcome`` (a string) and
    ``seconds`` ({stage: number}); ``subgoals`` ({name: bool}) is optional."""
    rows = read_jsonl(path)
    for lineno, row in enumerate(rows, start=1):
        if not isinstance(row.get("outcome"), str):
            raise DataError(f"{path}: attempt {lineno}: field 'outcome' missing or not a string")
        seconds = row.get("seconds")
        if not isinstance(seconds, dict) or not all(isinstance(v, int | float) for v in seconds.values()):
            raise DataError(f"{path}: attempt {lineno}: field 'seconds' must map stages to numbers")
        if "subgoals" in row and row["subgoals"] is not None and not isinstance(row["subgoals"], dict):
            raise DataError(f"{path}: attempt {lineno}: field 'subgoals' must map names to booleans")
    return rows


def read_meta(root: Path) -> dict[str, Any]:
    """Task, mode, generation outcomes and alignment-record count of a generated dataset (the
    files that are absent give None)."""
    meta: dict[str, Any] = {
        "task": None, "mode": None, "generation": None, "alignment_records": None, "execution": None,
    }  # fmt: skip
    prov_path = root / "meta" / "datafarm.json"
    if prov_path.is_file():
        prov = _read_json(prov_path)
        config = prov.get("config") if isinstance(prov, dict) else None
        if isinstance(config, dict):
            meta["task"], meta["mode"] = config.get("task"), config.get("mode")
    log_path = root / "meta" / "generate_log.jsonl"
    if log_path.is_file():
        meta["generation"] = m.task_outcomes(read_generate_log(log_path))
    align_path = root / "meta" / "alignment.jsonl"
    if align_path.is_file():
        rows = read_jsonl(align_path)
        meta["alignment_records"] = len(rows)
        meta["execution"] = m.execution_summary(rows)
    return meta


def load_source(name: str, root: Path, max_episodes: int | None) -> Source:
    """Read, validate (invalid episodes skipped and counted) and resample a dataset to 15 Hz."""
    stream = read_episodes(root, skip_invalid=True, max_episodes=max_episodes)
    qs, grips, ids = [], [], []
    for ep in stream:
        ep15 = resample(ep, m.F_HZ)
        qs.append(np.array(ep15.joint_position))
        grips.append(np.array(ep15.gripper_position))
        ids.append(ep.source)
    report = stream.report
    if not qs:
        raise DataError(f"{root}: no usable episodes for source {name!r} ({report.summary()})")
    read = {
        "path": str(root),
        "episodes": len(qs),
        "frames_15hz": int(sum(len(q) for q in qs)),
        "frames_read": report.frames,
        "skipped": dict(report.counts),
        "summary": report.summary(),
    }
    return Source(name, root, qs, grips, read, read_meta(root) if name != REFERENCE else {}, tuple(ids))


# ---------------------------------------------------------------- measuring one source


@dataclass(frozen=True)
class Measured:
    """A source's samples: moving-frame configurations (N, 7) and the episode of each (N,),
    segment embeddings (K, d) and the episode of each (K,), their c_traj (K,), descriptors
    (K, n_desc) and acceleration/jerk descriptors (K, 35), endpoint configurations (E, 7) and
    their c_conf (E,), boundary speeds (2 E,), stroke speed profiles (S, PROFILE_POINTS) and
    stroke durations (S,) s."""

    configs: np.ndarray
    config_episodes: np.ndarray
    embeddings: np.ndarray
    segment_episodes: np.ndarray
    c_traj: np.ndarray
    descriptors: np.ndarray
    endpoints: np.ndarray
    endpoint_c_conf: np.ndarray
    boundary: np.ndarray
    profiles: np.ndarray
    counts: dict[str, int]
    accel_jerk: np.ndarray
    stroke_seconds: np.ndarray


def source_rng(seed: int, name: str) -> np.random.Generator:
    """The rng of one source: depends on the seed and the source's name, not on the order."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _moving_sample(
    src: Source, max_frames: int | None, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, int]:
    """A subsample of the moving frames (N, 7), their episodes (N,), and the moving-frame count."""
    masks = [moving_frames(q, m.F_HZ, MOVING_SPEED_THRESHOLD) for q in src.q]
    frames = np.concatenate([q[k] for q, k in zip(src.q, masks, strict=True)])  # (M, 7)
    episode = np.concatenate([np.full(int(k.sum()), i) for i, k in enumerate(masks)])  # (M,)
    idx = m.subsample(len(frames), max_frames, rng)
    return frames[idx], episode[idx], len(frames)


def _segments(src: Source, cfg: ReportConfig, rng: np.random.Generator) -> np.ndarray:
    lengths = np.array([len(q) for q in src.q])
    windows = sample_segments(
        lengths, cfg.segments_per_episode, cfg.segment_min_frames, cfg.segment_max_frames, rng
    )
    return windows[m.subsample(len(windows), cfg.max_segments, rng)]  # (K, 3)


def _event_samples(
    src: Source, cfg: ReportConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Endpoints (E, 7), boundary speeds (2 E,), stroke profiles (S, P), stroke durations (S,)
    and the event count E."""
    ends, speeds, profiles = [np.zeros((0, 7))], [np.zeros(0)], [np.zeros((0, m.PROFILE_POINTS))]
    durations = [np.zeros(0)]
    for q, g in zip(src.q, src.gripper, strict=True):
        events = m.event_frames(g)
        ends.append(m.endpoint_configs(q, events))
        speeds.append(m.boundary_speeds(q, events, m.F_HZ))
        for stroke in m.strokes(len(q), events, cfg.min_stroke_frames):
            profiles.append(m.speed_profile(q, stroke, m.F_HZ)[None])
        durations.append(m.stroke_durations(len(q), events, m.F_HZ, cfg.min_stroke_frames))
    endpoints = np.concatenate(ends)
    return (
        endpoints,
        np.concatenate(speeds),
        np.concatenate(profiles),
        np.concatenate(durations),
        len(endpoints),
    )


def measure_source(
    src: Source, model: ReferenceModel, cfg: ReportConfig, max_frames: int | None, seed: int
) -> Measured:
    """Every sample the report needs from one source (seeded by the seed and the source's name)."""
    rng = source_rng(seed, src.name)
    configs, config_episodes, n_moving = _moving_sample(src, max_frames, rng)
    windows = _segments(src, cfg, rng)
    z = m.embed_segments(model.cost, src.q, windows, cfg.batch_size)  # (K, d)
    desc_idx = [DESCRIPTOR_NAMES.index(d) for d in cfg.descriptors]
    all_desc = window_descriptors(src.q, windows, m.F_HZ)  # (K, 113)
    desc = all_desc[:, desc_idx]  # (K, n_desc)
    accel_jerk = all_desc[:, [DESCRIPTOR_NAMES.index(d) for d in ACCEL_JERK]]  # (K, 35)
    endpoints, boundary, profiles, stroke_seconds, n_events = _event_samples(src, cfg)
    with torch.no_grad():
        c_end = model.c_conf(torch.from_numpy(endpoints)).numpy() if len(endpoints) else np.zeros(0)
    counts = {
        "moving_frames": n_moving,
        "config_samples": len(configs),
        "segments": len(windows),
        "events": n_events,
        "strokes": len(profiles),
    }
    c_traj = m.mahalanobis_sq(model.cost, z)
    return Measured(
        configs, config_episodes, z, windows[:, 0], c_traj, desc, endpoints, c_end, boundary, profiles,
        counts, accel_jerk, stroke_seconds,
    )  # fmt: skip


# ---------------------------------------------------------------- projections and contours


@dataclass(frozen=True)
class SpaceResult:
    """One projected space: the PCA, the reference contour level, the panels and the shares."""

    projection: m.Projection
    level: float
    panels: dict[str, DensityPanel]
    own_levels: dict[str, float | None]


def _own_density(points: np.ndarray, cfg: ReportConfig, seed: int) -> tuple[Any, float | None]:
    """A source's own KDE (on at most kde_points of its points) and its outer level; None when
    its points span no area (e.g. identical segments)."""
    rng = np.random.default_rng(seed)
    try:
        kde = m.fit_kde(points[m.subsample(len(points), cfg.kde_points, rng)])
    except InputError:
        return None, None
    return kde, m.hdr_level(kde, cfg.contour_mass, cfg.level_samples, seed)


def project_space(
    samples: Mapping[str, np.ndarray], ref_episodes: np.ndarray, cfg: ReportConfig, seed: int, what: str
) -> SpaceResult:
    """PCA of the reference's samples; the reference's outer contour from a KDE of (at most
    kde_points of) them; every source's inside share. The reference's own share is the
    episode-wise two-fold cross-check (`metrics.cross_checked_share`; ref_episodes: the
    episode of each reference sample), since its share of the points the KDE was fitted on
    would be biased upwards."""
    ref = samples[REFERENCE]
    if len(ref) < 6:
        raise DataError(f"reference: {len(ref)} {what}; the report needs at least 6")
    pca = m.fit_pca(ref)
    proj = {name: pca.project(x) for name, x in samples.items()}
    rng = source_rng(seed, f"{REFERENCE}:{what}")
    try:
        ref_kde = m.fit_kde(proj[REFERENCE][m.subsample(len(ref), cfg.kde_points, rng)])
        ref_share = m.cross_checked_share(
            proj[REFERENCE], ref_episodes, cfg.contour_mass, cfg.kde_points, cfg.level_samples, seed
        )
    except InputError as exc:
        raise DataError(f"reference: {what}: {exc}") from None
    level = m.hdr_level(ref_kde, cfg.contour_mass, cfg.level_samples, seed)
    panels: dict[str, DensityPanel] = {}
    own_levels: dict[str, float | None] = {}
    for name, pts in proj.items():
        own: float | None
        if name == REFERENCE:
            kde, own, inside = ref_kde, level, ref_share
        else:
            (kde, own), inside = _own_density(pts, cfg, seed), m.inside_share(ref_kde, level, pts)
        panels[name] = DensityPanel(pts, kde, own, inside)
        own_levels[name] = own
    return SpaceResult(pca, level, panels, own_levels)


# ---------------------------------------------------------------- metrics.json


def _profile_stats(profiles: np.ndarray) -> dict[str, list[float]]:
    if len(profiles) == 0:
        return {"median": [], "q25": [], "q75": []}
    q25, q50, q75 = np.percentile(profiles, [25, 50, 75], axis=0)
    return {"median": q50.tolist(), "q25": q25.tolist(), "q75": q75.tolist()}


def _histograms(values: Mapping[str, np.ndarray], n_bins: int, scale: m.Scale = "linear") -> dict[str, Any]:
    edges = m.shared_bins(values.values(), n_bins, scale)
    counts = {k: m.histogram(v, edges) for k, v in values.items()}
    return {"edges": edges.tolist(), "scale": scale, "counts": counts}


@dataclass(frozen=True)
class HeldOut:
    """The reference segments a source's c_traj is compared with: c_traj (K,) and which they are
    ("held-out": the episodes the model's provenance lists as held out; "all": none of those was
    read, so every reference segment)."""

    c_traj: np.ndarray
    which: str
    episodes: int


def heldout_reference(ref: Source, meas: Measured, model: ReferenceModel) -> HeldOut:
    """The c_traj of the reference's held-out segments (see `HeldOut`)."""
    listed = set(model.provenance.get("heldout_sources") or ())
    held = np.array([i for i, sid in enumerate(ref.episode_ids) if sid in listed], dtype=np.int64)
    if len(held) == 0:
        return HeldOut(meas.c_traj, "all", len(ref.q))
    mask = np.isin(meas.segment_episodes, held)
    if not mask.any():
        return HeldOut(meas.c_traj, "all", len(ref.q))
    return HeldOut(meas.c_traj[mask], "held-out", len(held))


def _headline(
    name: str,
    meas: Measured,
    spaces: Mapping[str, SpaceResult],
    model: ReferenceModel,
    meta: Mapping[str, Any],
    heldout: HeldOut,
) -> dict[str, float | None]:
    gen = meta.get("generation") or {}
    return {
        "config_inside_share": spaces["configurations"].panels[name].inside,
        "embedding_inside_share": spaces["embeddings"].panels[name].inside,
        "endpoint_above_p99_share": m.share_above(meas.endpoint_c_conf, model.percentiles["c_conf"]["p99"]),
        "c_traj_median": m.summary(meas.c_traj)["median"],
        "c_traj_above_p99_share": m.share_above(meas.c_traj, model.percentiles["c_traj"]["p99"]),
        "c_traj_auc": None if name == REFERENCE else m.roc_auc(heldout.c_traj, meas.c_traj),
        "boundary_speed_median": m.summary(meas.boundary)["median"],
        "success_rate": gen.get("success_rate"),
        "progress": gen.get("progress"),
        "seconds_per_demo": gen.get("seconds_per_demo"),
    }


def _accel_jerk(ref: Measured, meas: Measured) -> dict[str, Any]:
    """Each acceleration/jerk descriptor's median against the reference's 5-95 % range, and the
    number of them whose median lies inside."""
    per = {
        d: m.within_reference_range(ref.accel_jerk[:, i], meas.accel_jerk[:, i])
        for i, d in enumerate(ACCEL_JERK)
    }
    above = sum(1 for v in per.values() if v["median"] > v["ref_hi"])
    return {"descriptors": per, "inside": sum(bool(v["inside"]) for v in per.values()), "above": above,
            "total": len(per)}  # fmt: skip


def _source_metrics(
    src: Source,
    meas: Measured,
    spaces: Mapping[str, SpaceResult],
    model: ReferenceModel,
    cfg: ReportConfig,
    ref: Measured,
    heldout: HeldOut,
) -> dict[str, Any]:
    out: dict[str, Any] = dict(_headline(src.name, meas, spaces, model, src.meta, heldout))
    out["dataset"] = {**src.read, **{k: v for k, v in src.meta.items() if k != "generation"}}
    out["counts"] = meas.counts
    out["c_traj"] = m.summary(meas.c_traj)
    out["endpoint_c_conf"] = m.summary(meas.endpoint_c_conf)
    out["boundary_speed"] = m.summary(meas.boundary)
    out["speed_profile"] = _profile_stats(meas.profiles)
    out["stroke_duration"] = m.summary(meas.stroke_seconds)
    out["acceleration_jerk"] = _accel_jerk(ref, meas)
    out["descriptors"] = {d: m.summary(meas.descriptors[:, i]) for i, d in enumerate(cfg.descriptors)}
    out["contour_level_own"] = {k: s.own_levels[src.name] for k, s in spaces.items()}
    out["generation"] = src.meta.get("generation")
    return out


def _tasks(sources: Mapping[str, Source]) -> dict[str, dict[str, Any]]:
    """{task: {source: generation outcomes}} for the sources with a generate log."""
    tasks: dict[str, dict[str, Any]] = {}
    for name, src in sources.items():
        gen = src.meta.get("generation")
        if gen is not None:
            task = str(src.meta.get("task") or "unknown")
            tasks.setdefault(task, {})[name] = {"mode": src.meta.get("mode"), **gen}
    return tasks


def _space_metrics(space: SpaceResult, cfg: ReportConfig) -> dict[str, Any]:
    return {
        "pca": space.projection.to_dict(),
        "reference_contour_level": space.level,
        "contour_mass": cfg.contour_mass,
        "inside_share": {name: p.inside for name, p in space.panels.items()},
    }


def _model_metrics(model: ReferenceModel) -> dict[str, Any]:
    keep = (
        "reference",
        "content_hash",
        "episodes",
        "frames",
        "schedule",
        "seed",
        "created",
        "objective",
        "negatives",
    )
    return {
        "percentiles": model.percentiles,
        "v_grip": model.v_grip,
        "provenance": {k: model.provenance.get(k) for k in keep},
    }


# ---------------------------------------------------------------- figures


def _figures(folder: Path, metrics: dict[str, Any], spaces: Mapping[str, SpaceResult]) -> None:
    """Write the PNGs of FIGURES into folder from the numbers in metrics (and the projections)."""
    mass = 100 * metrics["config"]["contour_mass"]
    for key, fname, what in (
        ("configurations", "config_pca.png", "joint configurations (moving frames)"),
        ("embeddings", "embedding_pca.png", "trajectory embeddings (segments)"),
    ):
        sp = spaces[key]
        title = f"{what}; thick: reference {mass:.0f} % contour"
        density_figure(folder / fname, title, sp.panels, REFERENCE, sp.projection.explained)
    h, pct = metrics["histograms"], metrics["model"]["percentiles"]
    for fname, key, title, lines in (
        ("c_traj.png", "c_traj", "c_traj of 50-95-frame segments", pct["c_traj"]),
        (
            "endpoints_c_conf.png",
            "endpoint_c_conf",
            "c_conf at gripper events",
            {"p99": pct["c_conf"]["p99"]},
        ),
    ):
        hk = h[key]
        xlabel = key.replace("endpoint_", "")
        histogram_figure(
            folder / fname, title, xlabel, np.array(hk["edges"]), hk["counts"], REFERENCE, lines, hk["scale"]
        )
    profiles = {k: s["speed_profile"] for k, s in metrics["sources"].items()}
    hb = h["boundary_speed"]
    v_grip = metrics["model"]["v_grip"]
    speed_figure(folder / "speeds.png", profiles, np.array(hb["edges"]), hb["counts"], REFERENCE, v_grip)
    panels = {d: (np.array(v["edges"]), v["counts"]) for d, v in h["descriptors"].items()}
    descriptor_figure(folder / "descriptors.png", panels, REFERENCE)
    hs = h["stroke_duration"]
    ref_median = metrics["sources"][REFERENCE]["stroke_duration"]["median"]
    lines = {"reference median (s)": ref_median} if np.isfinite(ref_median) else {}
    histogram_figure(
        folder / "stroke_durations.png", "strokes between gripper events", "stroke duration (s)",
        np.array(hs["edges"]), hs["counts"], REFERENCE, lines,
    )  # fmt: skip


# ---------------------------------------------------------------- the build


def _replace_dir(src: Path, dest: Path) -> None:
    """Rename folder src to dest; an existing dest is moved aside first and removed afterwards."""
    if not dest.exists():
        os.rename(src, dest)
        return
    old = dest.parent / f".{dest.name}.old-{uuid.uuid4().hex[:12]}"
    os.rename(dest, old)
    try:
        os.rename(src, dest)
    except BaseException:
        os.rename(old, dest)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _collect(
    model: ReferenceModel,
    sources: dict[str, Source],
    cfg: ReportConfig,
    max_frames: int | None,
    seed: int,
    say: Callable[[str], None],
) -> tuple[dict[str, Measured], dict[str, SpaceResult]]:
    measured = {}
    for name, src in sources.items():
        say(f"measuring {name} ({src.read['episodes']} episodes)")
        measured[name] = measure_source(src, model, cfg, max_frames, seed)
    say("projections and contours")
    spaces = {
        "configurations": project_space(
            {k: v.configs for k, v in measured.items()},
            measured[REFERENCE].config_episodes,
            cfg,
            seed,
            "moving frames",
        ),
        "embeddings": project_space(
            {k: v.embeddings for k, v in measured.items()},
            measured[REFERENCE].segment_episodes,
            cfg,
            seed,
            "segments",
        ),
    }
    return measured, spaces


def _assemble(
    model: ReferenceModel,
    sources: dict[str, Source],
    measured: dict[str, Measured],
    spaces: dict[str, SpaceResult],
    cfg: ReportConfig,
    max_frames: int | None,
    seed: int,
) -> dict[str, Any]:
    ref = measured[REFERENCE]
    heldout = heldout_reference(sources[REFERENCE], ref, model)
    per = {n: _source_metrics(sources[n], measured[n], spaces, model, cfg, ref, heldout) for n in sources}
    hist = {
        "c_traj": _histograms({n: v.c_traj for n, v in measured.items()}, cfg.n_bins, scale="log"),
        "endpoint_c_conf": _histograms(
            {n: v.endpoint_c_conf for n, v in measured.items()}, cfg.n_bins, scale="symlog"
        ),
        "boundary_speed": _histograms({n: v.boundary for n, v in measured.items()}, cfg.n_bins),
        "stroke_duration": _histograms({n: v.stroke_seconds for n, v in measured.items()}, cfg.n_bins),
        "descriptors": {
            d: _histograms({n: v.descriptors[:, i] for n, v in measured.items()}, cfg.n_bins)
            for i, d in enumerate(cfg.descriptors)
        },
    }
    return {
        "format": 1,
        "datafarm_version": __version__,
        "reference_name": REFERENCE,
        "headline": list(HEADLINE),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "seed": seed,
        "config": {**asdict(cfg), "max_frames": max_frames},
        "model": _model_metrics(model),
        "sources": per,
        "sanity": {
            **{k: per[REFERENCE][f"{k}"] for k in ("config_inside_share", "embedding_inside_share")},
            "heldout_c_traj_under_p99_share": 1.0
            - m.share_above(heldout.c_traj, model.percentiles["c_traj"]["p99"]),
            "heldout_segments": len(heldout.c_traj),
            "heldout_episodes": heldout.episodes,
            "heldout_which": heldout.which,
        },
        "tasks": _tasks(sources),
        "execution": {n: s.meta["execution"] for n, s in sources.items() if s.meta.get("execution")},
        "spaces": {k: _space_metrics(s, cfg) for k, s in spaces.items()},
        "histograms": hist,
        "definitions": DEFINITIONS,
        "figures": FIGURES,
    }


def build_report(
    model: ReferenceModel,
    reference: Path,
    data: dict[str, Path],
    out: Path,
    *,
    max_frames: int | None = DEFAULT_MAX_FRAMES,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    config: ReportConfig | None = None,
    overwrite: bool = False,
) -> ReportSummary:
    """Measure the reference and the generated datasets ``data`` ({name: root}) against ``model``
    and write the report folder ``out`` atomically (see the module docstring).

    max_frames: moving frames per source in the configuration projection (a seeded subsample;
    None: all). seed: every subsample and Monte Carlo draw. progress: called with a one-line
    message before each stage. An existing ``out`` is replaced only with ``overwrite=True``.
    """
    t0 = time.perf_counter()
    cfg = config or ReportConfig()
    out = Path(out)
    if out.exists() and not overwrite:
        raise InputError(f"{out}: already exists (pass overwrite=True, or --overwrite, to replace it)")
    if max_frames is not None and max_frames < 6:
        raise InputError(f"max_frames must be >= 6 or None, got {max_frames}")
    if REFERENCE in data:
        raise InputError(f"--data: the name {REFERENCE!r} is the reference's; pick another")
    say = progress or (lambda _msg: None)
    sources = {}
    for name, root in {REFERENCE: Path(reference), **{k: Path(v) for k, v in data.items()}}.items():
        say(f"reading {name} ({root})")
        sources[name] = load_source(name, root, cfg.max_episodes)
    measured, spaces = _collect(model, sources, cfg, max_frames, seed, say)
    metrics = _assemble(model, sources, measured, spaces, cfg, max_frames, seed)
    say("figures and report")
    metrics["wall_seconds"] = time.perf_counter() - t0
    files = _write_folder(out, metrics, spaces)
    headline = {n: {k: _json_safe(s[k]) for k in HEADLINE} for n, s in metrics["sources"].items()}
    return ReportSummary(out, headline, files, time.perf_counter() - t0)


def _write_folder(out: Path, metrics: dict[str, Any], spaces: Mapping[str, SpaceResult]) -> tuple[str, ...]:
    """Write figures, metrics.json and report.md into a temporary folder, then rename it to out."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    try:
        _figures(tmp, metrics, spaces)
        safe = _json_safe(metrics)
        (tmp / METRICS_FILE).write_text(json.dumps(safe, indent=1, allow_nan=False) + "\n")
        (tmp / REPORT_FILE).write_text(render_markdown(safe))
        files = tuple(sorted(p.name for p in tmp.iterdir()))
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return files


__all__ = [
    "DEFAULT_DESCRIPTORS",
    "DEFAULT_MAX_FRAMES",
    "DEFINITIONS",
    "FIGURES",
    "HEADLINE",
    "REFERENCE",
    "Measured",
    "ReportConfig",
    "ReportSummary",
    "Source",
    "build_report",
    "load_source",
    "measure_source",
    "parse_data_args",
    "project_space",
    "read_generate_log",
    "read_meta",
]
