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

Planner-agnostic: plain arrays in, an `EndpointChoice` out, with any object that has
``c_conf(q (..., 7)) -> (...)`` (a `datafarm.reference.ReferenceModel`, or a bare GMM).
`endpoint_cost(model)` is the same ranking as a `CostFn` for `plan_task`'s ``endpoint_cost`` seam,
and `select_endpoint_recorded` also returns an `EndpointRecord` for the alignment record.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from datafarm.errors import InputError
from datafarm.planning.endpoints import CostFn, EndpointChoice, choose_endpoint, nearest_cost, raw_choice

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


def _rank_record(
    choice: EndpointChoice, raw: EndpointChoice | None, c: Tensor, fallback: bool
) -> EndpointRecord:
    """The record of `choice` against the baseline's `raw` choice; c (N,) the raw c_conf values."""
    ranked = (choice.ranks >= 0) & ~torch.as_tensor(fallback)  # (N,) the candidates c_conf ranked
    raw_index = -1 if raw is None else raw.index
    raw_rank = int(choice.ranks[raw_index]) if raw is not None and bool(ranked[raw_index]) else -1
    return EndpointRecord(
        index=choice.index,
        twin=choice.twin,
        c_conf=float(c[choice.index]),
        raw_index=raw_index,
        raw_rank=raw_rank,
        c_conf_raw=math.nan if raw is None else float(c[raw_index]),
        n_ranked=int(ranked.sum()),
        fallback=fallback,
    )


def select_endpoint_recorded(
    candidates: Tensor,
    valid: Tensor,
    model: ConfModel,
    q_current: Tensor,
    is_twin: Tensor | None = None,
) -> tuple[EndpointChoice, EndpointRecord] | None:
    """`select_endpoint` and the record of how it chose (see `EndpointRecord`); None as there."""
    raw = raw_choice(candidates, valid, q_current, is_twin)  # also checks the inputs' shapes
    c = c_conf_of(model, candidates)  # (N,)
    ranked = valid & torch.isfinite(c)
    if bool(ranked.any()):
        choice = choose_endpoint(candidates, ranked, q_current, lambda q, _: c, is_twin, allow_twin=True)
        assert choice is not None
        return choice, _rank_record(choice, raw, c, fallback=False)
    if raw is None:
        return None
    return raw, _rank_record(raw, raw, c, fallback=True)


def select_endpoint(
    candidates: Tensor,
    valid: Tensor,
    model: ConfModel,
    q_current: Tensor,
    is_twin: Tensor | None = None,
) -> EndpointChoice | None:
    """The paper's endpoint selection: argmin of c_conf over the valid candidates of a pose and of its twin.

    candidates: (N, 7) IK solutions; valid: (N,) bool (FK-checked, e.g. by `ik_candidates`);
    model: anything with ``c_conf``; q_current: (7,) the configuration the arm comes from (used
    only by the fallback); is_twin: (N,) bool, True for the candidates of the pose's pi-twin
    (None: no twins). Candidates with non-finite c_conf are discarded. When none remains, the
    baseline's choice (`raw_choice`) is returned; None when that has none either.
    The returned choice's ``cost`` is c_conf (+inf where not ranked), ``ranks`` its order.
    """
    out = select_endpoint_recorded(candidates, valid, model, q_current, is_twin)
    return None if out is None else out[0]
