"""Endpoint selection: argmin c_conf over a pose's and its twin's valid IK candidates, the
discarding of non-finite costs, the fallback to the baseline, the record, and the CostFn seam."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from torch import Tensor

from datafarm.align.endpoint import (
    NONFINITE_COST,
    EndpointRecord,
    RefineConfig,
    endpoint_cost,
    endpoint_refiner,
    refine_candidates,
    select_endpoint,
    select_endpoint_recorded,
)
from datafarm.errors import InputError
from datafarm.planning.endpoints import ik_candidates, raw_choice, twin_pose
from datafarm.planning.grasps import grasps_for
from datafarm.planning.symbolic import pose_matrix
from datafarm.planning.tamp import (
    PickPlaceConfigs,
    PlannerConfig,
    _Clock,
    _movable_grasps,
    grasp_order,
    make_chooser,
    ordered_grasps,
    pick_place_configs,
    placement_order,
)
from datafarm.reference.gmm import GaussianMixtureModel, GMMConfig, fit_gmm
from datafarm.robot import HOME, fk
from datafarm.robot.limits import LIMITS
from datafarm.robot.spheres import robot_spheres
from datafarm.tasks.objects import CATALOG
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


# ---------------------------------------------------------------- sliding along the self-motion manifold


def _candidate_poses(T: Tensor, is_twin: Tensor) -> Tensor:
    """The pose (N, 4, 4) each candidate of pose T (4, 4) reaches: T, or its twin where is_twin."""
    poses = T[None].expand(len(is_twin), 4, 4).clone()
    poses[is_twin] = twin_pose(poses[is_twin])
    return poses


def test_refined_candidates_reach_their_poses_with_lower_c_conf(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    poses = _candidate_poses(_grasp_poses()[0], is_twin)
    cfg = RefineConfig()
    moved = refine_candidates(q, poses, valid, gmm, cfg)
    c0, c1 = gmm.c_conf(q), gmm.c_conf(moved)
    assert bool((c1[valid] <= c0[valid]).all())
    # Most candidates descend, by a lot: the IK spreads them over the self-motion manifold.
    assert int((c1[valid] < c0[valid] - 1.0).sum()) >= int(valid.sum()) // 2
    assert float(c1[valid].min()) < float(c0[valid].min())
    T = fk(moved[valid])
    assert float((T[:, :3, 3] - poses[valid][:, :3, 3]).norm(dim=-1).max()) <= cfg.pos_tol
    assert float((T[:, :3, :3] - poses[valid][:, :3, :3]).abs().max()) < 2 * cfg.rot_tol
    lo, hi = torch.tensor(LIMITS.q_min), torch.tensor(LIMITS.q_max)
    # Inside the limits less the margin, or no closer to a limit than the IK's solution.
    lo_ok = (moved >= lo + cfg.limit_margin - 1e-9) | (moved >= q - 1e-9)
    hi_ok = (moved <= hi - cfg.limit_margin + 1e-9) | (moved <= q + 1e-9)
    assert bool((lo_ok & hi_ok).all())
    torch.testing.assert_close(moved[~valid], q[~valid], rtol=0, atol=0)  # invalid rows stay
    torch.testing.assert_close(refine_candidates(q, poses, valid, gmm, RefineConfig(steps=0)), q)


def test_select_endpoint_with_poses_chooses_among_refined_candidates(
    gmm: GaussianMixtureModel, cands: tuple[Tensor, Tensor, Tensor]
) -> None:
    q, valid, is_twin = cands
    poses = _candidate_poses(_grasp_poses()[0], is_twin)
    out = select_endpoint_recorded(q, valid, gmm, HOME_T, is_twin, poses)
    plain = select_endpoint(q, valid, gmm, HOME_T, is_twin)
    assert out is not None and plain is not None
    choice, record = out
    moved = refine_candidates(q, poses, valid, gmm)
    c = gmm.c_conf(moved)
    assert choice.index == int(torch.argmin(torch.where(valid, c, torch.inf)))
    torch.testing.assert_close(choice.q, moved[choice.index])
    assert choice.unrefined is not None and torch.equal(choice.unrefined, q)
    assert record.c_conf == pytest.approx(float(c[choice.index])) and record.c_conf < float(
        plain.cost[plain.index]
    )
    raw = raw_choice(q, valid, HOME_T, is_twin)  # the baseline sees the candidates as the IK gave them
    assert raw is not None and record.raw_index == raw.index
    assert record.c_conf_raw == pytest.approx(float(gmm.c_conf(q)[raw.index]))


def test_pick_place_configs_take_the_representative_cheapest_for_grasp_and_place_together(
    gmm: GaussianMixtureModel,
) -> None:
    cfg = PlannerConfig()
    grasps = grasps_for(CATALOG["brown_plush"], robot_spheres("open"), cfg.grasp)
    g = next(i for i in grasp_order(grasps) if grasps.twin(i) is not None)
    T_obj = pose_matrix((0.55, 0.15, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4)))
    T_place = pose_matrix((0.45, -0.25, 0.0), (math.cos(1.1), 0.0, 0.0, math.sin(1.1)))
    choose = make_chooser(endpoint_cost(gmm), endpoint_refiner(gmm))
    pp = pick_place_configs(T_obj, T_place, grasps, g, HOME_T, choose, cfg)
    assert pp is not None
    grasp, place = pp.choices["grasp"], pp.choices["place"]
    assert grasp.unrefined is not None and place.unrefined is not None
    assert pp.grasp_index == (int(grasps.twin_index[g]) if grasp.twin else g)
    # Brute force: refine the same IK candidates, best grasp plus best place on each side.
    T_og = grasps.T_obj_tcp[g].double()
    Tg, Tp = torch.from_numpy(T_obj) @ T_og, torch.from_numpy(T_place) @ T_og
    c = ik_candidates(torch.stack([Tg, Tp]))
    poses = torch.stack([_candidate_poses(Tg, c.is_twin), _candidate_poses(Tp, c.is_twin)]).reshape(-1, 4, 4)
    moved = refine_candidates(c.q.reshape(-1, 7), poses, c.valid.reshape(-1), gmm).reshape(c.q.shape)
    cc = torch.where(c.valid, gmm.c_conf(moved), torch.inf)  # (2, N)
    totals = {
        twin: float(cc[0][c.is_twin == twin].min()) + float(cc[1][c.is_twin == twin].min())
        for twin in (False, True)
    }
    chosen = float(grasp.cost[grasp.index]) + float(place.cost[place.index])
    assert chosen == pytest.approx(totals[grasp.twin]) and chosen <= min(totals.values()) + 1e-9
    # With the raw chooser only the given pose's side is ever taken.
    raw = pick_place_configs(T_obj, T_place, grasps, g, HOME_T, make_chooser(None), cfg)
    assert raw is not None and not raw.choices["grasp"].twin and raw.grasp_index == g
    assert raw.choices["grasp"].unrefined is None


def test_aligned_grasps_are_tried_in_order_of_their_endpoints_summed_c_conf(
    gmm: GaussianMixtureModel,
) -> None:
    """The preferred site's grasps (top-down at the body's middle, different heights) are
    re-ranked by grasp + place cost; everything after them keeps the fixed order."""
    cfg = PlannerConfig()
    grasps = grasps_for(CATALOG["blue_elephant"], robot_spheres("open"), cfg.grasp)
    T_obj = pose_matrix((0.55, 0.15, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4)))
    T_place = pose_matrix((0.45, -0.25, 0.0), (math.cos(1.1), 0.0, 0.0, math.sin(1.1)))
    order = grasp_order(grasps)

    def site(g: int) -> tuple[float, float]:
        return round(abs(float(grasps.tilt[g])), 6), round(abs(float(grasps.T_obj_tcp[g, 0, 3])), 6)

    def primary(i: int) -> int:
        twin = grasps.twin(i)
        return i if twin is None else min(i, twin)

    lead = [g for g in order if site(g) == site(order[0])][: cfg.rank_grasps]
    assert len(lead) >= 2 and site(order[0]) == (0.0, 0.0)  # two heights at the middle
    aligned = make_chooser(endpoint_cost(gmm), endpoint_refiner(gmm))
    got = list(itertools.islice(ordered_grasps(T_obj, T_place, grasps, HOME_T, aligned, cfg, _Clock()), 5))
    totals = [sum(float(c.cost[c.index]) for c in pp.choices.values()) for pp in got]
    k = len(lead)
    assert totals[:k] == sorted(totals[:k])
    assert {primary(pp.grasp_index) for pp in got[:k]} == set(lead)
    assert [primary(pp.grasp_index) for pp in got[k:]] == [g for g in order if g not in lead][: len(got) - k]
    raw = list(
        itertools.islice(ordered_grasps(T_obj, T_place, grasps, HOME_T, make_chooser(None), cfg, _Clock()), 4)
    )
    assert [pp.grasp_index for pp in raw] == order[:4]


def test_aligned_ranking_takes_the_other_representative_of_a_grasp_that_fails_the_screen(
    gmm: GaussianMixtureModel,
) -> None:
    """A ranked grasp whose chosen representative fails the screen is ranked with its pi-twin
    instead; a grasp whose two representatives both fail is not ranked at all."""
    cfg = PlannerConfig()
    grasps = grasps_for(CATALOG["blue_elephant"], robot_spheres("open"), cfg.grasp)
    T_obj = pose_matrix((0.55, 0.15, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4)))
    T_place = pose_matrix((0.45, -0.25, 0.0), (math.cos(1.1), 0.0, 0.0, math.sin(1.1)))
    aligned = make_chooser(endpoint_cost(gmm), endpoint_refiner(gmm))

    def primary(i: int) -> int:
        twin = grasps.twin(i)
        return i if twin is None else min(i, twin)

    plain = list(itertools.islice(ordered_grasps(T_obj, T_place, grasps, HOME_T, aligned, cfg, _Clock()), 2))
    best, dropped = plain[0].grasp_index, primary(plain[1].grasp_index)
    assert grasps.twin(best) is not None

    def screen(pp: PickPlaceConfigs) -> str | None:
        if pp.grasp_index == best:
            return "the chosen representative collides"
        return "both representatives collide" if primary(pp.grasp_index) == dropped else None

    got = list(
        itertools.islice(ordered_grasps(T_obj, T_place, grasps, HOME_T, aligned, cfg, _Clock(), screen), 8)
    )
    assert dropped not in {primary(pp.grasp_index) for pp in got}
    turned = [pp for pp in got if primary(pp.grasp_index) == primary(best)]
    assert len(turned) == 1 and turned[0].grasp_index == int(grasps.twin_index[best])
    assert turned[0].choices["grasp"].twin != plain[0].choices["grasp"].twin


class MiddleAverse:
    """c_conf plus `penalty` where the TCP is within 2 mm of the body's middle plane (x = 0 in
    the object's frame) near either object pose: a reference that never grasped a toy there."""

    def __init__(self, gmm: GaussianMixtureModel, T_world_objs: list[np.ndarray], penalty: float) -> None:
        self.gmm, self.penalty = gmm, penalty
        self.T_obj_world = [torch.from_numpy(np.linalg.inv(T)) for T in T_world_objs]

    def __call__(self, q: Tensor, q_current: Tensor) -> Tensor:
        p_world = fk(q.double())[..., :, 3]  # (N, 4)
        middle = torch.zeros(q.shape[0], dtype=torch.bool)
        for T in self.T_obj_world:
            p_obj = p_world @ T.T  # (N, 4)
            middle |= (p_obj[:, 0].abs() < 0.002) & (p_obj[:, :3].norm(dim=-1) < 0.1)
        return self.gmm.c_conf(q.double()).double() + self.penalty * middle.double()


def test_an_aligned_grasp_above_the_typical_cost_is_tried_after_the_next_typical_grasps(
    gmm: GaussianMixtureModel,
) -> None:
    """With `typical_endpoint_cost`, ranked grasps with an endpoint above it wait while the next
    `max_grasps` grasps of the fixed order are screened: those under it come first (in that
    order), then the held ones by summed cost, then the rest; without it, the plain ranking."""
    grasps = grasps_for(CATALOG["blue_elephant"], robot_spheres("open"), PlannerConfig().grasp)
    T_obj = pose_matrix((0.55, 0.15, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4)))
    T_place = pose_matrix((0.45, -0.25, 0.0), (math.cos(1.1), 0.0, 0.0, math.sin(1.1)))
    averse = make_chooser(MiddleAverse(gmm, [T_obj, T_place], 100.0), endpoint_refiner(gmm))
    order = grasp_order(grasps)
    middle = [g for g in order if abs(float(grasps.T_obj_tcp[g, 0, 3])) < 1e-6]

    def primary(i: int) -> int:
        twin = grasps.twin(i)
        return i if twin is None else min(i, twin)

    def worst(pp: PickPlaceConfigs) -> float:
        return max(float(c.cost[c.index]) for c in pp.choices.values())

    def first(cfg: PlannerConfig, k: int) -> list[PickPlaceConfigs]:
        found = ordered_grasps(T_obj, T_place, grasps, HOME_T, averse, cfg, _Clock())
        return list(itertools.islice(found, k))

    plain = first(PlannerConfig(), 7)
    head = [g for g in order[:2] if g in middle]
    assert len(head) == 2 and {primary(pp.grasp_index) for pp in plain[:2]} == set(head)
    assert min(worst(pp) for pp in plain[:2]) > 100.0  # the preferred site is atypical here
    ceiling = 60.0
    assert all(worst(pp) < ceiling for pp in plain[2:6])  # the next four are not
    held = first(PlannerConfig(typical_endpoint_cost=ceiling), 7)
    assert [primary(pp.grasp_index) for pp in held[:4]] == order[2:6]
    assert [pp.grasp_index for pp in held[4:6]] == [pp.grasp_index for pp in plain[:2]]  # by summed cost
    assert primary(held[6].grasp_index) == order[6]


def test_aligned_placements_are_tried_in_order_of_their_pick_and_place_c_conf(
    gmm: GaussianMixtureModel,
) -> None:
    """With an endpoint cost the sampler's first `rank_placements` joint placements are sorted
    by the summed least c_conf of each object's pick and place over the preferred grasps (one
    representative for both ends); the raw baseline keeps the sampler's order."""
    from datafarm.planning.placements import joint_placements
    from datafarm.planning.symbolic import plan_skeletons, problem_from_scene
    from datafarm.tasks.scenes import sample_scene

    cfg = PlannerConfig()
    problem = problem_from_scene(sample_scene("tray", 7))
    skeleton = plan_skeletons(problem, cfg.search)[0]
    T_world_obj = joint_placements(problem, skeleton, cfg.placement, seed=0).T_world_obj
    top = min(len(T_world_obj), cfg.rank_placements)
    assert top >= 3
    totals = np.zeros(top)
    for a, (_, place) in enumerate(zip(skeleton[::2], skeleton[1::2], strict=True)):
        grasps = _movable_grasps(problem, place.obj, cfg)
        order = grasp_order(grasps)
        lead = [g for g in order if grasps.tilt[g] == grasps.tilt[order[0]]
                and abs(grasps.T_obj_tcp[g, 0, 3]) == abs(grasps.T_obj_tcp[order[0], 0, 3])]  # fmt: skip
        T_pick = torch.from_numpy(np.asarray(problem.poses[place.obj], dtype=np.float64))
        for k in range(top):
            best = np.inf
            for g in lead:  # brute force, one grasp at a time
                T_og = grasps.T_obj_tcp[g].double()
                c = ik_candidates(torch.stack([T_pick @ T_og, T_world_obj[k, a].double() @ T_og]))
                cc = torch.where(c.valid, gmm.c_conf(c.q), torch.inf)  # (2, 24)
                for twin in (False, True):
                    side = c.is_twin == twin
                    best = min(best, float(cc[0][side].min()) + float(cc[1][side].min()))
            totals[k] += best
    assert np.isfinite(totals).all()
    expected = [int(k) for k in np.argsort(totals, kind="stable")][: cfg.max_placements]
    aligned = make_chooser(endpoint_cost(gmm))
    assert placement_order(problem, skeleton, T_world_obj, aligned, cfg) == expected
    assert expected != list(range(cfg.max_placements))  # this scene's ranking changes the order
    assert placement_order(problem, skeleton, T_world_obj, make_chooser(None), cfg) == [0, 1, 2]
