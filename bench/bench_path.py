"""Benchmark: path optimisation (C_plan + lambda_path c_traj) against raw trajectory optimisation.

The problems: tabletop transits between IK solutions (nearest the reset posture) of TCP points
over the table, two in free space above the table half-space and two around a box obstacle
(--quick: the first free-space and the first box problem). Both optimisers run on the same
problems in the same run with the same settings (`TrajOptConfig` defaults: 32 waypoints at
dt = 0.2 s, 6 seeds, 120 iterations; --quick: 40 iterations), through `plan_motion` (RRT
fallback included):

1. seconds per segment of `optimize_path` (lambda_path = 25,000) over those of the raw
   optimisation (`path_over_raw_time`), and the added milliseconds per iteration; the cost of
   building the cached preprocessing operator once; one c_traj evaluation (forward + backward,
   B = 6) through the cached operator against resampling inside `c_traj` every time;
2. c_traj (at the optimiser's fixed times) of the straight-line seed, the raw result and the
   path-optimised result, and after the planner's raw timing (`timing.time_scale`, what the
   raw pipeline would execute before retiming);
3. the scale check: median weighted terms of both results (acceleration, jerk, lambda_path
   c_traj; collisions and limits summed) and how many results pass the planner's feasibility
   check, untimed (`success`) and after raw timing.

The cost: ``--model PATH`` loads a `ReferenceModel` bundle; without it /tmp/fitwork/model300 if
it exists, else a tiny model trained here (bench_retime's `tiny_cost`: 20 steps on 40 synthetic
episodes), so c_traj figures are only indicative then. Torch uses 1 intra-op thread.

    .venv/bin/python -m bench.bench_path [--quick] [--model PATH]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from datafarm.align.path import PathConfig, optimize_path, path_cost
from datafarm.planning.feasibility import check_trajectory
from datafarm.planning.geometry import Primitives, make_primitives, table_halfspace
from datafarm.planning.motion import plan_motion
from datafarm.planning.timing import TimingConfig, time_scale
from datafarm.planning.trajopt import TrajOptConfig, TrajOptResult, quintic
from datafarm.robot import HOME, fk, ik
from datafarm.robot.spheres import robot_spheres

DEFAULT_MODEL = Path("/tmp/fitwork/model300")
PLAN_TERMS = ("scene", "self", "object", "position", "velocity", "acceleration")
# (start TCP point, goal TCP point, box obstacle or None), metres in the base frame.
PROBLEMS: tuple[tuple[list[float], list[float], bool], ...] = (
    ([0.5, 0.3, 0.15], [0.45, -0.3, 0.25], False),
    ([0.5, 0.3, 0.15], [0.5, -0.3, 0.15], True),
    ([0.6, 0.0, 0.1], [0.35, 0.35, 0.3], False),
    ([0.45, -0.35, 0.12], [0.55, 0.3, 0.18], True),
)


def load_model(model_path: str | None) -> tuple[Any, str]:
    """The cost model and where it came from: --model, else /tmp/fitwork/model300, else a tiny one."""
    from datafarm.reference.bundle import ReferenceModel

    if model_path:
        return ReferenceModel.load(model_path), model_path
    if DEFAULT_MODEL.exists():
        return ReferenceModel.load(DEFAULT_MODEL), str(DEFAULT_MODEL)
    from bench.bench_retime import tiny_cost

    return tiny_cost(), "tiny (20 training steps)"


def _ik_near(p: list[float], ref: Tensor) -> Tensor:
    T = fk(ref).clone()
    T[:3, 3] = torch.tensor(p, dtype=torch.float64)
    q, ok = ik(T[None], 12)
    q = q[0][ok[0]]
    return q[torch.argmin(torch.linalg.vector_norm(q - ref, dim=1))]


def problems(quick: bool) -> list[tuple[Tensor, Tensor, Primitives]]:
    """(q_start (7,), q_goal (7,), scene) per problem."""
    home = torch.tensor(np.asarray(HOME))
    T_box = torch.eye(4, dtype=torch.float64)
    T_box[:3, 3] = torch.tensor([0.58, 0.0, 0.15], dtype=torch.float64)
    box = [(T_box, torch.tensor([0.05, 0.05, 0.15]))]
    out = []
    for a, b, with_box in PROBLEMS[:2] if quick else PROBLEMS:
        scene = make_primitives(boxes=box if with_box else None, halfspaces=[table_halfspace()])
        out.append((_ik_near(a, home), _ik_near(b, home), scene))
    return out


@torch.no_grad()
def c_traj_of(model: Any, t: np.ndarray | Tensor, q: np.ndarray | Tensor) -> float:
    q_t, t_t = torch.tensor(np.array(q, dtype=np.float64)), torch.tensor(np.array(t, dtype=np.float64))
    return float(model.c_traj(q_t[None], t_t[None])[0])


def timed(fn: Callable[[], TrajOptResult], reps: int) -> tuple[TrajOptResult, float]:
    """The result of fn and its smallest wall time (s) over `reps` calls (the machine is shared)."""
    best, result = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    assert result is not None
    return result, best


def timed_check(result: TrajOptResult, scene: Primitives, model: Any) -> tuple[bool, float]:
    """Feasibility and c_traj after the planner's raw timing (what plan_segment checks)."""
    tr = time_scale(result.q.numpy(), TimingConfig())
    return bool(check_trajectory(tr.q, tr.t, scene).feasible), c_traj_of(model, tr.t, tr.q)


def eval_overhead(model: Any, cfg: TrajOptConfig, reps: int = 20) -> dict[str, float]:
    """ms to build the operator, and ms per c_traj forward + backward (B = 6) cached vs resampled."""
    t0 = time.perf_counter()
    cost = path_cost(model, cfg.num_waypoints, cfg.dt, cfg.torch_dtype)
    build = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    q = torch.tensor(HOME + rng.normal(0.0, 0.3, (6, cfg.num_waypoints, 7)), dtype=cfg.torch_dtype)
    q.requires_grad_()
    t = cfg.dt * torch.arange(cfg.num_waypoints, dtype=cfg.torch_dtype).expand(6, -1)
    out = {"operator_build_ms": 1e3 * build}
    for name, fn in (("cached", cost), ("resampled", model.c_traj)):
        fn(q, t).sum().backward()  # warm-up
        t0 = time.perf_counter()
        for _ in range(reps):
            fn(q, t).sum().backward()
        out[f"c_traj_eval_ms_{name}"] = 1e3 * (time.perf_counter() - t0) / reps
    out["cached_over_resampled_eval_time"] = out["c_traj_eval_ms_cached"] / out["c_traj_eval_ms_resampled"]
    return out


def straight_c_traj(model: Any, q0: Tensor, q1: Tensor, cfg: TrajOptConfig) -> float:
    s = quintic(cfg.num_waypoints)[:, None]
    return c_traj_of(model, cfg.dt * torch.arange(cfg.num_waypoints), q0 + s * (q1 - q0))


def term_medians(results: list[TrajOptResult], prefix: str) -> dict[str, float]:
    out = {
        f"{prefix}_term_acc_median": float(np.median([r.terms["acc"] for r in results])),
        f"{prefix}_term_jerk_median": float(np.median([r.terms["jerk"] for r in results])),
        f"{prefix}_terms_collision_limits_max": float(
            max(sum(r.terms[k] for k in PLAN_TERMS) for r in results)
        ),
    }
    if "extra" in results[0].terms:
        out[f"{prefix}_term_lambda_c_traj_median"] = float(np.median([r.terms["extra"] for r in results]))
    return out


def compare(model: Any, cfg: TrajOptConfig, quick: bool) -> dict[str, float]:
    """Raw vs path optimisation on every problem: time, c_traj, terms, feasibility."""
    reps = 1 if quick else 2
    probs = problems(quick)
    plan_motion(*probs[0], cfg)  # warm-up (IK of the via-point seeds, allocator)
    raw, aligned, t_raw, t_al, c_seed, timed_raw, timed_al = [], [], [], [], [], [], []
    for q0, q1, scene in probs:
        r, tr = timed(partial(plan_motion, q0, q1, scene, cfg), reps)
        a, ta = timed(partial(optimize_path, q0, q1, scene, model, trajopt=cfg), reps)
        raw.append(r)
        aligned.append(a)
        t_raw.append(tr)
        t_al.append(ta)
        c_seed.append(straight_c_traj(model, q0, q1, cfg))
        timed_raw.append(timed_check(r, scene, model))
        timed_al.append(timed_check(a, scene, model))
    c_raw = [c_traj_of(model, r.t, r.q) for r in raw]
    c_al = [c_traj_of(model, a.t, a.q) for a in aligned]
    return {
        "problems": float(len(probs)),
        "s_per_segment_raw": float(np.mean(t_raw)),
        "s_per_segment_path": float(np.mean(t_al)),
        "path_over_raw_time": float(np.sum(t_al) / np.sum(t_raw)),
        "added_ms_per_iteration": 1e3 * float(np.mean(np.array(t_al) - np.array(t_raw))) / cfg.iterations,
        "c_traj_straight_seed_median": float(np.median(c_seed)),
        "c_traj_raw_median": float(np.median(c_raw)),
        "c_traj_path_median": float(np.median(c_al)),
        "c_traj_path_over_raw_median": float(np.median(np.array(c_al) / np.array(c_raw))),
        "c_traj_path_lower_share": float(np.mean(np.array(c_al) < np.array(c_raw))),
        "c_traj_raw_timed_median": float(np.median([c for _, c in timed_raw])),
        "c_traj_path_timed_median": float(np.median([c for _, c in timed_al])),
        "feasible_raw": float(sum(r.success for r in raw)),
        "feasible_path": float(sum(a.success for a in aligned)),
        "feasible_raw_timed": float(sum(ok for ok, _ in timed_raw)),
        "feasible_path_timed": float(sum(ok for ok, _ in timed_al)),
        "rrt_fallbacks_path": float(sum(a.method == "rrt" for a in aligned)),
        **term_medians(raw, "raw"),
        **term_medians(aligned, "path"),
    }


def run(quick: bool = False, model_path: str | None = None) -> dict[str, float]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        robot_spheres()  # generated once per process; not part of any timing
        model, source = load_model(model_path)
        print(f"model: {source}")
        cfg = TrajOptConfig(iterations=40 if quick else 120)
        figures = {"iterations": float(cfg.iterations), "lambda_path": PathConfig().lambda_path}
        percentiles = getattr(model, "percentiles", {}).get("c_traj", {})
        figures.update({f"c_traj_reference_{k}": float(v) for k, v in percentiles.items()})
        figures.update(eval_overhead(model, cfg))
        figures.update(compare(model, cfg, quick))
    finally:
        torch.set_num_threads(threads)
    for name, value in figures.items():
        print(f"{name:>40}: {value:,.4f}")
    return figures


if __name__ == "__main__":
    path_arg = sys.argv[sys.argv.index("--model") + 1] if "--model" in sys.argv else None
    run(quick="--quick" in sys.argv, model_path=path_arg)
