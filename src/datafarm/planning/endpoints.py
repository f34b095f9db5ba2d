"""IK candidates for grasp and placement poses, and the choice of one as a motion endpoint.

For a TCP pose x the arm has many postures Q(x) (it is redundant); `ik_candidates` asks
`datafarm.robot.ik` for K = 12 spread-out ones, and as many for the pose's twin x R_pi (the
parallel-jaw symmetry: the same grasp rotated by pi about the approach axis), and discards
every candidate that fails the FK check (fk(q) more than 5 mm / 0.05 rad off its requested
pose; the paper's numbers). The IK solver checks this already; it is repeated here so that
candidates from any source get the same check before they can become an endpoint.

`choose_endpoint` is the planner-agnostic seam: it takes plain candidate arrays and a cost
function and returns the argmin, whether the twin was taken, and the rank of every candidate.
The raw baseline (`raw_choice`) chooses the way a planner without a posture prior does: the
valid candidate of the *given* pose nearest to the current configuration in joint space
(weighted L2; unit weights by default), as a planner seeding IK from its current state
would land. It does not look at the twin; the alignment stage (`datafarm.align.select_endpoint`)
passes c_conf as the cost and admits the twin, which is the paper's endpoint selection.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from datafarm.errors import ConfigError, InputError
from datafarm.robot.ik import check_pose_array, ik
from datafarm.robot.kinematics import NUM_JOINTS, fk

# cost(candidates (N, 7), q_current (7,)) -> (N,) lower is better (e.g. c_conf, or distance).
CostFn = Callable[[Tensor, Tensor], Tensor]
# refine(candidates (N, 7), poses (N, 4, 4), valid (N,)) -> (N, 7): candidates moved along their
# self-motion manifolds, each still reaching its pose (the alignment stage's
# `datafarm.align.endpoint.endpoint_refiner`).
EndpointRefiner = Callable[[Tensor, Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class EndpointConfig:
    """num: IK solutions per pose (the paper's |Q(x)| = 12); pos_tol, rot_tol: the FK check (m, rad)."""

    num: int = 12
    pos_tol: float = 0.005
    rot_tol: float = 0.05

    def __post_init__(self) -> None:
        if self.num < 1:
            raise ConfigError(f"EndpointConfig.num must be >= 1, got {self.num}")
        if not (self.pos_tol > 0 and self.rot_tol > 0):
            raise ConfigError("EndpointConfig: pos_tol and rot_tol must be > 0")


@dataclass(frozen=True, eq=False)
class Candidates:
    """IK candidates of B poses: q (B, N, 7), valid (B, N), is_twin (N,) (True for candidates of
    the pose's pi-twin; the first K belong to the pose itself, the next K to its twin)."""

    q: Tensor
    valid: Tensor
    is_twin: Tensor


@dataclass(frozen=True, eq=False)
class EndpointChoice:
    """The chosen candidate: its index, configuration q (7,), whether it belongs to the twin
    pose, the cost of every candidate (N,) (+inf where not admitted) and their ranks (N,)
    (0 = the chosen one, by increasing cost; -1 where not admitted). For the alignment record
    it also keeps what it chose from: the candidates (N, 7), their validity and twin flags (N,)
    and the current configuration (7,); `unrefined` (N, 7) holds the candidates as the IK gave
    them when they were moved by an `EndpointRefiner` before the choice (None otherwise)."""

    index: int
    q: Tensor
    twin: bool
    cost: Tensor
    ranks: Tensor
    candidates: Tensor | None = None
    valid: Tensor | None = None
    is_twin: Tensor | None = None
    q_current: Tensor | None = None
    unrefined: Tensor | None = None


def twin_pose(T: Tensor) -> Tensor:
    """x R_pi: each pose (..., 4, 4) turned by pi about its own z (approach) axis."""
    R_pi = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=T.dtype, device=T.device))
    return T @ R_pi


def fk_check(q: Tensor, T_target: Tensor, pos_tol: float = 0.005, rot_tol: float = 0.05) -> Tensor:
    """Whether fk(q) reaches its pose: q (..., K, 7), T_target (..., 4, 4) -> (..., K) bool."""
    T = fk(q)  # (..., K, 4, 4)
    pos_err = torch.linalg.vector_norm(T[..., :3, 3] - T_target[..., None, :3, 3], dim=-1)
    # |R - R_t|_F = 2 sqrt(2) sin(theta / 2) for every theta in [0, pi]; unlike acos of the trace
    # it is well conditioned near theta = 0.
    chord = torch.linalg.matrix_norm(T[..., :3, :3] - T_target[..., None, :3, :3]) / (2.0 * math.sqrt(2.0))
    angle = 2.0 * torch.asin(chord.clamp(max=1.0))
    return (pos_err <= pos_tol) & (angle <= rot_tol) & torch.isfinite(q).all(-1)


def ik_candidates(
    T_base_tcp: Tensor, with_twin: bool = True, config: EndpointConfig | None = None
) -> Candidates:
    """IK candidates (K per pose, and K for its twin when `with_twin`) of poses (B, 4, 4), FK-checked."""
    cfg = config or EndpointConfig()
    check_pose_array(T_base_tcp, "T_base_tcp")
    if T_base_tcp.ndim != 3:
        raise InputError(f"T_base_tcp: expected shape (B, 4, 4), got {tuple(T_base_tcp.shape)}")
    poses = (
        torch.stack([T_base_tcp, twin_pose(T_base_tcp)], 1) if with_twin else T_base_tcp[:, None]
    )  # (B, R, 4, 4)
    q, valid = ik(poses, num=cfg.num)  # (B, R, K, 7), (B, R, K)
    valid = valid & fk_check(q, poses, cfg.pos_tol, cfg.rot_tol)
    R = poses.shape[1]
    is_twin = torch.arange(R).repeat_interleave(cfg.num) == 1  # (R * K,)
    return Candidates(q.flatten(1, 2), valid.flatten(1, 2), is_twin)


def nearest_cost(weights: Tensor | None = None) -> CostFn:
    """The raw baseline's cost: weighted joint-space distance to the current configuration,
    sqrt(sum_j w_j (q_j - q_current_j)^2); unit weights by default."""

    def cost(q: Tensor, q_current: Tensor) -> Tensor:
        w = torch.ones(NUM_JOINTS, dtype=q.dtype) if weights is None else weights.to(q)
        return torch.sqrt((w * (q - q_current) ** 2).sum(-1))

    return cost


def _check_choice_inputs(q: Tensor, valid: Tensor, q_current: Tensor, is_twin: Tensor | None) -> None:
    if q.ndim != 2 or q.shape[-1] != NUM_JOINTS:
        raise InputError(f"candidates: expected shape (N, {NUM_JOINTS}), got {tuple(q.shape)}")
    if valid.shape != q.shape[:1] or valid.dtype != torch.bool:
        raise InputError(
            f"valid: expected a bool tensor of shape ({q.shape[0]},), got {valid.dtype} {tuple(valid.shape)}"
        )
    if q_current.shape != (NUM_JOINTS,) or not bool(torch.isfinite(q_current).all()):
        raise InputError(
            f"q_current: expected {NUM_JOINTS} finite values, got shape {tuple(q_current.shape)}"
        )
    if is_twin is not None and is_twin.shape != valid.shape:
        raise InputError(f"is_twin: expected shape ({q.shape[0]},), got {tuple(is_twin.shape)}")


def choose_endpoint(
    candidates: Tensor,
    valid: Tensor,
    q_current: Tensor,
    cost: CostFn,
    is_twin: Tensor | None = None,
    allow_twin: bool = True,
) -> EndpointChoice | None:
    """argmin of `cost` over the admitted candidates; None when no candidate is admitted.

    candidates: (N, 7); valid: (N,) bool (FK-checked); q_current: (7,); is_twin: (N,) bool or
    None (no twins). A candidate is admitted when valid and, unless `allow_twin`, not a twin's.
    """
    _check_choice_inputs(candidates, valid, q_current, is_twin)
    twin = torch.zeros_like(valid) if is_twin is None else is_twin.to(torch.bool)
    admitted = valid & (allow_twin | ~twin)
    if not bool(admitted.any()):
        return None
    c = torch.where(admitted, cost(candidates, q_current.to(candidates)), torch.inf)  # (N,)
    if c.shape != valid.shape:
        raise InputError(
            f"cost: expected a ({valid.shape[0]},) tensor from the cost function, got {tuple(c.shape)}"
        )
    order = torch.argsort(c, stable=True)
    ranks = torch.empty_like(order)
    ranks[order] = torch.arange(order.numel())
    ranks = torch.where(admitted, ranks, -1)
    i = int(order[0])
    return EndpointChoice(i, candidates[i], bool(twin[i]), c, ranks, candidates, valid, twin, q_current)


def raw_choice(
    candidates: Tensor,
    valid: Tensor,
    q_current: Tensor,
    is_twin: Tensor | None = None,
    weights: Tensor | None = None,
) -> EndpointChoice | None:
    """The raw baseline: the given pose's valid candidate nearest to q_current (no twin)."""
    return choose_endpoint(candidates, valid, q_current, nearest_cost(weights), is_twin, allow_twin=False)
