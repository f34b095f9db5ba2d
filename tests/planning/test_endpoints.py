"""IK candidates with the pi-twin, the FK check, and the endpoint-choice seam."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.planning.endpoints import (
    choose_endpoint,
    fk_check,
    ik_candidates,
    nearest_cost,
    raw_choice,
    twin_pose,
)
from datafarm.planning.grasps import GraspConfig, object_grasps, world_tcp_poses
from datafarm.planning.symbolic import pose_matrix
from datafarm.robot import HOME, fk
from datafarm.tasks.objects import CATALOG

HOME_T = torch.tensor(np.array(HOME), dtype=torch.float64)


def _grasp_poses() -> torch.Tensor:
    """Top-down TCP poses (2, 4, 4) for a toy at two spots on the table."""
    g = object_grasps(
        CATALOG["brown_plush"], GraspConfig(offsets=(0.0,), height_offsets=(0.0,), tilts_deg=(0.0,))
    )
    T_objs = [
        pose_matrix((0.55, y, 0.0), (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)))
        for y, a in ((0.1, 0.3), (-0.2, 2.0))
    ]
    return torch.stack([world_tcp_poses(torch.from_numpy(T), g.T_obj_tcp)[0] for T in T_objs])


def test_candidates_of_pose_and_twin_pass_the_fk_check() -> None:
    T = _grasp_poses()
    cand = ik_candidates(T)
    assert cand.q.shape == (2, 24, 7) and cand.valid.shape == (2, 24)
    assert torch.equal(cand.is_twin, torch.arange(24) >= 12)
    assert int(cand.valid[:, :12].sum()) >= 12 and int(cand.valid[:, 12:].sum()) >= 12
    for b in range(2):
        for n in torch.nonzero(cand.valid[b])[:, 0].tolist():
            target = twin_pose(T[b]) if cand.is_twin[n] else T[b]
            err = fk(cand.q[b, n]) - target
            assert float(err[:3, 3].norm()) < 0.005 and float(err[:3, :3].abs().max()) < 0.05


def test_twin_pose_is_rotated_pi_about_the_approach_axis() -> None:
    T = _grasp_poses()[0]
    Tt = twin_pose(T)
    torch.testing.assert_close(Tt[:3, 2], T[:3, 2])
    torch.testing.assert_close(Tt[:3, :2], -T[:3, :2])
    torch.testing.assert_close(twin_pose(Tt), T)


def test_fk_check_rejects_poses_off_by_more_than_the_tolerance() -> None:
    q = HOME_T[None]
    T = fk(HOME_T)
    assert bool(fk_check(q, T).all())
    moved = T.clone()
    moved[0, 3] += 0.006
    assert not bool(fk_check(q, moved).any())
    c, s = math.cos(0.06), math.sin(0.06)
    turned = T.clone()
    turned[:3, :3] = T[:3, :3] @ torch.tensor(
        [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    assert not bool(fk_check(q, turned).any())
    turned[:3, :3] = T[:3, :3] @ torch.tensor(
        [[math.cos(0.04), -math.sin(0.04), 0.0], [math.sin(0.04), math.cos(0.04), 0.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    assert bool(fk_check(q, turned).all())


def test_raw_choice_is_the_nearest_valid_candidate_of_the_given_pose() -> None:
    T = _grasp_poses()
    cand = ik_candidates(T)
    q_current = HOME_T
    for b in range(2):
        choice = raw_choice(cand.q[b], cand.valid[b], q_current, cand.is_twin)
        assert choice is not None and not choice.twin and bool(cand.valid[b, choice.index])
        d = (cand.q[b] - q_current).norm(dim=-1)
        own = cand.valid[b] & ~cand.is_twin
        assert choice.index == int(torch.where(own, d, torch.inf).argmin())
        assert int(choice.ranks[choice.index]) == 0 and bool((choice.ranks[~own] == -1).all())
        ranked = choice.cost[own]
        assert sorted(choice.ranks[own].tolist()) == list(range(int(own.sum())))
        assert bool((ranked >= choice.cost[choice.index]).all())


def test_fk_failing_candidates_are_never_chosen() -> None:
    T = _grasp_poses()[:1]
    cand = ik_candidates(T)
    q = cand.q[0].clone()
    # Corrupt the nearest candidate so it no longer reaches the pose: the FK check drops it.
    nearest = raw_choice(q, cand.valid[0], HOME_T, cand.is_twin)
    assert nearest is not None
    q[nearest.index, 0] += 0.3
    valid = cand.valid[0] & fk_check(q[None], T)[0]
    assert not bool(valid[nearest.index])
    again = raw_choice(q, valid, HOME_T, cand.is_twin)
    assert again is not None and again.index != nearest.index and bool(valid[again.index])
    # A cost that would love the corrupted candidate still cannot pick it.
    lure = lambda qs, qc: (qs - q[nearest.index]).norm(dim=-1)  # noqa: E731
    pick = choose_endpoint(q, valid, HOME_T, lure, cand.is_twin)
    assert pick is not None and pick.index != nearest.index


def test_custom_chooser_may_take_the_twin() -> None:
    T = _grasp_poses()[:1]
    cand = ik_candidates(T)
    twin_valid = torch.nonzero(cand.valid[0] & cand.is_twin)[:, 0]
    target = cand.q[0, int(twin_valid[0])]
    prefer = lambda qs, qc: (qs - target).norm(dim=-1)  # noqa: E731
    pick = choose_endpoint(cand.q[0], cand.valid[0], HOME_T, prefer, cand.is_twin)
    assert pick is not None and pick.twin and pick.index == int(twin_valid[0])
    no_twin = choose_endpoint(cand.q[0], cand.valid[0], HOME_T, prefer, cand.is_twin, allow_twin=False)
    assert no_twin is not None and not no_twin.twin


def test_weighted_nearest_and_edge_cases() -> None:
    q = torch.stack(
        [HOME_T + torch.tensor([0.5, 0, 0, 0, 0, 0, 0.0]), HOME_T + torch.tensor([0, 0, 0, 0, 0, 0, 0.6])]
    )
    valid = torch.tensor([True, True])
    assert raw_choice(q, valid, HOME_T).index == 0
    w = torch.tensor([4.0, 1, 1, 1, 1, 1, 1])
    assert raw_choice(q, valid, HOME_T, weights=w).index == 1
    torch.testing.assert_close(nearest_cost(w)(q, HOME_T), torch.tensor([1.0, 0.6], dtype=torch.float64))
    assert raw_choice(q, torch.tensor([False, False]), HOME_T) is None
    with pytest.raises(InputError, match="valid"):
        raw_choice(q, torch.tensor([1, 1]), HOME_T)
    with pytest.raises(InputError, match="q_current"):
        raw_choice(q, valid, HOME_T[:6])
