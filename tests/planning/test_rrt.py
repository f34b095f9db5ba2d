"""RRT-Connect fallback: tree search on a joint-space maze, shortcutting, and the tall-wall case."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from datafarm.errors import ConfigError
from datafarm.planning.geometry import make_primitives, table_halfspace
from datafarm.planning.motion import plan_motion
from datafarm.planning.rrt import (
    RRTConfig,
    edge_points,
    make_checker,
    resample_path,
    rrt_connect,
    shortcut,
)
from datafarm.planning.trajopt import TrajOptConfig, optimize_trajectory
from datafarm.robot import HOME, fk, ik

HOME_NP = np.asarray(HOME)


def wall_checker(q: np.ndarray) -> np.ndarray:
    """A wall in joint space: |q1| < 0.1 is blocked unless q2 > 0.8 (a gap high up)."""
    return (np.abs(q[:, 0]) >= 0.1) | (q[:, 1] > 0.8)


def test_rrt_connect_through_a_joint_space_gap() -> None:
    a, b = HOME_NP.copy(), HOME_NP.copy()
    a[0], b[0] = -0.5, 0.5
    cfg = RRTConfig(seed=3)
    path = rrt_connect(a, b, wall_checker, cfg)
    assert path is not None
    assert np.array_equal(path[0], a) and np.array_equal(path[-1], b)
    dense = np.concatenate([edge_points(p, r, cfg.edge_resolution) for p, r in itertools.pairwise(path)])
    assert wall_checker(dense).all()  # every edge is collision-free at the checked resolution
    assert (path[:, 1] > 0.8).any()  # it went through the gap
    short = shortcut(path, wall_checker, cfg)
    assert len(short) <= len(path) and np.array_equal(short[[0, -1]], path[[0, -1]])
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()  # noqa: E731
    assert length(short) <= length(path) + 1e-9


def test_straight_when_free_and_none_when_blocked() -> None:
    a, b = HOME_NP.copy(), HOME_NP + 0.3
    path = rrt_connect(a, b, lambda q: np.ones(len(q), dtype=bool))
    assert path is not None and len(path) == 2
    assert rrt_connect(a, b, lambda q: q[:, 0] < 0.1, RRTConfig(max_iterations=50)) is None  # goal invalid


def test_edge_points_and_resampling() -> None:
    a, b = np.zeros(7), np.full(7, 0.1)
    pts = edge_points(a, b, 0.02)
    assert len(pts) == 5 and np.allclose(pts[-1], b)
    path = np.stack([a, b, 3 * b])  # collinear: chords equal arc lengths
    res = resample_path(path, 11)
    assert np.allclose(res[[0, -1]], path[[0, -1]])
    gaps = np.linalg.norm(np.diff(res, axis=0), axis=1)
    assert np.allclose(gaps, gaps[0])


def test_sphere_checker_sees_the_scene() -> None:
    T = torch.eye(4, dtype=torch.float64)
    p_tcp = fk(torch.tensor(HOME_NP))[:3, 3]
    T[:3, 3] = p_tcp
    scene = make_primitives(boxes=[(T, torch.tensor([0.05, 0.05, 0.05]))], halfspaces=[table_halfspace()])
    free = HOME_NP.copy()
    free[0] = 1.0
    check = make_checker(free, free, scene)
    assert check(np.stack([free, HOME_NP])).tolist() == [True, False]
    out = HOME_NP.copy()
    out[3] = 0.5  # outside joint 4's range
    assert not check(out[None])[0]


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        RRTConfig(step_size=0.0)


def _ik_near(p: list[float], ref: torch.Tensor) -> torch.Tensor:
    T = fk(ref).clone()
    T[:3, 3] = torch.tensor(p, dtype=torch.float64)
    q, ok = ik(T[None], 12)
    q = q[0][ok[0]]
    return q[torch.argmin(torch.linalg.vector_norm(q - ref, dim=1))]


@pytest.mark.slow
def test_tall_wall_needs_the_fallback() -> None:
    home = torch.tensor(HOME_NP)
    qa, qb = _ik_near([0.5, 0.3, 0.15], home), _ik_near([0.5, -0.3, 0.15], home)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.6, 0.0, 0.6], dtype=torch.float64)
    wall = make_primitives(boxes=[(T, torch.tensor([0.3, 0.02, 0.6]))], halfspaces=[table_halfspace()])
    # the straight-line seed alone, on a tiny budget, stays in the wall (with the full default
    # budget the covariant optimiser finds its way around this wall by itself)
    cfg = TrajOptConfig(num_seeds=1, iterations=2)
    straight = optimize_trajectory(qa, qb, wall, cfg)
    assert not straight.success and straight.report.violation.kind == "scene_collision"
    r = plan_motion(
        qa, qb, wall, cfg, rrt_config=RRTConfig(time_limit=600.0)
    )  # iteration-bound: deterministic
    assert r.success and r.method == "rrt" and r.report.min_scene_distance > 0
    assert torch.equal(r.q[0], qa) and torch.equal(r.q[-1], qb)
