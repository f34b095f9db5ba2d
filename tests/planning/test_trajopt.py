"""Trajectory optimisation: straight in free space, avoids a box, extra cost hook, fixed endpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.planning.feasibility import check_trajectory
from datafarm.planning.geometry import make_primitives, table_halfspace
from datafarm.planning.trajopt import (
    TrajOptConfig,
    default_seeds,
    make_problem,
    optimize_trajectory,
    smoothness,
    total_cost,
    with_endpoints,
)
from datafarm.robot import HOME, fk, ik

FAST = TrajOptConfig(num_seeds=3, iterations=80)
TABLE = make_primitives(halfspaces=[table_halfspace()])


def ik_near(p: list[float], ref: torch.Tensor) -> torch.Tensor:
    """The IK solution nearest `ref` for the TCP at p with HOME's orientation."""
    T = fk(ref).clone()
    T[:3, 3] = torch.tensor(p, dtype=torch.float64)
    q, ok = ik(T[None], 12)
    q = q[0][ok[0]]
    return q[torch.argmin(torch.linalg.vector_norm(q - ref, dim=1))]


@pytest.fixture(scope="module")
def ends() -> tuple[torch.Tensor, torch.Tensor]:
    home = torch.tensor(np.asarray(HOME))
    return ik_near([0.5, 0.3, 0.15], home), ik_near([0.5, -0.3, 0.15], home)


def box_scene(center: list[float], half: list[float]):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor(center, dtype=torch.float64)
    return make_primitives(
        boxes=[(T, torch.tensor(half, dtype=torch.float64))], halfspaces=[table_halfspace()]
    )


def test_free_space_stays_straight_and_smooth(ends) -> None:
    qa, qb = ends
    r = optimize_trajectory(qa, qb, TABLE, FAST)
    assert r.success and r.method == "trajopt"
    assert torch.equal(r.q[0], qa) and torch.equal(r.q[-1], qb)  # exactly, not approximately
    line = default_seeds(qa, qb, FAST)[0]
    assert float((r.q - line).abs().max()) < 0.15  # straight-ish in joint space
    p = make_problem(qa, qb, TABLE, FAST)
    assert r.cost <= float(total_cost(line[None].float(), p)[0])  # no worse than the quintic line
    # smooth: no waypoint-to-waypoint jumps, and it starts and stops gently
    steps = torch.linalg.vector_norm(torch.diff(r.q, dim=0), dim=1)
    assert steps[0] < 0.3 * steps.max() and steps[-1] < 0.3 * steps.max()
    assert torch.allclose(r.t, torch.arange(32, dtype=torch.float64) * 0.2)


def test_box_between_start_and_goal_is_avoided(ends) -> None:
    qa, qb = ends
    scene = box_scene([0.58, 0.0, 0.15], [0.05, 0.05, 0.15])
    straight = default_seeds(qa, qb, FAST)[0]
    t = torch.arange(32, dtype=torch.float64) * 0.2
    seed_report = check_trajectory(straight, t, scene, check_derivatives=False)
    assert seed_report.violation is not None and seed_report.violation.kind == "scene_collision"
    assert seed_report.min_scene_distance < -0.02
    r = optimize_trajectory(qa, qb, scene, FAST)
    assert r.success and r.report.feasible and r.report.min_scene_distance > 0
    assert torch.equal(r.q[0], qa) and torch.equal(r.q[-1], qb)
    assert r.terms["scene"] < r.terms["acc"]  # the hinge is (nearly) inactive at the optimum


def test_extra_cost_pulls_and_gradients_flow(ends) -> None:
    qa, qb = ends
    n, mid, target = FAST.num_waypoints, FAST.num_waypoints // 2, 0.6
    seen: dict[str, torch.Tensor] = {}

    def pull(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.setdefault("t", t)  # the first call: the optimisation batch
        return (q[:, mid, 0] - target).square()  # (B,)

    one = TrajOptConfig(num_seeds=1, iterations=60)
    base = optimize_trajectory(qa, qb, TABLE, one)
    pulled = optimize_trajectory(qa, qb, TABLE, one, extra_cost=pull, extra_weight=1e6)
    assert pulled.success and "extra" in pulled.terms
    assert float(pulled.q[mid, 0]) > float(base.q[mid, 0]) + 0.2  # pulled toward the target (0.6)
    assert torch.equal(pulled.q[0], qa) and torch.equal(pulled.q[-1], qb)
    assert seen["t"].shape == (1, n) and torch.allclose(
        seen["t"][0], torch.arange(n, dtype=torch.float32) * 0.2
    )
    # gradient of the extra term arrives at the interior waypoints, analytically 2 w (q - target)
    p_with = make_problem(qa, qb, TABLE, FAST, extra_cost=pull, extra_weight=3.0, dt=0.2)
    p_without = make_problem(qa, qb, TABLE, FAST, dt=0.2)
    interior = default_seeds(qa, qb, FAST)[:1, 1:-1].float().requires_grad_(True)
    g = [torch.autograd.grad(total_cost(with_endpoints(interior, p.q_start, p.q_goal), p).sum(), interior)[0]
         for p in (p_with, p_without)]  # fmt: skip
    diff = g[0] - g[1]
    expected = torch.zeros_like(diff)
    expected[0, mid - 1, 0] = 2 * 3.0 * (interior[0, mid - 1, 0].detach() - target)
    assert torch.allclose(diff, expected, atol=1e-3)


def test_custom_seeds_get_the_exact_endpoints(ends) -> None:
    qa, qb = ends
    seeds = default_seeds(qa, qb, FAST)[:2, ::2] + 0.05  # 16 waypoints, endpoints off
    r = optimize_trajectory(qa, qb, TABLE, FAST, seeds=seeds)
    assert r.q.shape == (16, 7) and r.costs.shape == (2,)
    assert torch.equal(r.q[0], qa) and torch.equal(r.q[-1], qb)


def test_smoothness_of_a_quintic() -> None:
    n = 201
    u = torch.linspace(0, 1, n, dtype=torch.float64)
    s = (10 * u**3 - 15 * u**4 + 6 * u**5)[None, :, None] * torch.ones(1, 1, 7, dtype=torch.float64)
    s_acc, s_jerk = smoothness(s)
    assert float(s_acc[0]) == pytest.approx(7 * 120 / 7, rel=0.02)  # 7 joints x integral s''^2 = 120/7
    assert float(s_jerk[0]) == pytest.approx(7 * 720, rel=0.05)


def test_config_and_input_validation(ends) -> None:
    qa, qb = ends
    with pytest.raises(ConfigError, match="num_waypoints"):
        TrajOptConfig(num_waypoints=2)
    with pytest.raises(ConfigError, match="weights"):
        TrajOptConfig(w_scene=-1.0)
    with pytest.raises(InputError, match="q_goal"):
        optimize_trajectory(qa, qb[:6], TABLE, FAST)
    with pytest.raises(InputError, match="extra_cost"):
        optimize_trajectory(
            qa, qb, TABLE, TrajOptConfig(num_seeds=1, iterations=1), extra_cost=lambda q, t: q.sum()
        )
