"""report.md from the report's metrics dict (as written to metrics.json: non-finite values None).

Everything shown comes from the dict: the headline keys (``metrics["headline"]``), the sources,
the generation outcomes per task, the figures (``metrics["figures"]``: file -> (title,
caption)) and the definitions. Figures are linked by relative path, so the folder can move.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

# Headline keys shown as percentages.
PERCENT_KEYS = frozenset(
    {
        "config_inside_share",
        "embedding_inside_share",
        "endpoint_above_p99_share",
        "c_traj_above_p99_share",
        "success_rate",
        "progress",
    }
)


def sentence_case(caption: str) -> str:
    """The caption with its first letter capitalised, unless it opens with a symbol such as
    c_traj or c_conf (whose case is its name)."""
    first = caption.split(" ", 1)[0]
    return caption if "_" in first else caption[:1].upper() + caption[1:]


def fmt(x: Any, pct: bool = False) -> str:
    """A number for a table: 'n/a' for None or non-finite, '74 %' for a share, else 3 digits."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if pct:
        return f"{100 * x:.0f} %"
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A Markdown table as lines."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def headline_table(metrics: dict[str, Any]) -> list[str]:
    keys = metrics["headline"]
    rows = [[name, *(fmt(s[k], k in PERCENT_KEYS) for k in keys)] for name, s in metrics["sources"].items()]
    return table(["source", *(k.replace("_", " ") for k in keys)], rows)


def samples_table(metrics: dict[str, Any]) -> list[str]:
    """Per source: episodes read and skipped, and the samples each measurement used."""
    header = [
        "source",
        "episodes",
        "skipped",
        "moving frames",
        "config samples",
        "segments",
        "events",
        "strokes",
    ]
    rows = []
    for name, s in metrics["sources"].items():
        d, c = s["dataset"], s["counts"]
        skipped = ", ".join(f"{k} {v}" for k, v in d["skipped"].items()) or "0"
        rows.append(
            [
                name,
                str(d["episodes"]),
                skipped,
                *(str(c[k]) for k in ("moving_frames", "config_samples", "segments", "events", "strokes")),
            ]
        )
    return table(header, rows)


def _subgoals(g: dict[str, Any]) -> str:
    rates = g.get("subgoal_rates") or {}
    return ", ".join(f"{k} {fmt(v, True)}" for k, v in rates.items()) or "not logged"


def tasks_table(metrics: dict[str, Any]) -> list[str]:
    """Per task and source: attempts, success, progress, seconds per demonstration, subgoals."""
    rows = []
    for task, by_source in metrics["tasks"].items():
        for name, g in by_source.items():
            stages = " / ".join(f"{k} {v:.2f}" for k, v in g["seconds_per_demo_by_stage"].items())
            rows.append(
                [
                    task,
                    name,
                    str(g["mode"]),
                    str(g["attempts"]),
                    fmt(g["success_rate"], True),
                    fmt(g["progress"], True),
                    fmt(g["seconds_per_demo"]),
                    stages or "n/a",
                    _subgoals(g),
                ]
            )
    if not rows:
        return ["No source has a meta/generate_log.jsonl."]
    header = [
        "task",
        "source",
        "mode",
        "attempts",
        "success",
        "progress",
        "s / demo",
        "s / demo by stage",
        "subgoals met",
    ]
    return table(header, rows)


def _mrad(values: Sequence[float]) -> str:
    return " ".join(f"{1e3 * v:.2f}" for v in values)


def execution_table(metrics: dict[str, Any]) -> list[str]:
    """Per generated source: the tracking error of the executed demonstrations per joint and
    the executed motion against the limits."""
    rows = [
        [
            name,
            str(e["episodes"]),
            _mrad(e["frame_median"]),
            _mrad(e["frame_max"]),
            fmt(e["velocity_ratio_max"]),
            fmt(e["acceleration_ratio_max"]),
            str(e["saturated_frames"]),
        ]
        for name, e in metrics.get("execution", {}).items()
    ]
    if not rows:
        return ["No source has execution records in meta/alignment.jsonl."]
    header = [
        "source",
        "episodes",
        "tracking median, joints 1-7 (mrad)",
        "tracking max, joints 1-7 (mrad)",
        "max velocity / limit",
        "max acceleration / limit",
        "saturated frames",
    ]
    return table(header, rows)


def separation_lines(metrics: dict[str, Any]) -> list[str]:
    """How well c_traj tells each source from the reference's held-out segments."""
    sanity, p99 = metrics["sanity"], metrics["model"]["percentiles"]["c_traj"]["p99"]
    which = "held-out" if sanity["heldout_which"] == "held-out" else "(none listed as held out: all)"
    rows = [
        [name, fmt(s["c_traj_auc"]), fmt(s["c_traj_above_p99_share"], True), fmt(s["c_traj_median"])]
        for name, s in metrics["sources"].items()
        if name != metrics["reference_name"]
    ]
    return [
        f"Reference segments compared with: {sanity['heldout_segments']} segments of "
        f"{sanity['heldout_episodes']} {which} episodes; "
        f"{fmt(sanity['heldout_c_traj_under_p99_share'], True)} of them are under the model's "
        f"c_traj p99 ({fmt(p99)}; calibration: about 99 %).",
        "",
        *table(["source", "c_traj AUC vs reference", "share above p99", "c_traj median"], rows),
    ]


def accel_jerk_table(metrics: dict[str, Any]) -> list[str]:
    """Per descriptor name (joints pooled as counts): how many joints' medians lie inside the
    reference's 5-95 % range and how many above it, per source."""
    names = [n for n in metrics["sources"] if n != metrics["reference_name"]]
    kinds = ("acc_mean", "acc_std", "acc_max", "jerk_mean", "jerk_max")
    rows = []
    for kind in kinds:
        cells = []
        for n in names:
            per = metrics["sources"][n]["acceleration_jerk"]["descriptors"]
            mine = [v for d, v in per.items() if d.startswith(kind + "_j")]
            inside = sum(bool(v["inside"]) for v in mine)
            above = sum(1 for v in mine if v["median"] is not None and v["median"] > v["ref_hi"])
            cells.append(f"{inside} / {len(mine)} ({above} above)")
        rows.append([kind, *cells])
    summaries = [metrics["sources"][n]["acceleration_jerk"] for n in names]
    totals = [f"{a['inside']} / {a['total']} ({a['above']} above)" for a in summaries]
    return table(
        ["descriptor: joints with median inside the reference's 5-95 %", *names], [*rows, ["all", *totals]]
    )


def descriptor_table(metrics: dict[str, Any]) -> list[str]:
    names = list(metrics["sources"])
    rows = [
        [d, *(fmt(metrics["sources"][n]["descriptors"][d]["median"]) for n in names)]
        for d in metrics["config"]["descriptors"]
    ]
    return table(["descriptor (median)", *names], rows)


def _intro(metrics: dict[str, Any]) -> list[str]:
    ref = metrics["sources"][metrics["reference_name"]]["dataset"]
    prov = metrics["model"]["provenance"]
    return [
        "# DATAFARM alignment report",
        "",
        f"Built {metrics['created']} by datafarm {metrics['datafarm_version']}, seed {metrics['seed']}.",
        f"Reference: `{ref['path']}` ({ref['summary']}).",
        f"ReferenceModel: fitted on {prov.get('episodes')} episodes of `{prov.get('reference')}` "
        f"({prov.get('content_hash')}); c_conf p99 {fmt(metrics['model']['percentiles']['c_conf']['p99'])}, "
        f"c_traj p99 {fmt(metrics['model']['percentiles']['c_traj']['p99'])}, "
        f"v_grip {fmt(metrics['model']['v_grip'])} rad/s. Encoder objective: {_objective(metrics)}.",
    ]


def _objective(metrics: dict[str, Any]) -> str:
    prov = metrics["model"]["provenance"]
    if prov.get("objective") == "fisher":
        neg = prov.get("negatives") or {}
        return f"descriptor regression with the Fisher term against planner negatives (`{neg.get('path')}`)"
    return "the paper's self-supervised descriptor regression (no planner negatives)"


def render_markdown(metrics: dict[str, Any]) -> str:
    """The whole report.md."""
    sanity, mass = metrics["sanity"], metrics["config"]["contour_mass"]
    lines = [*_intro(metrics), "", "## Headline", "", *headline_table(metrics), ""]
    lines += [
        f"Sanity: the reference's own inside shares (episode-wise two-fold cross-check) are "
        f"{fmt(sanity['config_inside_share'], True)} (configurations) and "
        f"{fmt(sanity['embedding_inside_share'], True)} (embeddings), for a {fmt(mass, True)} contour.",
        "",
        "## Samples",
        "",
        *samples_table(metrics),
        "",
        "## Generation per task",
        "",
        *tasks_table(metrics),
        "",
        "## Execution: tracking error and limits",
        "",
        *execution_table(metrics),
        "",
    ]
    for fname, (title, caption) in metrics["figures"].items():
        lines += [
            f"## {title}",
            "",
            f"![{caption}]({fname})",
            "",
            f"*{sentence_case(caption)}.*",
            "",
        ]
        if fname == "descriptors.png":
            lines += [*descriptor_table(metrics), ""]
            lines += [
                "Acceleration and jerk against the reference's range:",
                "",
                *accel_jerk_table(metrics),
                "",
            ]
        if fname == "c_traj.png":
            lines += ["Separation from the reference:", "", *separation_lines(metrics), ""]
    lines += ["## Definitions", ""] + [f"- **{k}**: {v}" for k, v in metrics["definitions"].items()]
    return "\n".join(lines) + "\n"


__all__ = ["fmt", "render_markdown", "table"]
