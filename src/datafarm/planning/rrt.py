"""Sampling-based fallback: RRT-Connect in joint space with batched sphere-model edge checks.

Used by `motion.plan_motion` when no trajectory-optimisation seed comes out feasible. The path
is shortcut, resampled to enough waypoints and smoothed by `trajopt.optimize_trajectory` with the
endpoints fixed.

Why hand-written instead of OMPL: `ompl` 2.0.1 from PyPI installs and its RRTConnect runs here,
but its state validity checker is a Python callback evaluated one state at a time, so each edge
costs one FK + sphere-distance call per interpolated state, and the nanobind bindings report
leaked objects at interpreter exit. Here an edge (or a whole CONNECT segment) is checked in
one batched call: every interpolated configuration along it goes through FK, sphere-vs-scene and
self distances together, and the longest valid prefix is taken at once.

Algorithm (Kuffner & LaValle's RRT-Connect): two trees, from the start and from the goal. Each
iteration samples a configuration uniformly inside the joint limits, EXTENDs the current tree
one step (at most `step_size` rad in any joint) toward it, then CONNECTs the other tree toward
the new node along the straight segment, as far as it is collision-free; then the trees swap.
A path is found when CONNECT reaches the new node. Shortcutting then tries random pairs of path
points and replaces what lies between them by a straight segment when that is collision-free.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import ConfigError
from datafarm.planning.feasibility import (
    AttachedObject,
    object_arm_distance_broad,
    object_centers,
    object_scene_distance,
    scene_distance_from_centers,
    self_distance_broad,
)
from datafarm.planning.geometry import Primitives
from datafarm.planning.trajopt import TrajOptConfig, TrajOptResult, optimize_trajectory
from datafarm.robot.kinematics import fk_links
from datafarm.robot.limits import LIMITS, JointLimits
from datafarm.robot.spheres import RobotSpheres, robot_spheres, spheres_in_base

Checker = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class RRTConfig:
    """Settings of `rrt_connect` and its post-processing.

    max_iterations, time_limit: search budget (iterations, seconds).
    step_size: EXTEND step (rad, max over joints). edge_resolution: spacing (rad, max over joints)
    of the configurations checked along an edge. margin: clearance (m) every checked
    configuration keeps (the final check uses 0; the margin covers motion between edge samples).
    shortcut_attempts: random shortcut tries. waypoint_spacing: max joint change (rad) between
    the waypoints handed to smoothing (at least the trajopt config's num_waypoints).
    smoothing_iterations: Adam iterations of the smoothing pass. seed: sampler seed.
    """

    max_iterations: int = 3000
    time_limit: float = 30.0
    step_size: float = 0.4
    edge_resolution: float = 0.02
    margin: float = 0.015
    shortcut_attempts: int = 60
    waypoint_spacing: float = 0.1
    smoothing_iterations: int = 80
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or not self.time_limit > 0:
            raise ConfigError(
                f"RRTConfig: need max_iterations >= 1, time_limit > 0; got {self.max_iterations}, "
                f"{self.time_limit}"
            )
        for name in ("step_size", "edge_resolution", "waypoint_spacing"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RRTConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.margin < 0 or self.shortcut_attempts < 0 or self.smoothing_iterations < 0:
            raise ConfigError("RRTConfig: margin, shortcut_attempts and smoothing_iterations must be >= 0")


# ---------------------------------------------------------------- collision checks of configurations


def clearance(
    q: np.ndarray,
    prims: Primitives,
    attached: AttachedObject | None = None,
    ends: tuple[Tensor, Tensor] | None = None,
    spheres: RobotSpheres | None = None,
    horizon: float = 0.05,
) -> np.ndarray:
    """Smallest signed distance (m) of each configuration q (N, 7) to the scene, itself and the held object.

    Self distances above `horizon` are not resolved (reported as at least `horizon`).
    """
    sph = spheres or robot_spheres()
    with torch.no_grad():
        qt = torch.as_tensor(q, dtype=torch.float64)
        T_base_link = fk_links(qt)  # (N, 9, 4, 4)
        centers = spheres_in_base(T_base_link, sph)  # (N, S, 3)
        out = torch.full((len(q),), horizon, dtype=torch.float64)
        if prims.num:
            out = torch.minimum(out, scene_distance_from_centers(centers, sph, prims).flatten(1).amin(dim=1))
        d_self, n_self, _ = self_distance_broad(centers, sph, horizon)
        out = out.scatter_reduce(0, n_self, d_self, "amin")
        if attached is not None:
            assert ends is not None
            c = object_centers(T_base_link, attached)
            d_arm, n_arm, _, _ = object_arm_distance_broad(c, centers, attached, sph, horizon)
            out = out.scatter_reduce(0, n_arm, d_arm, "amin")
            if prims.num:
                d = object_scene_distance(c, attached, prims, *ends).flatten(1)
                out = torch.minimum(out, d.amin(dim=1))
    return out.numpy()


def make_checker(
    q_start: np.ndarray,
    q_goal: np.ndarray,
    prims: Primitives,
    attached: AttachedObject | None = None,
    margin: float = 0.015,
    limits: JointLimits = LIMITS,
) -> Checker:
    """Batched validity: configurations (N, 7) -> (N,) bool (inside the limits, clearance >= margin)."""
    p = prims.to(dtype=torch.float64)
    ends = None
    if attached is not None:
        c = object_centers(
            fk_links(torch.as_tensor(np.stack([q_start, q_goal]), dtype=torch.float64)), attached
        )
        ends = (c[0, 0], c[1, 0])

    def valid(q: np.ndarray) -> np.ndarray:
        inside = ((q >= limits.q_min) & (q <= limits.q_max)).all(axis=1)
        ok = np.zeros(len(q), dtype=bool)
        if inside.any():
            ok[inside] = clearance(q[inside], p, attached, ends) >= margin
        return ok

    return valid


def edge_points(a: np.ndarray, b: np.ndarray, resolution: float) -> np.ndarray:
    """Configurations along the straight segment a -> b (7,), b included, a excluded: (k, 7)."""
    k = max(1, math.ceil(float(np.abs(b - a).max()) / resolution))
    return a + (b - a) * (np.arange(1, k + 1) / k)[:, None]


def valid_prefix(a: np.ndarray, b: np.ndarray, check: Checker, resolution: float) -> np.ndarray | None:
    """The farthest checked configuration from a toward b before the first invalid one (None: none valid)."""
    pts = edge_points(a, b, resolution)
    ok = check(pts)
    if ok.all():
        return pts[-1]
    first_bad = int(np.argmin(ok))
    return pts[first_bad - 1] if first_bad > 0 else None


# ---------------------------------------------------------------- RRT-Connect


class _Tree:
    """A growing tree of configurations (owns its arrays, hence a class)."""

    def __init__(self, root: np.ndarray, capacity: int) -> None:
        self.nodes = np.zeros((capacity, 7))
        self.parent = np.full(capacity, -1)
        self.nodes[0] = root
        self.size = 1

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(np.abs(self.nodes[: self.size] - q).max(axis=1)))

    def add(self, q: np.ndarray, parent: int) -> int:
        if self.size == len(self.nodes):
            self.nodes = np.concatenate([self.nodes, np.zeros_like(self.nodes)])
            self.parent = np.concatenate([self.parent, np.full_like(self.parent, -1)])
        self.nodes[self.size], self.parent[self.size] = q, parent
        self.size += 1
        return self.size - 1

    def path_to_root(self, i: int) -> np.ndarray:
        out = []
        while i >= 0:
            out.append(self.nodes[i])
            i = int(self.parent[i])
        return np.array(out)


def _steer(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    gap = float(np.abs(b - a).max())
    return b if gap <= step else a + (b - a) * (step / gap)


def _connect(tree: _Tree, target: np.ndarray, check: Checker, cfg: RRTConfig) -> bool:
    """Grow `tree` straight toward target as far as valid; True when it reaches target."""
    i = tree.nearest(target)
    reach = valid_prefix(tree.nodes[i], target, check, cfg.edge_resolution)
    if reach is None:
        return False
    tree.add(reach, i)
    return bool(np.array_equal(reach, target))


def rrt_connect(
    q_start: np.ndarray, q_goal: np.ndarray, check: Checker, config: RRTConfig | None = None
) -> np.ndarray | None:
    """A collision-free piecewise-linear joint path (m, 7) from q_start to q_goal, or None."""
    cfg = config or RRTConfig()
    rng = np.random.default_rng(cfg.seed)
    if not check(np.stack([q_start, q_goal])).all():
        return None
    if check(edge_points(q_start, q_goal, cfg.edge_resolution)).all():
        return np.stack([q_start, q_goal])
    trees = (_Tree(q_start, 1024), _Tree(q_goal, 1024))
    deadline = time.perf_counter() + cfg.time_limit
    for it in range(cfg.max_iterations):
        if time.perf_counter() > deadline:
            return None
        grow, other = trees if it % 2 == 0 else trees[::-1]
        q_rand = rng.uniform(LIMITS.q_min, LIMITS.q_max)
        i = grow.nearest(q_rand)
        q_new = _steer(grow.nodes[i], q_rand, cfg.step_size)
        if not check(edge_points(grow.nodes[i], q_new, cfg.edge_resolution)).all():
            continue
        grow.add(q_new, i)
        if _connect(other, q_new, check, cfg):  # both trees now end in q_new
            a, b = (tree.path_to_root(tree.size - 1) for tree in trees)
            return np.concatenate([a[::-1], b[1:]])
    return None


def shortcut(path: np.ndarray, check: Checker, config: RRTConfig | None = None) -> np.ndarray:
    """Random shortcutting of a path (m, 7): straight segments between random pairs of points when valid."""
    cfg = config or RRTConfig()
    rng = np.random.default_rng(cfg.seed + 1)
    path = path.copy()
    for _ in range(cfg.shortcut_attempts):
        if len(path) <= 2:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i < 2:
            continue
        if check(edge_points(path[i], path[j], cfg.edge_resolution)).all():
            path = np.concatenate([path[: i + 1], path[j:]])
    return path


def resample_path(path: np.ndarray, n: int) -> np.ndarray:
    """n configurations evenly spaced in joint-space arc length along a path (m, 7): (n, 7)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(s, arc, path[:, j]) for j in range(7)], axis=1)


def _quintic_respaced(path: np.ndarray, n: int) -> np.ndarray:
    """n points along the path (m, 7) spaced by a rest-to-rest quintic in arc length: (n, 7)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    u = np.linspace(0.0, 1.0, n)
    s = (10 * u**3 - 15 * u**4 + 6 * u**5) * arc[-1]
    return np.stack([np.interp(s, arc, path[:, j]) for j in range(7)], axis=1)


def rrt_motion(
    q_start: Tensor,
    q_goal: Tensor,
    prims: Primitives,
    trajopt_config: TrajOptConfig,
    config: RRTConfig | None = None,
    **trajopt_kwargs: object,
) -> TrajOptResult | None:
    """RRT-Connect, shortcutting, resampling and trajopt smoothing (endpoints fixed); None if RRT fails.

    The path is resampled so that no joint moves more than `waypoint_spacing` between waypoints
    (at least `trajopt_config.num_waypoints`), spaced by a rest-to-rest quintic in arc length.
    The smoothed trajectory is returned when feasible; otherwise the resampled path itself.
    """
    cfg = config or RRTConfig()
    start = time.perf_counter()
    q0 = torch.as_tensor(q_start).detach().cpu().double().numpy()
    q1 = torch.as_tensor(q_goal).detach().cpu().double().numpy()
    attached = trajopt_kwargs.get("attached")
    check = make_checker(
        q0, q1, prims, attached if isinstance(attached, AttachedObject) else None, cfg.margin
    )
    path = rrt_connect(q0, q1, check, cfg)
    if path is None:
        return None
    path = shortcut(path, check, cfg)
    length = float(np.abs(np.diff(path, axis=0)).sum(axis=0).max())
    n = max(trajopt_config.num_waypoints, math.ceil(1.5 * length / cfg.waypoint_spacing) + 1)
    seed = torch.as_tensor(_quintic_respaced(path, n))[None]  # (1, n, 7)
    smooth_cfg = dataclasses.replace(trajopt_config, iterations=cfg.smoothing_iterations)
    result = optimize_trajectory(q_start, q_goal, prims, smooth_cfg, seeds=seed, **trajopt_kwargs)  # type: ignore[arg-type]
    if not result.success:
        raw = optimize_trajectory(
            q_start,
            q_goal,
            prims,
            dataclasses.replace(smooth_cfg, iterations=0),
            seeds=seed,
            **trajopt_kwargs,  # type: ignore[arg-type]
        )
        result = raw if raw.success else result
    return dataclasses.replace(result, method="rrt", seconds=time.perf_counter() - start)
