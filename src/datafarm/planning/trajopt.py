"""Collision-aware trajectory optimisation over waypoints with fixed endpoints (cuRobo-style), batched.

A segment is n waypoints q_1..q_n at the fixed times t_i = (i - 1) dt, with q_1 = q_start and
q_n = q_goal held exactly. The interior waypoints q_2..q_{n-1} of B seeds at once minimise

    C_plan = w_acc S_acc + w_jerk S_jerk                       smoothness
           + w_scene C_scene + w_self C_self + w_object C_obj    collisions (hinge-squared)
           + w_position L_q + w_velocity L_v + w_acceleration L_a  joint limits
           + extra_weight * extra_cost(q, t)                   optional, e.g. lambda_path c_traj

- Smoothness is over normalised time u in [0, 1] (spacing 1 / (n - 1)), so it measures the
  path's shape independent of dt: S_acc = sum (D^2 q)^2 (n-1)^3 ~ integral |q''(u)|^2 du and
  S_jerk = sum (D^3 q)^2 (n-1)^5 ~ integral |q'''(u)|^2 du (D^k = k-th difference, summed over
  joints). The segment is at rest outside [t_1, t_n] (each end padded with three copies of
  itself), so the optimum starts and stops smoothly. A 1-rad rest-to-rest quintic has
  S_acc = 17.1, S_jerk = 720.
- Collisions: sum over spheres and primitives (or sphere pairs) of max(0, (margin - d) / margin)^2
  on the waypoints and `collision_substeps` linearly interpolated points per interval (averaged
  per interval, so the weight does not depend on the substep count). Robot vs scene, robot vs
  itself (exact pairs after a bounding-sphere broad phase, see `feasibility.self_distance_broad`),
  and a held object (`feasibility.AttachedObject`) vs the scene (its support ignored near the
  ends) and vs the arm.
- Limits: max(0, excess / scale)^2 summed, with scale = limit_margin for positions (kept
  `limit_margin` inside the Franka range) and the limit itself for velocity and acceleration at
  the given dt (finite differences, rest at both ends). Positions are also projected into the
  joint range after every step.

The weights follow cuRobo's magnitudes (acceleration 3000 vs jerk 10, bounds 5000, collision
10,000; ours are per-term normalised, see above), so that an added cost such as the paper's
lambda_path c_traj (lambda_path = 25,000) weighs against C_plan as it does against cuRobo's.

The extra cost receives the waypoints q (B, n, 7) and their times t (B, n) in the optimiser's
dtype and must return (B,). The sample times are fixed within a pass (t = dt * arange(n) for every
seed): a cost that resamples q at other rates may precompute its operator once (the paper's
affine preprocessing Jacobian) and reuse it for every iteration.

Seeds: a straight line in joint space with a rest-to-rest quintic progression; via-point seeds
that lift the TCP midpoint by `lift_heights` (IK candidates nearest the joint-space midpoint);
random joint-space bumps. The optimiser is Adam with cosine learning-rate decay for a fixed
number of iterations. Every optimised seed is checked by `feasibility.check_trajectory` (margin 0,
<= 0.01 rad joint steps); the result is the lowest-cost feasible one.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import ConfigError, InputError
from datafarm.planning.feasibility import (
    AttachedObject,
    FeasibilityReport,
    check_trajectory,
    object_arm_distance_broad,
    object_centers,
    object_scene_hinge_broad,
    scene_hinge_broad,
    self_distance_broad,
)
from datafarm.planning.geometry import Primitives
from datafarm.robot.ik import ik
from datafarm.robot.kinematics import check_joint_array, fk, fk_links
from datafarm.robot.limits import LIMITS, JointLimits
from datafarm.robot.spheres import RobotSpheres, robot_spheres, spheres_in_base

ExtraCost = Callable[[Tensor, Tensor], Tensor]
REST_PAD = 3  # rest copies of each endpoint in the finite differences (jerk needs 3)


@dataclass(frozen=True)
class TrajOptConfig:
    """Settings of `optimize_trajectory` (weights: see the module docstring).

    num_waypoints: n, endpoints included (cuRobo's trajopt horizon: 32).
    dt: the fixed time step (s) between waypoints (cuRobo's base trajopt dt: 0.2).
    num_seeds: B; the first is the straight line, then via-point lifts, then random bumps.
    iterations, lr, lr_final: Adam budget and learning rate (rad), cosine-decayed to lr_final.
    margin: collision activation distance (m) of the hinge terms (the check itself uses 0).
    limit_margin: positions are kept this far (rad) inside the joint limits.
    collision_substeps: interpolated collision samples per waypoint interval.
    lift_heights: TCP lifts (m) of the via-point seeds; perturb_scale: std (rad) of random bumps.
    check_derivatives: also check velocity/acceleration at dt when accepting a seed (off by
        default: the timing stage sets the speed, and the timed trajectory is checked again).
    dtype: "float32" or "float64" for the optimisation.
    """

    num_waypoints: int = 32
    dt: float = 0.2
    num_seeds: int = 6
    iterations: int = 120
    lr: float = 0.03
    lr_final: float = 0.003
    margin: float = 0.015
    limit_margin: float = 0.02
    collision_substeps: int = 1
    w_acc: float = 1000.0
    w_jerk: float = 10.0
    w_scene: float = 1e5
    w_self: float = 1e5
    w_object: float = 1e5
    w_position: float = 1e5
    w_velocity: float = 1e4
    w_acceleration: float = 1e4
    lift_heights: tuple[float, ...] = (0.15, 0.3)
    perturb_scale: float = 0.4
    seed: int = 0
    check_derivatives: bool = False
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.num_waypoints < 3:
            raise ConfigError(f"TrajOptConfig.num_waypoints must be >= 3, got {self.num_waypoints}")
        if self.num_seeds < 1 or self.iterations < 0:
            raise ConfigError(
                f"TrajOptConfig: num_seeds >= 1 and iterations >= 0, got {self.num_seeds}, {self.iterations}"
            )
        if not (self.dt > 0 and self.lr > 0 and 0 < self.lr_final <= self.lr):
            raise ConfigError(
                f"TrajOptConfig: need dt > 0, 0 < lr_final <= lr; got {self.dt}, {self.lr}, {self.lr_final}"
            )
        if not (self.margin > 0 and self.limit_margin >= 0 and self.collision_substeps >= 0):
            raise ConfigError("TrajOptConfig: margin must be > 0, limit_margin >= 0, collision_substeps >= 0")
        weights = [v for k, v in self.__dict__.items() if k.startswith("w_")]
        if any(not (w >= 0 and math.isfinite(w)) for w in weights):
            raise ConfigError(f"TrajOptConfig: weights must be finite and >= 0, got {weights}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"TrajOptConfig.dtype must be 'float32' or 'float64', got {self.dtype!r}")

    @property
    def torch_dtype(self) -> torch.dtype:
        return torch.float32 if self.dtype == "float32" else torch.float64


@dataclass(frozen=True, eq=False)
class Problem:
    """One segment's optimisation problem, in the optimiser's dtype and device.

    q_start, q_goal: (7,); prims: the scene; attached: the held object or None; ends: the held
    object's positions (3,) at q_start and q_goal (support gating); extra_cost, extra_weight: the
    added term; dt: time step; limits: joint limits (q_min, q_max, v_max, a_max as (7,) tensors).
    """

    q_start: Tensor
    q_goal: Tensor
    prims: Primitives
    config: TrajOptConfig
    spheres: RobotSpheres
    attached: AttachedObject | None = None
    ends: tuple[Tensor, Tensor] | None = None
    extra_cost: ExtraCost | None = None
    extra_weight: float = 1.0
    dt: float = 0.2
    limits: dict[str, Tensor] = field(default_factory=dict)


def make_problem(
    q_start: Tensor,
    q_goal: Tensor,
    prims: Primitives,
    config: TrajOptConfig | None = None,
    *,
    attached: AttachedObject | None = None,
    extra_cost: ExtraCost | None = None,
    extra_weight: float = 1.0,
    dt: float | None = None,
    limits: JointLimits = LIMITS,
    spheres: RobotSpheres | None = None,
) -> Problem:
    """Validate the inputs and cast everything to the optimiser's dtype and q_start's device."""
    cfg = config or TrajOptConfig()
    for name, q in (("q_start", q_start), ("q_goal", q_goal)):
        check_joint_array(torch.as_tensor(q), name)
        if torch.as_tensor(q).shape != (7,):
            raise InputError(f"{name}: expected shape (7,), got {tuple(torch.as_tensor(q).shape)}")
    dev = torch.as_tensor(q_start).device
    dtype = cfg.torch_dtype

    def cast(x: Tensor | np.ndarray) -> Tensor:
        return torch.as_tensor(np.array(x) if isinstance(x, np.ndarray) else x).to(dtype=dtype, device=dev)

    q0, q1 = cast(q_start), cast(q_goal)
    ends = None
    if attached is not None:
        c = object_centers(fk_links(torch.stack([q0, q1])), attached)  # (2, K, 3)
        ends = (c[0, 0].detach(), c[1, 0].detach())
    lim = {k: cast(getattr(limits, k)) for k in ("q_min", "q_max", "v_max", "a_max")}
    return Problem(
        q0, q1, prims.to(dtype=dtype, device=dev), cfg, spheres or robot_spheres(), attached, ends,
        extra_cost, float(extra_weight), float(cfg.dt if dt is None else dt), lim,
    )  # fmt: skip


# ---------------------------------------------------------------- cost terms


def with_endpoints(interior: Tensor, q_start: Tensor, q_goal: Tensor) -> Tensor:
    """Waypoints (B, n, 7) from interior (B, n - 2, 7) and the fixed endpoints (7,)."""
    B = interior.shape[0]
    return torch.cat([q_start.expand(B, 1, 7), interior, q_goal.expand(B, 1, 7)], dim=1)


def rest_padded(q: Tensor, pad: int = REST_PAD) -> Tensor:
    """q (B, n, 7) with `pad` copies of its first and last waypoint: (B, n + 2 pad, 7)."""
    return torch.cat([q[:, :1].expand(-1, pad, -1), q, q[:, -1:].expand(-1, pad, -1)], dim=1)


def smoothness(q: Tensor) -> tuple[Tensor, Tensor]:
    """(S_acc, S_jerk), each (B,): squared 2nd / 3rd differences in normalised time, rest at both ends."""
    N = q.shape[1] - 1
    d2 = torch.diff(rest_padded(q), n=2, dim=1)  # (B, n + 4, 7)
    d3 = torch.diff(d2, dim=1)
    return d2.square().sum(dim=(1, 2)) * N**3, d3.square().sum(dim=(1, 2)) * N**5


def limit_terms(q: Tensor, p: Problem) -> tuple[Tensor, Tensor, Tensor]:
    """Hinge-squared position, velocity and acceleration limit penalties, each (B,)."""
    lim, m = p.limits, p.config.limit_margin
    scale = max(m, 1e-3)
    over = torch.relu(q - (lim["q_max"] - m)) + torch.relu((lim["q_min"] + m) - q)  # (B, n, 7)
    v = torch.diff(rest_padded(q, 2), dim=1) / p.dt  # (B, n + 3, 7)
    a = torch.diff(v, dim=1) / p.dt
    L_q = (over / scale).square().sum(dim=(1, 2))
    L_v = torch.relu(v.abs() / lim["v_max"] - 1.0).square().sum(dim=(1, 2))
    L_a = torch.relu(a.abs() / lim["a_max"] - 1.0).square().sum(dim=(1, 2))
    return L_q, L_v, L_a


def densify(q: Tensor, substeps: int) -> Tensor:
    """q (B, n, 7) with `substeps` linearly interpolated points per interval: (B, (n-1)(substeps+1)+1, 7)."""
    if substeps == 0:
        return q
    w = torch.arange(substeps + 1, dtype=q.dtype, device=q.device) / (substeps + 1)  # (m,)
    seg = q[:, :-1, None, :] + w[None, None, :, None] * (q[:, 1:, None, :] - q[:, :-1, None, :])
    return torch.cat([seg.flatten(1, 2), q[:, -1:]], dim=1)


def collision_terms(q: Tensor, p: Problem) -> tuple[Tensor, Tensor, Tensor]:
    """(C_scene, C_self, C_obj), each (B,), on q and its collision substeps."""
    cfg = p.config
    qd = densify(q, cfg.collision_substeps)  # (B, M, 7)
    B, M, _ = qd.shape
    T_base_link = fk_links(qd)  # (B, M, 9, 4, 4)
    centers = spheres_in_base(T_base_link, p.spheres)  # (B, M, S, 3)
    per = 1.0 / (cfg.collision_substeps + 1)
    zero = q.new_zeros(B)
    c_scene = (
        scene_hinge_broad(centers.reshape(B * M, -1, 3), p.spheres, p.prims, cfg.margin).reshape(B, M).sum(1)
        if p.prims.num
        else zero
    )
    d_self, n_self, _ = self_distance_broad(centers.reshape(B * M, -1, 3), p.spheres, cfg.margin)  # (E,)
    pen = torch.relu((cfg.margin - d_self) / cfg.margin).square()
    c_self = q.new_zeros(B).index_add(0, torch.div(n_self, M, rounding_mode="floor"), pen)
    c_obj = zero
    if p.attached is not None:
        assert p.ends is not None
        c = object_centers(T_base_link, p.attached)  # (B, M, K, 3)
        d_arm, n_arm, _, _ = object_arm_distance_broad(
            c.reshape(B * M, -1, 3), centers.reshape(B * M, -1, 3), p.attached, p.spheres, cfg.margin
        )  # (E,)
        pen_obj = torch.relu((cfg.margin - d_arm) / cfg.margin).square()
        c_obj = q.new_zeros(B).index_add(0, torch.div(n_arm, M, rounding_mode="floor"), pen_obj)
        if p.prims.num:
            pen = object_scene_hinge_broad(
                c.reshape(B * M, *c.shape[2:]), p.attached, p.prims, p.ends, cfg.margin
            )
            c_obj = c_obj + pen.reshape(B, M).sum(1)
    return c_scene * per, c_self * per, c_obj * per


def waypoint_times(p: Problem, B: int) -> Tensor:
    """The fixed sample times (B, n) of a pass: dt * arange(n)."""
    n = p.config.num_waypoints
    return (torch.arange(n, dtype=p.q_start.dtype, device=p.q_start.device) * p.dt).expand(B, n)


def cost_terms(q: Tensor, p: Problem) -> dict[str, Tensor]:
    """Every weighted term of C_plan (and the extra cost) for waypoints q (B, n, 7): name -> (B,)."""
    cfg = p.config
    s_acc, s_jerk = smoothness(q)
    l_q, l_v, l_a = limit_terms(q, p)
    c_scene, c_self, c_obj = collision_terms(q, p)
    terms = {
        "acc": cfg.w_acc * s_acc,
        "jerk": cfg.w_jerk * s_jerk,
        "scene": cfg.w_scene * c_scene,
        "self": cfg.w_self * c_self,
        "object": cfg.w_object * c_obj,
        "position": cfg.w_position * l_q,
        "velocity": cfg.w_velocity * l_v,
        "acceleration": cfg.w_acceleration * l_a,
    }
    if p.extra_cost is not None:
        extra = p.extra_cost(q, waypoint_times(p, q.shape[0]))
        if extra.shape != (q.shape[0],):
            raise InputError(f"extra_cost must return shape ({q.shape[0]},), got {tuple(extra.shape)}")
        terms["extra"] = p.extra_weight * extra
    return terms


def total_cost(q: Tensor, p: Problem) -> Tensor:
    """C_plan (+ the extra cost) of waypoints q (B, n, 7): (B,)."""
    return torch.stack(list(cost_terms(q, p).values())).sum(dim=0)


# ---------------------------------------------------------------- seeds


def quintic(n: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """Rest-to-rest progression s(u) = 10u^3 - 15u^4 + 6u^5 at n uniform u in [0, 1]: (n,)."""
    u = torch.linspace(0.0, 1.0, n, dtype=dtype)
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def bump_seeds(q_start: Tensor, q_goal: Tensor, offsets: Tensor, n: int) -> Tensor:
    """Seeds through q_mid + offsets[b] at mid-time: offsets (B, 7) -> (B, n, 7) (0: the straight line)."""
    s = quintic(n, q_start.dtype).to(q_start.device)[None, :, None]  # (1, n, 1)
    line = q_start + s * (q_goal - q_start)  # (1, n, 7)
    return line + 4 * s * (1 - s) * offsets[:, None, :]


def lift_offsets(q_start: Tensor, q_goal: Tensor, heights: tuple[float, ...]) -> Tensor:
    """Joint offsets (H', 7) from the joint midpoint to IK solutions of the TCP midpoint lifted by `heights`.

    The lifted pose keeps q_start's TCP orientation; of the IK candidates the one nearest the
    joint-space midpoint is used. Heights without an IK solution are skipped.
    """
    if not heights:
        return q_start.new_zeros(0, 7)
    T = fk(torch.stack([q_start, q_goal]).double())  # (2, 4, 4)
    T_mid = T[0].clone().expand(len(heights), 4, 4).clone()
    T_mid[:, :3, 3] = (
        0.5 * (T[0, :3, 3] + T[1, :3, 3]) + torch.tensor([[0.0, 0.0, h] for h in heights]).double()
    )
    q_ik, ok = ik(T_mid, num=12)  # (H, 12, 7), (H, 12)
    mid = 0.5 * (q_start + q_goal).double()
    dist = torch.where(ok, torch.linalg.vector_norm(q_ik - mid, dim=-1), torch.inf)  # (H, 12)
    best = q_ik[torch.arange(len(heights)), dist.argmin(dim=1)]  # (H, 7)
    return (best[ok.any(dim=1)] - mid).to(q_start)


def default_seeds(q_start: Tensor, q_goal: Tensor, config: TrajOptConfig) -> Tensor:
    """B = num_seeds seeds (B, n, 7): straight line, lifted via points, then seeded random bumps."""
    lifts = lift_offsets(q_start, q_goal, config.lift_heights)
    offsets = torch.cat([q_start.new_zeros(1, 7), lifts])[: config.num_seeds]
    rest = config.num_seeds - offsets.shape[0]
    if rest > 0:
        gen = torch.Generator().manual_seed(config.seed)
        noise = torch.randn(rest, 7, generator=gen, dtype=torch.float64) * config.perturb_scale
        offsets = torch.cat([offsets, noise.to(q_start)])
    return bump_seeds(q_start, q_goal, offsets, config.num_waypoints)


# ---------------------------------------------------------------- optimisation


def smoothness_metric(n: int, config: TrajOptConfig) -> Tensor:
    """Hessian A (n - 2, n - 2) of w_acc S_acc + w_jerk S_jerk over one joint's interior waypoints (float64).

    Built from the difference matrices of the rest-padded sequence, restricted to the interior
    (endpoints and padding are fixed). It is positive definite.
    """
    m = n + 2 * REST_PAD
    N = n - 1
    eye = torch.eye(m, dtype=torch.float64)
    D2, D3 = torch.diff(eye, n=2, dim=0), torch.diff(eye, n=3, dim=0)  # (m - 2, m), (m - 3, m)
    A = config.w_acc * N**3 * D2.T @ D2 + config.w_jerk * N**5 * D3.T @ D3  # (m, m)
    inner = slice(REST_PAD + 1, REST_PAD + n - 1)
    return A[inner, inner]


def smoothing_basis(n: int, config: TrajOptConfig) -> Tensor:
    """M (n - 2, n - 2) with M^T A M = I / c^2, scaled so that max |M| = 1 (see `optimize_waypoints`)."""
    L = torch.linalg.cholesky(smoothness_metric(n, config))
    M = torch.linalg.solve_triangular(L, torch.eye(n - 2, dtype=torch.float64), upper=False).T  # L^-T
    return M / M.abs().max()


def optimize_waypoints(seeds: Tensor, p: Problem, iterations: int | None = None) -> tuple[Tensor, Tensor]:
    """Adam on the interior waypoints of seeds (B, n, 7); returns (q (B, n, 7), cost (B,)), detached.

    The interior is parameterised as seed + M z with M = L^-T (A = L L^T the smoothness Hessian,
    rescaled), so that the smoothness cost is isotropic in z and a gradient step in z is CHOMP's
    covariant update: collision pushes spread smoothly along the trajectory instead of kinking a
    single waypoint. The endpoints of the result are p.q_start and p.q_goal exactly; the interior
    is finally clamped into the joint limits.
    """
    cfg = p.config
    iters = cfg.iterations if iterations is None else iterations
    n = seeds.shape[1]
    base = seeds[:, 1:-1].detach().to(p.q_start)  # (B, n - 2, 7)
    M = smoothing_basis(n, cfg).to(p.q_start)  # (n - 2, n - 2)
    z = torch.zeros_like(base, requires_grad=True)
    opt = torch.optim.Adam([z], lr=cfg.lr)
    for it in range(iters):
        for group in opt.param_groups:  # cosine decay lr -> lr_final
            group["lr"] = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (
                1 + math.cos(math.pi * it / max(iters, 1))
            )
        opt.zero_grad(set_to_none=True)
        interior = base + torch.einsum("ij,bjk->bik", M, z)
        total_cost(with_endpoints(interior, p.q_start, p.q_goal), p).sum().backward()
        opt.step()
    with torch.no_grad():
        interior = base + torch.einsum("ij,bjk->bik", M, z)
        interior = torch.maximum(torch.minimum(interior, p.limits["q_max"]), p.limits["q_min"])
        q = with_endpoints(interior, p.q_start, p.q_goal)
        return q, total_cost(q, p)


@dataclass(frozen=True, eq=False)
class TrajOptResult:
    """Outcome of `optimize_trajectory` / `plan_motion`.

    q: (n, 7) float64 waypoints of the chosen seed (the lowest-cost feasible one, or the lowest-cost
    one when none is feasible); t: (n,) their fixed times; success: q passed the check; cost: its
    C_plan; terms: its weighted cost terms; report: its feasibility report; costs (B,): every
    seed's; feasible (B,): True only for the chosen seed when it passed (seeds are checked in cost
    order until one passes, see `select_best`); method: "trajopt" or "rrt" (RRT-Connect
    fallback, then smoothing); seconds: wall time.
    """

    q: Tensor
    t: Tensor
    success: bool
    cost: float
    terms: dict[str, float]
    report: FeasibilityReport
    costs: Tensor
    feasible: Tensor
    method: str = "trajopt"
    seconds: float = 0.0


def select_best(q: Tensor, costs: Tensor, p: Problem, q_start: Tensor, q_goal: Tensor) -> TrajOptResult:
    """The lowest-cost feasible seed of q (B, n, 7) (float64 result).

    Seeds are checked in increasing cost and the first feasible one is kept, so the rest are not
    checked (the check dominates a segment's planning time); `feasible` is False for unchecked
    seeds. When none is feasible, the lowest-cost seed is returned with its report.
    """
    t = torch.arange(q.shape[1], dtype=torch.float64) * p.dt
    q64 = q.detach().cpu().double()
    q64[:, 0], q64[:, -1] = torch.as_tensor(q_start).double().cpu(), torch.as_tensor(q_goal).double().cpu()
    c = costs.detach().cpu().double()
    order = [int(b) for b in torch.argsort(torch.nan_to_num(c, nan=torch.inf), stable=True)]
    feasible = torch.zeros(q.shape[0], dtype=torch.bool)
    reports: dict[int, FeasibilityReport] = {}
    for b in order:
        reports[b] = check_trajectory(
            q64[b], t, p.prims, attached=p.attached, check_derivatives=p.config.check_derivatives
        )
        if reports[b].feasible:
            feasible[b] = True
            break
    b = next((k for k in order if bool(feasible[k])), order[0])
    with torch.no_grad():
        terms = {k: float(v[0]) for k, v in cost_terms(q[b : b + 1], p).items()}
    return TrajOptResult(
        q64[b], t, bool(feasible[b]), float(costs[b]), terms, reports[b], costs.detach().cpu(), feasible
    )


def optimize_trajectory(
    q_start: Tensor,
    q_goal: Tensor,
    prims: Primitives,
    config: TrajOptConfig | None = None,
    *,
    attached: AttachedObject | None = None,
    extra_cost: ExtraCost | None = None,
    extra_weight: float = 1.0,
    seeds: Tensor | None = None,
    dt: float | None = None,
    limits: JointLimits = LIMITS,
) -> TrajOptResult:
    """Optimise a segment from q_start (7,) to q_goal (7,) among the scene `prims`.

    seeds: optional initial waypoints (B, n, 7) instead of the default seeds (their endpoints are
    replaced by q_start / q_goal; n may differ from config.num_waypoints). dt: the fixed time step
    (default config.dt). extra_cost(q (B, n, 7), t (B, n)) -> (B,) is added with extra_weight.
    """
    start = time.perf_counter()
    cfg = config or TrajOptConfig()
    if seeds is not None:
        if seeds.ndim != 3 or seeds.shape[2] != 7 or seeds.shape[1] < 3:
            raise InputError(f"seeds: expected (B, n, 7) with n >= 3, got {tuple(seeds.shape)}")
        cfg = dataclasses.replace(cfg, num_waypoints=seeds.shape[1])
    p = make_problem(
        q_start, q_goal, prims, cfg, attached=attached, extra_cost=extra_cost, extra_weight=extra_weight,
        dt=dt, limits=limits,
    )  # fmt: skip
    init = default_seeds(p.q_start, p.q_goal, cfg) if seeds is None else seeds.to(p.q_start)
    q, costs = optimize_waypoints(init, p)
    result = select_best(q, costs, p, q_start, q_goal)
    return dataclasses.replace(result, seconds=time.perf_counter() - start)
