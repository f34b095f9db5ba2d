"""Endpoint selection: the IK candidate of a pose (or of its pi-twin) with the lowest c_conf.

The paper's operator (section "Distribution-Aligned Planning", appendix "Endpoint Selection"):
for a TCP pose x with IK candidates Q(x), and, for a parallel-jaw grasp, also Q(x R_pi) (the
same grasp turned by pi about the approach axis), choose

    q* = argmin_{q in Q(x) u Q(x R_pi)} c_conf(q),     c_conf(q) = -log p_conf(q).

Candidates that failed the forward-kinematics check are already marked invalid by
`datafarm.planning.endpoints.ik_candidates`; candidates whose c_conf is not finite are discarded
here too. When nothing remains, the planner's baseline procedure decides
(`datafarm.planning.endpoints.raw_choice`: the given pose's valid candidate nearest the current
configuration).

**Sliding along the self-motion manifold** (not in the paper; `refine_candidates`,
`RefineConfig`). The arm is redundant: each pose is reached along a one-dimensional family of
configurations. Our IK returns its 12 candidates spread over that family by farthest-point
selection, so most of them are extreme postures: over the endpoints of 20 raw demonstrations per
task (demo model), the best of a pose's and its twin's candidates was still above the
reference's 99th percentile of c_conf for 8-14 % of grasps and, on the grasp's side, 33-44 % of
places (the paper's IK, cuRobo's, pulls its seeds toward a retract configuration). Before the
argmin, each valid candidate is therefore moved downhill in c_conf along its own family: a
projected gradient step (I - J+ J) grad c_conf, of adaptive length, followed by Gauss-Newton
steps that put the TCP back on the pose, accepted only when c_conf falls and the pose is still
met to 1 mm / 0.01 rad inside the joint limits (minus a margin). Each candidate only goes
downhill from its own IK solution (two may end at the same minimum); `RefineConfig(steps=0)` is
the paper's operator exactly.

Planner-agnostic: plain arrays in, an `EndpointChoice` out, with any object that has
``c_conf(q (..., 7)) -> (...)`` (a `datafarm.reference.ReferenceModel`, or a bare GMM).
`endpoint_cost(model)` is the same ranking as a `CostFn` for `plan_task`'s ``endpoint_cost`` seam,
and `select_endpoint_recorded` also returns an `EndpointRecord` for the alignment record.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from datafarm.errors import ConfigError, InputError
from datafarm.planning.endpoints import (
    CostFn,
    EndpointChoice,
    EndpointRefiner,
    choose_endpoint,
    nearest_cost,
    raw_choice,
)
from datafarm.robot.kinematics import fk, jacobian
from datafarm.robot.limits import LIMITS

# Where c_conf is not finite, `endpoint_cost` ranks a candidate after every finite one: this
# constant plus its joint-space distance to q_current times this constant (so such candidates
# are ordered nearest first, as the baseline orders them). Well above any c_conf a GMM gives a
# configuration inside the joint limits (~1e4), and exact in float32.
NONFINITE_COST = 1e12


@runtime_checkable
class ConfModel(Protocol):
    """Anything with c_conf(q (..., 7)) -> (...) (lower = more typical of the reference)."""

    def c_conf(self, q: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class EndpointRecord:
    """How one endpoint was chosen, for the alignment record.

    index: the chosen candidate; twin: whether it belongs to the pose's pi-twin; c_conf: its
    c_conf. raw_index: the raw baseline's choice (-1 when the baseline has none); raw_rank: that
    candidate's rank under c_conf among the ranked candidates (0 = the same as the chosen one;
    -1 when the baseline has no choice or its c_conf is not finite); c_conf_raw: its c_conf
    (nan when the baseline has no choice). n_ranked: candidates ranked (valid, finite c_conf);
    fallback: no candidate could be ranked and the baseline's choice was taken.
    """

    index: int
    twin: bool
    c_conf: float
    raw_index: int
    raw_rank: int
    c_conf_raw: float
    n_ranked: int
    fallback: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def c_conf_of(model: ConfModel, candidates: Tensor) -> Tensor:
    """c_conf of candidates (N, 7) -> (N,) in the candidates' dtype, without gradients."""
    if not callable(getattr(model, "c_conf", None)):
        raise InputError(f"model: expected an object with a c_conf method, got {type(model).__name__}")
    with torch.no_grad():
        c = torch.as_tensor(model.c_conf(candidates))
    if c.shape != candidates.shape[:1]:
        raise InputError(f"model.c_conf: expected shape ({candidates.shape[0]},), got {tuple(c.shape)}")
    return c.to(candidates.dtype)


def endpoint_cost(model: ConfModel) -> CostFn:
    """c_conf as a `CostFn` (candidates (N, 7), q_current (7,)) -> (N,) for `plan_task(endpoint_cost=...)`.

    Non-finite c_conf becomes NONFINITE_COST (1 + distance to q_current), after every finite
    value. Through that seam (`choose_endpoint` admits every valid candidate, twins included) a
    pose whose every c_conf is non-finite therefore gets its nearest valid candidate, twins
    included; `select_endpoint` falls back to the baseline exactly (given pose only).
    """
    distance = nearest_cost()

    def cost(candidates: Tensor, q_current: Tensor) -> Tensor:
        c = c_conf_of(model, candidates)
        far = NONFINITE_COST * (1.0 + distance(candidates, q_current.to(candidates)))
        return torch.where(torch.isfinite(c), c, far)

    return cost


@dataclass(frozen=True)
class RefineConfig:
    """Sliding IK candidates along their self-motion manifold (see the module docstring).

    steps: projected-gradient steps (0 switches the refinement off: the paper's operator);
    step: the first step's length (rad, joint-space norm), then grown by `grow` after an
    accepted step and shrunk by `shrink` after a rejected one, per candidate; corrections:
    Gauss-Newton iterations that restore the pose after each step; limit_margin (rad): kept
    from the joint limits; pos_tol (m), rot_tol (rad): how closely a refined candidate must
    still reach its pose.
    """

    steps: int = 40
    step: float = 0.05
    grow: float = 1.2
    shrink: float = 0.5
    corrections: int = 3
    limit_margin: float = 0.05
    pos_tol: float = 0.001
    rot_tol: float = 0.01

    def __post_init__(self) -> None:
        if self.steps < 0 or self.corrections < 1:
            raise ConfigError(
                f"RefineConfig needs steps >= 0 and corrections >= 1, got {self.steps}, {self.corrections}"
            )
        if not (self.step > 0 and self.grow >= 1.0 and 0.0 < self.shrink < 1.0):
            raise ConfigError("RefineConfig needs step > 0, grow >= 1 and 0 < shrink < 1")
        if not (self.limit_margin >= 0 and self.pos_tol > 0 and self.rot_tol > 0):
            raise ConfigError("RefineConfig needs limit_margin >= 0 and positive pos_tol, rot_tol")


def pose_error(q: Tensor, T_target: Tensor) -> Tensor:
    """TCP error twist (..., 6) of q (..., 7) against T_target (..., 4, 4): position error (m), then
    the orientation error 0.5 sum_i r_i x r*_i (the rotation vector for small errors; r_i, r*_i
    the columns of the current and target rotations), both in the base frame."""
    T = fk(q)
    e_pos = T_target[..., :3, 3] - T[..., :3, 3]
    e_rot = 0.5 * torch.linalg.cross(T[..., :3, :3], T_target[..., :3, :3], dim=-2).sum(-1)
    return torch.cat([e_pos, e_rot], dim=-1)


def _pinv(J: Tensor, damping: float = 1e-9) -> Tensor:
    """Right pseudo-inverse J^T (J J^T + damping I)^-1 of J (..., 6, 7) -> (..., 7, 6)."""
    eye = torch.eye(J.shape[-2], dtype=J.dtype, device=J.device)
    return J.transpose(-1, -2) @ torch.linalg.inv(J @ J.transpose(-1, -2) + damping * eye)


def _reaches(q: Tensor, T_target: Tensor, pos_tol: float, rot_tol: float) -> Tensor:
    """Whether fk(q) (N, 7) is within pos_tol / rot_tol of T_target (N, 4, 4): (N,) bool."""
    T = fk(q)
    pos = torch.linalg.vector_norm(T[:, :3, 3] - T_target[:, :3, 3], dim=-1)
    chord = torch.linalg.matrix_norm(T[:, :3, :3] - T_target[:, :3, :3]) / (2.0 * math.sqrt(2.0))
    return (pos <= pos_tol) & (2.0 * torch.asin(chord.clamp(max=1.0)) <= rot_tol)


def refine_candidates(
    candidates: Tensor, poses: Tensor, valid: Tensor, model: ConfModel, config: RefineConfig | None = None
) -> Tensor:
    """Valid IK candidates slid downhill in c_conf along their self-motion manifolds.

    candidates: (N, 7) configurations reaching poses (N, 4, 4) (each candidate its own pose,
    e.g. the pose or its twin); valid: (N,) bool, only these move. Returns (N, 7) in the
    candidates' dtype: each moved candidate still reaches its pose (`RefineConfig.pos_tol`,
    `rot_tol`) inside the joint limits less `limit_margin` (or, joint by joint, no closer to a
    limit than it started), with c_conf no higher than before;
    a candidate whose c_conf is not finite, or that cannot descend, stays where it is.
    """
    cfg = config or RefineConfig()
    if candidates.ndim != 2 or candidates.shape[-1] != 7 or poses.shape != (len(candidates), 4, 4):
        raise InputError(
            f"refine_candidates: expected candidates (N, 7) and poses (N, 4, 4), got "
            f"{tuple(candidates.shape)} and {tuple(poses.shape)}"
        )
    out = candidates.clone()
    rows = torch.nonzero(valid.to(torch.bool))[:, 0]
    if cfg.steps == 0 or rows.numel() == 0:
        return out
    q, T = candidates[rows].double(), poses[rows].double()
    # Bounds per candidate: the joint limits less the margin, widened to where it starts (an IK
    # solution inside the margin may move, but not closer to its limit).
    lo = torch.minimum(torch.as_tensor(LIMITS.q_min + cfg.limit_margin, dtype=q.dtype), q)
    hi = torch.maximum(torch.as_tensor(LIMITS.q_max - cfg.limit_margin, dtype=q.dtype), q)
    with torch.no_grad():
        c = c_conf_of(model, q)
    moving = torch.isfinite(c)
    step = torch.full_like(c, cfg.step)
    eye = torch.eye(7, dtype=q.dtype)
    for _ in range(cfg.steps):
        q_grad = q.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(model.c_conf(q_grad).sum(), q_grad)  # (R, 7)
        J = jacobian(q)
        d = ((eye - _pinv(J) @ J) @ g[..., None])[..., 0]  # the gradient's self-motion part
        d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
        with torch.no_grad():
            q_new = q - step[:, None] * d
            for _ in range(cfg.corrections):  # back onto the pose
                q_new = q_new + (_pinv(jacobian(q_new)) @ pose_error(q_new, T)[..., None])[..., 0]
            q_new = torch.minimum(torch.maximum(q_new, lo), hi)
            c_new = c_conf_of(model, q_new)
            ok = moving & (c_new < c) & _reaches(q_new, T, cfg.pos_tol, cfg.rot_tol)
        q = torch.where(ok[:, None], q_new, q)
        c = torch.where(ok, c_new, c)
        step = torch.where(ok, step * cfg.grow, step * cfg.shrink)
    out[rows] = q.to(out.dtype)
    return out


def endpoint_refiner(model: ConfModel, config: RefineConfig | None = None) -> EndpointRefiner:
    """`refine_candidates` with `model` as the planner's ``endpoint_refine`` seam
    (candidates (N, 7), poses (N, 4, 4), valid (N,)) -> (N, 7)."""

    def refine(candidates: Tensor, poses: Tensor, valid: Tensor) -> Tensor:
        return refine_candidates(candidates, poses, valid, model, config)

    return refine


def _rank_record(
    choice: EndpointChoice, raw: EndpointChoice | None, c: Tensor, c_raw: Tensor, fallback: bool
) -> EndpointRecord:
    """The record of `choice` against the baseline's `raw` choice; c (N,) the c_conf values the
    choice ranked, c_raw (N,) those of the candidates as the baseline saw them (unrefined)."""
    ranked = (choice.ranks >= 0) & ~torch.as_tensor(fallback)  # (N,) the candidates c_conf ranked
    raw_index = -1 if raw is None else raw.index
    raw_rank = int(choice.ranks[raw_index]) if raw is not None and bool(ranked[raw_index]) else -1
    return EndpointRecord(
        index=choice.index,
        twin=choice.twin,
        c_conf=float(c[choice.index]),
        raw_index=raw_index,
        raw_rank=raw_rank,
        c_conf_raw=math.nan if raw is None else float(c_raw[raw_index]),
        n_ranked=int(ranked.sum()),
        fallback=fallback,
    )


def select_endpoint_recorded(
    candidates: Tensor,
    valid: Tensor,
    model: ConfModel,
    q_current: Tensor,
    is_twin: Tensor | None = None,
    poses: Tensor | None = None,
    refine: RefineConfig | None = None,
) -> tuple[EndpointChoice, EndpointRecord] | None:
    """`select_endpoint` and the record of how it chose (see `EndpointRecord`); None as there."""
    raw = raw_choice(candidates, valid, q_current, is_twin)  # also checks the inputs' shapes
    c_raw = c_conf_of(model, candidates)  # (N,)
    moved, c = candidates, c_raw
    if poses is not None:
        moved = refine_candidates(candidates, poses, valid, model, refine)
        c = c_conf_of(model, moved)
    ranked = valid & torch.isfinite(c)
    if bool(ranked.any()):
        choice = choose_endpoint(moved, ranked, q_current, lambda q, _: c, is_twin, allow_twin=True)
        assert choice is not None
        if poses is not None:
            choice = dataclasses.replace(choice, unrefined=candidates)
        return choice, _rank_record(choice, raw, c, c_raw, fallback=False)
    if raw is None:
        return None
    return raw, _rank_record(raw, raw, c_raw, c_raw, fallback=True)


def select_endpoint(
    candidates: Tensor,
    valid: Tensor,
    model: ConfModel,
    q_current: Tensor,
    is_twin: Tensor | None = None,
    poses: Tensor | None = None,
    refine: RefineConfig | None = None,
) -> EndpointChoice | None:
    """The paper's endpoint selection: argmin of c_conf over the valid candidates of a pose and of its twin.

    candidates: (N, 7) IK solutions; valid: (N,) bool (FK-checked, e.g. by `ik_candidates`);
    model: anything with ``c_conf``; q_current: (7,) the configuration the arm comes from (used
    only by the fallback); is_twin: (N,) bool, True for the candidates of the pose's pi-twin
    (None: no twins); poses: (N, 4, 4) the pose each candidate reaches: when given, the
    candidates are first slid along their self-motion manifolds (`refine_candidates` with
    `refine`, default `RefineConfig()`; not in the paper) and the choice's ``unrefined`` keeps
    them as given. Candidates with non-finite c_conf are discarded. When none remains, the
    baseline's choice (`raw_choice`) is returned; None when that has none either.
    The returned choice's ``cost`` is c_conf (+inf where not ranked), ``ranks`` its order.
    """
    out = select_endpoint_recorded(candidates, valid, model, q_current, is_twin, poses, refine)
    return None if out is None else out[0]
