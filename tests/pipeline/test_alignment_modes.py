"""(slow) The alignment modes end to end on the built-in reference model: raw vs datafarm.

One plate demonstration per mode from the same generation seeds, with the demo-schedule model of
the built-in corpus (`demo_bundle`, conftest). The checks are the issue's "done when" items on a
small run: endpoint choice by c_conf (the chosen endpoint is the lowest-c_conf candidate after
the slide along its self-motion manifold, and at most one of six is above the reference's
p99), lower c_traj for aligned strokes than for raw ones, every executed segment feasible, a
datafarm success wherever raw succeeds, and retimed strokes ending near v_grip at gripper events.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from datafarm.pipeline.generate import generate
from datafarm.reference import ReferenceModel

pytestmark = pytest.mark.slow


def _records(root: Path) -> list[dict]:
    return [json.loads(line) for line in (root / "meta" / "alignment.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(demo_bundle: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    torch.set_num_threads(1)
    _, model = demo_bundle
    root = tmp_path_factory.mktemp("modes")
    out = {}
    for mode in ("raw", "datafarm"):
        summary = generate(
            "plate", mode, n=1, seed=0, out=root / mode, images=False, max_attempts=3, model=str(model)
        )
        out[mode] = summary
    out["model"] = ReferenceModel.load(model)
    return out


def test_both_modes_succeed_and_write_an_alignment_record(runs: dict) -> None:
    raw, aligned = runs["raw"], runs["datafarm"]
    assert raw.successes == 1 and aligned.successes == 1
    for summary in (raw, aligned):
        (rec,) = _records(summary.root)
        assert rec["episode_index"] == 0 and rec["mode"] == summary.mode
        assert len(rec["endpoints"]) == 6  # grasp and place of three toys
        assert all("c_conf_chosen" in e for e in rec["endpoints"])
        assert rec["strokes"] and all("c_traj_final" in s for s in rec["strokes"])
        for seg in rec["segments"]:  # every executed segment passed the check as executed
            assert seg["feasible"] and seg["max_velocity_ratio"] <= 1.0 + 1e-6
            assert seg["max_acceleration_ratio"] <= 1.0 + 1e-6
            assert seg["min_scene_distance"] is None or seg["min_scene_distance"] >= 0.0  # None: far


def test_datafarm_endpoints_minimise_c_conf(runs: dict) -> None:
    p99 = runs["model"].percentiles["c_conf"]["p99"]
    (raw,) = _records(runs["raw"].root)
    (aligned,) = _records(runs["datafarm"].root)
    assert all(e["rank_chosen"] == 0 for e in aligned["endpoints"] if e["label"].startswith("grasp"))
    share = {name: np.mean([e["c_conf_chosen"] > p99 for e in r["endpoints"]]) for name, r in
             (("raw", raw), ("datafarm", aligned))}  # fmt: skip
    assert share["datafarm"] <= share["raw"] and share["datafarm"] <= 1 / 6  # seed 0 measured: 0 of 6
    # Every aligned endpoint was slid along its self-motion manifold first, and is no worse than
    # the best candidate the IK gave on its side.
    for e in aligned["endpoints"]:
        assert e["refined"] and not any(x.get("refined") for x in raw["endpoints"])
        assert e["c_conf_chosen"] <= min(v for v in e["c_conf_unrefined"] if v is not None) + 1e-9
    mean_c = {name: np.mean([e["c_conf_chosen"] for e in r["endpoints"]]) for name, r in
              (("raw", raw), ("datafarm", aligned))}  # fmt: skip
    assert mean_c["datafarm"] < mean_c["raw"]


def test_aligned_strokes_score_lower_c_traj_than_raw(runs: dict) -> None:
    (raw,) = _records(runs["raw"].root)
    (aligned,) = _records(runs["datafarm"].root)
    c_raw = np.median([s["c_traj_final"] for s in raw["strokes"]])
    c_aligned = np.median([s["c_traj_final"] for s in aligned["strokes"]])
    assert c_aligned < c_raw


def test_retimed_strokes_end_near_v_grip(runs: dict) -> None:
    (aligned,) = _records(runs["datafarm"].root)
    retimed = [s for s in aligned["strokes"] if s.get("retimed")]
    assert len(retimed) >= len(aligned["strokes"]) - 1  # at most one stroke kept its raw timing
    v_grip = runs["model"].v_grip
    inner = [s["v_end"] for s in retimed[:-1]] + [s["v_start"] for s in retimed[1:]]  # at gripper events
    assert abs(float(np.median(inner)) - v_grip) <= 0.05
