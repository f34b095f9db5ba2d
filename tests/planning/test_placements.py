"""Joint placements: footprints, containment, non-overlap, the table spot, piles, and the
point of sampling jointly (a greedy centre-first baseline fails where joint sampling fits)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from datafarm.planning.geometry import point_distances
from datafarm.planning.grasps import object_primitives
from datafarm.planning.placements import (
    PlacementConfig,
    PlacementSet,
    footprint_discs,
    greedy_placements,
    joint_placements,
)
from datafarm.planning.symbolic import Problem, plan_skeletons, problem_from_scene
from datafarm.tasks.objects import CATALOG
from datafarm.tasks.scenes import WorkspaceConfig, sample_scene

FAST = PlacementConfig(num_particles=128)


def _solve(
    task: str, seed: int, cfg: PlacementConfig = FAST, greedy: bool = False
) -> tuple[Problem, PlacementSet]:
    p = problem_from_scene(sample_scene(task, seed))
    skel = plan_skeletons(p)[seed % 2]
    fn = greedy_placements if greedy else joint_placements
    return p, fn(p, skel, cfg, seed=seed)


def _fine_discs(name: str, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fp = footprint_discs(CATALOG[name], spacing=0.004)
    return fp.centers @ T[:2, :2].T + T[:2, 3], fp.radii


def _min_gap(a: str, Ta: np.ndarray, b: str, Tb: np.ndarray) -> float:
    ca, ra = _fine_discs(a, Ta)
    cb, rb = _fine_discs(b, Tb)
    d = np.linalg.norm(ca[:, None] - cb[None], axis=-1) - ra[:, None] - rb[None]
    return float(d.min())


@pytest.mark.parametrize("name", ["blue_elephant", "brown_plush", "pink_plush", "banana"])
def test_footprint_discs_cover_the_object(name: str) -> None:
    kind = CATALOG[name]
    rng = np.random.default_rng(1)
    hx, hy = kind.footprint_half_extents
    pts = rng.uniform([-hx, -hy, 0.0], [hx, hy, kind.height], size=(20000, 3))
    inside = point_distances(torch.from_numpy(pts), object_primitives(kind)).amin(-1) < 0  # (N,)
    xy = pts[inside.numpy(), :2]
    assert len(xy) > 1000
    fp = footprint_discs(kind)
    covered = (np.linalg.norm(xy[:, None] - fp.centers[None], axis=-1) <= fp.radii[None] + 1e-9).any(-1)
    assert covered.all()


def _check_plate(p: Problem, res: PlacementSet, cfg: PlacementConfig) -> None:
    plate = CATALOG["plate"]
    T_plate = p.poses["plate"]
    for k in range(len(res)):
        T = res.T_world_obj[k].double().numpy()  # (3, 4, 4)
        names = [a.obj for a in res.actions]
        for i in range(3):
            rel = np.linalg.inv(T_plate) @ T[i]
            assert np.hypot(*rel[:2, 3]) < plate.inside.radius  # centre on the plate
            assert (
                abs(rel[2, 3] - plate.inside.floor_z) < 1e-6 and abs(rel[2, 2] - 1.0) < 1e-6
            )  # resting upright
            for j in range(i):
                assert _min_gap(names[i], T[i], names[j], T[j]) >= cfg.clearance - 0.003


def test_plate_joint_placements_fit_three_toys() -> None:
    p, res = _solve("plate", 0)
    assert len(res) == FAST.num_best and res.num_feasible >= len(res)
    assert bool((res.score[:-1] >= res.score[1:]).all())  # best first
    _check_plate(p, res, FAST)


def test_plate_joint_fits_where_greedy_centre_first_fails() -> None:
    seeds = range(1)
    joint = [len(_solve("plate", s)[1]) > 0 for s in seeds]
    greedy = [len(_solve("plate", s, greedy=True)[1]) > 0 for s in seeds]
    assert all(joint) and sum(greedy) < len(seeds)


@pytest.mark.slow
def test_plate_joint_vs_greedy_over_40_seeds() -> None:
    cfg = PlacementConfig(num_particles=256)
    seeds = range(40)
    joint_ok = greedy_ok = 0
    for s in seeds:
        p, res = _solve("plate", s, cfg)
        joint_ok += len(res) > 0
        if len(res):
            _check_plate(p, res, cfg)
        greedy_ok += len(_solve("plate", s, cfg, greedy=True)[1]) > 0
    assert joint_ok >= 0.95 * len(seeds)
    assert greedy_ok < joint_ok


def test_greedy_puts_the_first_toy_in_the_middle() -> None:
    cfg = PlacementConfig(num_particles=128, clearance=0.01)  # room enough for greedy to finish
    p, res = _solve("plate", 1, cfg, greedy=True)
    assert len(res) == 1
    first = np.linalg.inv(p.poses["plate"]) @ res.T_world_obj[0, 0].double().numpy()
    assert np.hypot(*first[:2, 3]) < 1e-3


def test_tray_banana_goes_to_a_free_table_spot_away_from_the_tray() -> None:
    ws = WorkspaceConfig()
    for seed in range(2):
        p, res = _solve("tray", seed)
        assert len(res) > 0 and res.actions[0].obj == "banana"
        T_b = res.T_world_obj[0, 0].double().numpy()
        assert ws.x_range[0] <= T_b[0, 3] <= ws.x_range[1] and ws.y_range[0] <= T_b[1, 3] <= ws.y_range[1]
        assert abs(T_b[2, 3]) < 1e-6  # on the table top
        # Away from the tray: every banana disc clears the tray's outer rectangle.
        c, r = _fine_discs("banana", T_b)
        rel = (c - p.poses["wooden_tray"][:2, 3]) @ p.poses["wooden_tray"][:2, :2]  # tray frame
        hx, hy = CATALOG["wooden_tray"].half_extents
        outside = np.hypot(np.maximum(np.abs(rel[:, 0]) - hx, 0), np.maximum(np.abs(rel[:, 1]) - hy, 0))
        assert float((outside - r).min()) >= FAST.container_clearance - 0.02  # tray discs are coarse
        # The toys lie inside the tray walls, apart from each other.
        tray_in = CATALOG["wooden_tray"].inside
        for k in (1, 2):
            rel_t = np.linalg.inv(p.poses["wooden_tray"]) @ res.T_world_obj[0, k].double().numpy()
            assert abs(rel_t[0, 3]) < tray_in.half_extents[0] and abs(rel_t[1, 3]) < tray_in.half_extents[1]
        names = [a.obj for a in res.actions]
        T = res.T_world_obj[0].double().numpy()
        assert _min_gap(names[1], T[1], names[2], T[2]) >= FAST.clearance - 0.003
        # Nothing placed overlaps the toys still waiting on the table when the banana lands.
        for toy in ("pink_plush", "brown_plush"):
            assert _min_gap("banana", T_b, toy, p.poses[toy]) >= FAST.clearance - 0.003


def test_sort_places_in_the_right_bowls_and_piles_toys() -> None:
    p, res = _solve("sort", 0)
    assert len(res) > 0
    for k in range(len(res)):
        for a, T in zip(res.actions, res.T_world_obj[k].double().numpy(), strict=True):
            rel = np.linalg.inv(p.poses[a.region]) @ T
            assert np.hypot(*rel[:2, 3]) < CATALOG[a.region].inside.radius
            assert rel[2, 3] >= CATALOG[a.region].inside.floor_z - 1e-6
    # Two toys do not fit side by side in one bowl: the later one rests on the earlier one ...
    toys = [i for i, a in enumerate(res.actions) if a.region == "blue_bowl"]
    z = res.T_world_obj[:, toys, 2, 3]  # (K, 2)
    assert bool((z[:, 1] - z[:, 0] > 0.05).any())
    # ... and the arrangements with the least overlap come first (a toy dropped onto the middle
    # of the other rolls off it, over the rim): footprint gaps fall with the rank.
    names = [res.actions[i].obj for i in toys]
    T = res.T_world_obj.double().numpy()
    gaps = np.array([_min_gap(names[0], T[k, toys[0]], names[1], T[k, toys[1]]) for k in range(len(res))])
    assert np.all(np.diff(gaps) <= 0.003), gaps
    assert gaps[0] > gaps[-1] + 0.01, gaps


def test_placements_are_deterministic() -> None:
    cfg = PlacementConfig(num_particles=64, num_best=4)
    _, a = _solve("plate", 2, cfg)
    _, b = _solve("plate", 2, cfg)
    assert torch.equal(a.xy_yaw, b.xy_yaw) and torch.equal(a.score, b.score)
    assert math.isfinite(float(a.score[0]))
