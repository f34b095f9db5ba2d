"""Robot-sphere collision distances against MuJoCo's own narrow phase, and their gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from datafarm.planning import (
    collision_cost,
    in_collision,
    make_primitives,
    robot_scene_distance,
    table_halfspace,
)
from datafarm.planning.collision import scene_distances, self_distance
from datafarm.planning.geometry import sphere_distances
from datafarm.robot import HOME, ik
from datafarm.robot.spheres import robot_spheres
from tests.planning import mujoco_check as mc


@pytest.fixture(scope="module")
def station() -> mc.Station:
    return mc.make_station()


def _conservative_counts(station: mc.Station, n: int, seed: int) -> tuple[int, int, int]:
    """(sphere-free trials, of them MuJoCo-free, MuJoCo-free trials) over n obstacle trials."""
    trials = mc.obstacle_trials(station, np.random.default_rng(seed), n)
    free = mc.sphere_min_distances(trials) > 0
    mj_free = np.array([t[3] >= 0 for t in trials])
    return int(free.sum()), int((free & mj_free).sum()), int(mj_free.sum())


def test_spheres_free_means_mujoco_free_near_obstacles(station: mc.Station) -> None:
    free, agree, mj_free = _conservative_counts(station, 400, seed=1)
    assert free >= 60  # enough free cases to mean something
    assert agree == free  # conservative: 100 %
    assert free >= 0.3 * mj_free  # and not hopelessly fat near contact


@pytest.mark.slow
def test_spheres_free_means_mujoco_free_many(station: mc.Station) -> None:
    free, agree, _ = _conservative_counts(station, 5000, seed=2)
    assert free >= 600 and agree == free


def test_table_free_means_mujoco_free(station: mc.Station) -> None:
    rng = np.random.default_rng(3)
    q = mc.random_q(rng, 400)
    d = robot_scene_distance(torch.from_numpy(q), make_primitives(halfspaces=[table_halfspace()]))
    sphere_free = (d.amin(dim=(-1, -2)) > 0).numpy()
    mj_free = np.array([mc.table_distance(station, qi, int(rng.integers(9))) >= 0 for qi in q])
    assert sphere_free.sum() > 100
    assert np.all(mj_free[sphere_free])


def test_self_free_means_mujoco_free(station: mc.Station) -> None:
    """Where the checked sphere pairs are free, MuJoCo finds no contact between those links."""
    rng = np.random.default_rng(4)
    q = mc.random_q(rng, 300)
    free = (self_distance(torch.from_numpy(q)) > 0).all(dim=-1).numpy()
    pairs = mc.checked_link_pairs(station)
    for qi in q[free]:
        mc.set_robot(station, qi, 0)
        for ga, gb in pairs:
            assert mc.min_distance(station, ga, gb) >= 0


GRASP_HEIGHTS = (0.02, 0.03, 0.04, 0.05, 0.06)


def _topdown_grasps(n: int, height: float, rng: np.random.Generator) -> torch.Tensor:
    """TCP poses `height` above the table, pointing straight down, random place and yaw: (n, 4, 4)."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    T = torch.zeros(n, 4, 4, dtype=torch.float64)
    c, s = torch.from_numpy(np.cos(yaw)), torch.from_numpy(np.sin(yaw))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1], T[:, 2, 2], T[:, 3, 3] = c, s, s, -c, -1.0, 1.0
    T[:, :2, 3] = torch.from_numpy(rng.uniform([0.35, -0.3], [0.7, 0.3], size=(n, 2)))
    T[:, 2, 3] = height
    return T


def grasp_free_rates(station: mc.Station, n: int, seed: int) -> dict[str, float]:
    """Table-free shares of the IK solutions of n top-down grasps per TCP height (GRASP_HEIGHTS).

    The task objects (plush toys 6-10 cm tall, a banana 3-4 cm thick) are grasped top-down with the
    TCP near their mid-height, 2-6 cm above the table, with the gripper open. Per height h (cm):
    mujoco_free_h: MuJoCo's verdict (gripper open); open_given_mujoco_h: the share of those that
    robot_spheres("open") also calls free; violations_h: poses the spheres call free but MuJoCo
    does not (must be 0).
    """
    rng = np.random.default_rng(seed)
    table = make_primitives(halfspaces=[table_halfspace()])
    spheres = robot_spheres("open")
    rates: dict[str, float] = {}
    for h in GRASP_HEIGHTS:
        q, valid = ik(_topdown_grasps(n, h, rng))
        q = q[valid]  # (M, 7)
        mj = torch.tensor([mc.table_distance(station, qi.numpy(), 0) >= 0 for qi in q])
        free = robot_scene_distance(q, table, spheres).amin(dim=(-1, -2)) > 0
        cm = round(h * 100)
        rates[f"solutions_{cm}cm"] = float(q.shape[0])
        rates[f"mujoco_free_{cm}cm"] = float(mj.double().mean())
        rates[f"open_given_mujoco_{cm}cm"] = float(free[mj].double().mean()) if mj.any() else float("nan")
        rates[f"violations_{cm}cm"] = float((free & ~mj).sum())
    return rates


def test_topdown_grasps_free_of_the_table(station: mc.Station) -> None:
    rates = grasp_free_rates(station, 12, seed=5)
    assert all(rates[f"violations_{round(h * 100)}cm"] == 0 for h in GRASP_HEIGHTS)
    for cm in (3, 4, 5, 6):
        assert rates[f"solutions_{cm}cm"] > 80
        assert rates[f"mujoco_free_{cm}cm"] > 0.9  # the open pads end 2.0 cm below the TCP
        # the open fingertip spheres stick out at most 6 mm, so from 3 cm nearly all are kept
        assert rates[f"open_given_mujoco_{cm}cm"] >= 0.9
    # at 2 cm the pads sit 0.3 mm above the table: MuJoCo's "free" is a hair, the spheres' is not
    assert rates["open_given_mujoco_2cm"] < 0.5 or math.isnan(rates["open_given_mujoco_2cm"])


def test_scene_distances_match_the_generic_sdfs(rng: np.random.Generator) -> None:
    """The fast per-type kernel gives the numbers of geometry.sphere_distances, batched scenes too."""
    eye = torch.eye(4, dtype=torch.float64)
    T = eye.clone()
    T[:3, :3] = torch.from_numpy(mc._random_rotation(rng))
    T[:3, 3] = torch.tensor([0.5, 0.1, 0.2])
    prims = make_primitives(
        boxes=[(T, torch.tensor([0.05, 0.03, 0.1]))],
        cylinders=[(T, 0.04, 0.08), (eye, 0.1, 0.02)],
        spheres=[(torch.tensor([0.45, 0.0, 0.35]), 0.08)],
        capsules=[(torch.tensor([0.3, -0.2, 0.3]), torch.tensor([0.3, 0.2, 0.3]), 0.03)],
        halfspaces=[table_halfspace(0.05)],
    )
    centers = torch.from_numpy(rng.uniform([0.2, -0.3, -0.1], [0.8, 0.3, 0.5], size=(6, 50, 3)))
    radii = torch.from_numpy(rng.uniform(0.005, 0.05, 50))
    np.testing.assert_allclose(
        scene_distances(centers, radii, prims), sphere_distances(centers, radii, prims), atol=1e-12
    )
    batched = mc.stack_primitives([prims] * 6)  # one scene per leading index
    np.testing.assert_allclose(
        scene_distances(centers, radii, batched), sphere_distances(centers, radii, batched), atol=1e-12
    )


def test_table_ignored_for_mounted_links() -> None:
    s = robot_spheres()
    d = robot_scene_distance(torch.tensor(np.array(HOME)), make_primitives(halfspaces=[table_halfspace(0.5)]))
    mounted = s.link_index <= 1
    assert torch.isinf(d[mounted]).all() and torch.isfinite(d[~mounted]).all()


def test_cost_and_flags() -> None:
    q = torch.tensor(np.array(HOME)).repeat(2, 1)
    q[1, 1] = 1.5  # shoulder pitched forward: the arm goes through a table raised to z = 0.1
    table = make_primitives(halfspaces=[table_halfspace(0.1)])
    flags = in_collision(q, table)
    assert flags.tolist() == [False, True]
    cost = collision_cost(q, table, margin=0.01)
    assert cost[0] == 0.0 and cost[1] > 0.0


def test_cost_gradcheck() -> None:
    prims = make_primitives(
        spheres=[(torch.tensor([0.45, 0.0, 0.35]), 0.08)],
        capsules=[(torch.tensor([0.3, -0.2, 0.3]), torch.tensor([0.3, 0.2, 0.3]), 0.03)],
        halfspaces=[table_halfspace(0.25)],
    )
    q = torch.tensor(np.array(HOME), dtype=torch.float64).requires_grad_(True)
    assert collision_cost(q, prims, margin=0.05) > 0
    assert torch.autograd.gradcheck(lambda x: collision_cost(x, prims, margin=0.05), (q,))
    q32 = q.detach().float().requires_grad_(True)
    collision_cost(q32, prims, margin=0.05).backward()
    assert q32.grad is not None and torch.isfinite(q32.grad).all()
