"""Motion planning of one segment: trajectory optimisation, with RRT-Connect as the fallback.

`plan_motion` runs `trajopt.optimize_trajectory` (straight-line, via-point and random seeds) and,
when no optimised seed comes out feasible, `rrt.rrt_motion` (RRT-Connect, shortcutting and
smoothing by `trajopt.optimize_trajectory` seeded with the path). It lives above both modules,
so that `rrt` builds on `trajopt` and nothing imports back.
"""

from __future__ import annotations

import dataclasses
import time

from torch import Tensor

from datafarm.planning.feasibility import AttachedObject
from datafarm.planning.geometry import Primitives
from datafarm.planning.rrt import RRTConfig, rrt_motion
from datafarm.planning.trajopt import ExtraCost, TrajOptConfig, TrajOptResult, optimize_trajectory


def plan_motion(
    q_start: Tensor,
    q_goal: Tensor,
    prims: Primitives,
    config: TrajOptConfig | None = None,
    *,
    attached: AttachedObject | None = None,
    extra_cost: ExtraCost | None = None,
    extra_weight: float = 1.0,
    dt: float | None = None,
    rrt_config: RRTConfig | None = None,
    fallback: bool = True,
) -> TrajOptResult:
    """Trajectory optimisation, and RRT-Connect (then smoothing) when no seed comes out feasible.

    The fallback (`datafarm.planning.rrt.rrt_motion`): RRT-Connect in joint space with
    sphere-model collision checks, shortcutting, resampling to enough waypoints, and
    `optimize_trajectory` seeded with that path (endpoints fixed). If smoothing breaks
    feasibility, the resampled path itself is returned when it passes the check. `success` says
    whether the returned path is feasible; a caller that needs a motion raises `PlanningError`
    on False.
    """
    start = time.perf_counter()
    kwargs = {"attached": attached, "extra_cost": extra_cost, "extra_weight": extra_weight, "dt": dt}
    first = optimize_trajectory(q_start, q_goal, prims, config, **kwargs)  # type: ignore[arg-type]
    if first.success or not fallback:
        return dataclasses.replace(first, seconds=time.perf_counter() - start)
    rcfg = rrt_config if rrt_config is not None else RRTConfig()
    smoothed = rrt_motion(q_start, q_goal, prims, config or TrajOptConfig(), rcfg, **kwargs)
    best = smoothed if smoothed is not None and smoothed.success else first
    return dataclasses.replace(best, seconds=time.perf_counter() - start)
