"""Endpoint selection: argmin c_conf over a pose's and its twin's valid IK candidates, the
discarding of non-finite costs, the fallback to the baseline, the record, and the CostFn seam."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor

from datafarm.align.endpoint import (
    NONFINITE_COST,
    EndpointRecord,
    endpoint_cost,
    select_endpoint,
    select_endpoint_recorded,
)
from datafarm.errors import InputError
from datafarm.planning.endpoints import ik_candidates, raw_choice
from datafarm.planning.tamp import make_chooser
from datafarm.reference.gmm import GaussianMixtureModel, GMMConfig, fit_gmm
from datafarm.robot import HOME, fk
from datafarm.robot.limits import LIMITS
from tests.planning.test_endpoints import _grasp_poses

HOME_T = torch.tensor(np.array(HOME), dtype=torch.float64)


@pytest.fixture(scope="module")
def gmm() -> GaussianMixtureModel:
    """p_conf fitted (2 components) to configurations scattered around the reset posture."""
    rng = np.random.default_rng(3)
    frames = np.concatenate(
        [HOME + rng.normal(0.0, 0.25, (600, 7)), HOME + 0.6 + rng.normal(0.0, 0.15, (300, 7))]
    )
    return fit_gmm(frames, GMMConfig(n_components=2, n_init=1, seed=0))


@pytest.fixture(scope="module")
def cands() -> tuple[Tensor, Tensor, Tensor]:
    """Real IK candidates (24, 7) of a top-down toy grasp and its twin, with validity and twin flags."""
    c = ik_candidates(_grasp_poses()[:1])
    return c.q[0], c.valid[0], c.is_twin


class TruncatedPrior:
    """p_conf restricted to a joint-1 interval: c_conf is +inf outside it (a truncated density)."""

    def __init__(self, gmm: GaussianMixtureModel, lo: float, hi: float) -> None:
        self.gmm, self.lo, self.hi = gmm, lo, hi

    def c_conf(self, q: Tensor) -> Tensor:
        inside = (q[..., 0] >= self.lo) & (q[..., 0] <= self.hi)
        return torch.where(inside, self.gmm.c_conf(q), torch.inf)


def test_chooses_the_lowest_c_conf_among_valid_candidates_of_pose_and_twin(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    c = gmm.c_conf(q)
    choice = select_endpoint(q, valid, gmm, HOME_T, is_twin)
    assert choice is not None
    best = int(torch.argmin(torch.where(valid, c, torch.inf)))
    assert choice.index == best and bool(valid[best])
    assert choice.twin == bool(is_twin[best])
    torch.testing.assert_close(choice.q, q[best])
    torch.testing.assert_close(choice.cost[valid], c[valid])
    assert bool(torch.isinf(choice.cost[~valid]).all()) and bool((choice.ranks[~valid] == -1).all())
    order = torch.argsort(torch.where(valid, c, torch.inf))[: int(valid.sum())]
    assert torch.equal(choice.ranks[order], torch.arange(int(valid.sum())))


def test_twin_candidates_are_only_taken_when_given(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    c = gmm.c_conf(q)
    # Without twin flags every candidate counts as the pose's own: the same argmin, twin False.
    plain = select_endpoint(q, valid, gmm, HOME_T)
    assert plain is not None and not plain.twin
    assert plain.index == int(torch.argmin(torch.where(valid, c, torch.inf)))
    # Twin-only candidate set: the chosen one belongs to the twin.
    only_twin = select_endpoint(q, valid & is_twin, gmm, HOME_T, is_twin)
    assert only_twin is not None and only_twin.twin
    assert only_twin.index == int(torch.argmin(torch.where(valid & is_twin, c, torch.inf)))


def test_invalid_candidates_are_never_chosen_even_at_the_lowest_cost(gmm: GaussianMixtureModel) -> None:
    rng = np.random.default_rng(0)
    q = torch.tensor(HOME + rng.normal(0.0, 0.4, (6, 7)))
    q[2] = HOME_T  # the mode's neighbourhood: lowest c_conf, but marked invalid
    valid = torch.tensor([True, True, False, True, False, True])
    choice = select_endpoint(q, valid, gmm, HOME_T)
    assert choice is not None and choice.index != 2 and bool(valid[choice.index])
    c = gmm.c_conf(q)
    assert int(torch.argmin(c)) == 2
    assert choice.index == int(torch.argmin(torch.where(valid, c, torch.inf)))


def test_non_finite_c_conf_is_discarded(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    free = select_endpoint(q, valid, gmm, HOME_T, is_twin)
    assert free is not None
    # Truncate the prior just around the unrestricted winner's joint 1: it becomes +inf.
    q1 = float(q[free.index, 0])
    prior = TruncatedPrior(gmm, q1 + 1e-6, math.inf)
    c = prior.c_conf(q)
    assert not math.isfinite(float(c[free.index]))
    ok = valid & torch.isfinite(c)
    assert bool(ok.any()), "the fixture needs a candidate with a larger joint 1"
    choice = select_endpoint(q, valid, prior, HOME_T, is_twin)
    assert choice is not None and choice.index != free.index
    assert choice.index == int(torch.argmin(torch.where(ok, c, torch.inf)))
    assert bool((choice.ranks[~ok] == -1).all())


def test_falls_back_to_the_baseline_when_no_c_conf_is_finite(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    nowhere = TruncatedPrior(gmm, 10.0, 11.0)  # every candidate outside: c_conf = +inf
    out = select_endpoint_recorded(q, valid, nowhere, HOME_T, is_twin)
    raw = raw_choice(q, valid, HOME_T, is_twin)
    assert out is not None and raw is not None
    choice, record = out
    assert choice.index == raw.index and not choice.twin
    assert record.fallback and record.n_ranked == 0 and record.raw_rank == -1
    assert record.raw_index == raw.index and math.isinf(record.c_conf)
    # Only twin candidates valid and none finite: the baseline (given pose only) has nothing.
    assert select_endpoint(q, valid & is_twin, nowhere, HOME_T, is_twin) is None
    assert select_endpoint(q, torch.zeros_like(valid), gmm, HOME_T, is_twin) is None


def test_record_ranks_the_raw_choice_under_c_conf(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    out = select_endpoint_recorded(q, valid, gmm, HOME_T, is_twin)
    raw = raw_choice(q, valid, HOME_T, is_twin)
    assert out is not None and raw is not None
    choice, record = out
    c = gmm.c_conf(q)
    assert isinstance(record, EndpointRecord) and not record.fallback
    assert (record.index, record.twin) == (choice.index, choice.twin)
    assert record.raw_index == raw.index and record.n_ranked == int(valid.sum())
    assert record.c_conf == pytest.approx(float(c[choice.index]))
    assert record.c_conf_raw == pytest.approx(float(c[raw.index]))
    assert record.raw_index != record.index and record.c_conf < record.c_conf_raw
    lower = int((valid & (c < c[raw.index])).sum())
    assert record.raw_rank == lower
    d = record.to_dict()
    assert d["raw_rank"] == lower and set(d) >= {"index", "twin", "c_conf", "c_conf_raw", "fallback"}


def test_chosen_endpoint_reaches_its_pose_and_is_more_typical_than_the_raw_one(
    gmm: GaussianMixtureModel,
) -> None:
    T = _grasp_poses()
    c = ik_candidates(T)
    for b in range(T.shape[0]):
        out = select_endpoint_recorded(c.q[b], c.valid[b], gmm, HOME_T, c.is_twin)
        assert out is not None
        choice, record = out
        target = (
            T[b] @ torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=T.dtype)) if choice.twin else T[b]
        )
        assert float((fk(choice.q)[:3, 3] - target[:3, 3]).norm()) < 0.005
        assert bool(
            ((choice.q >= torch.tensor(LIMITS.q_min)) & (choice.q <= torch.tensor(LIMITS.q_max))).all()
        )
        assert record.c_conf <= record.c_conf_raw


def test_endpoint_cost_through_the_planner_seam(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    choose = make_chooser(endpoint_cost(gmm))
    via_seam = choose(q, valid, HOME_T, is_twin)
    direct = select_endpoint(q, valid, gmm, HOME_T, is_twin)
    assert via_seam is not None and direct is not None
    assert (via_seam.index, via_seam.twin) == (direct.index, direct.twin)
    # Non-finite c_conf ranks after every finite value, nearest to q_current first.
    nowhere = TruncatedPrior(gmm, 10.0, 11.0)
    cost = endpoint_cost(nowhere)(q, HOME_T)
    assert bool((cost >= NONFINITE_COST).all()) and bool(torch.isfinite(cost).all())
    dist = torch.linalg.vector_norm(q - HOME_T, dim=-1)
    assert torch.equal(torch.argsort(cost), torch.argsort(dist))
    fallback = make_chooser(endpoint_cost(nowhere))(q, valid, HOME_T, is_twin)
    assert fallback is not None
    assert fallback.index == int(torch.argmin(torch.where(valid, dist, torch.inf)))


def test_bad_models_raise(cands: tuple[Tensor, Tensor, Tensor]) -> None:
    q, valid, is_twin = cands

    class NoCost:
        pass

    class WrongShape:
        def c_conf(self, q: Tensor) -> Tensor:
            return q.sum()

    with pytest.raises(InputError, match="c_conf method"):
        select_endpoint(q, valid, NoCost(), HOME_T, is_twin)  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"model\.c_conf: expected shape"):
        select_endpoint(q, valid, WrongShape(), HOME_T, is_twin)
    with pytest.raises(InputError, match="candidates"):
        select_endpoint(q[:, :6], valid, WrongShape(), HOME_T, is_twin)
