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
from datafarm.planning.collision import self_distance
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


def _topdown_grasps(n: int, rng: np.random.Generator) -> torch.Tensor:
    """TCP poses 1-5 cm above the table, pointing straight down, random yaw: (n, 4, 4)."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    T = torch.zeros(n, 4, 4, dtype=torch.float64)
    c, s = torch.from_numpy(np.cos(yaw)), torch.from_numpy(np.sin(yaw))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1], T[:, 2, 2], T[:, 3, 3] = c, s, s, -c, -1.0, 1.0
    T[:, :3, 3] = torch.from_numpy(rng.uniform([0.35, -0.3, 0.01], [0.7, 0.3, 0.05], size=(n, 3)))
    return T


def grasp_free_rates(station: mc.Station, n: int, seed: int) -> dict[str, float]:
    """Shares of the IK solutions of n top-down grasps that are free of the table.

    mujoco_free: MuJoCo with the gripper open; free_open / free_any: the spheres of
    robot_spheres("open") / robot_spheres("any"); *_given_mujoco: among the MuJoCo-free ones.
    """
    T = _topdown_grasps(n, np.random.default_rng(seed))
    q, valid = ik(T)
    q = q[valid]  # (M, 7)
    mj = torch.tensor([mc.table_distance(station, qi.numpy(), 0) >= 0 for qi in q])
    table = make_primitives(halfspaces=[table_halfspace()])
    rates = {"solutions": float(q.shape[0]), "mujoco_free": float(mj.double().mean())}
    for gripper in ("open", "any"):
        free = robot_scene_distance(q, table, robot_spheres(gripper)).amin(dim=(-1, -2)) > 0
        rates[f"free_{gripper}"] = float(free.double().mean())
        rates[f"free_{gripper}_given_mujoco"] = float(free[mj].double().mean())
        rates[f"violations_{gripper}"] = float((free & ~mj).sum())
    return rates


def test_topdown_grasps_free_of_the_table(station: mc.Station) -> None:
    rates = grasp_free_rates(station, 40, seed=5)
    assert rates["solutions"] > 300
    assert rates["violations_open"] == 0 and rates["violations_any"] == 0
    # The open fingertips end 2 cm below the TCP, so MuJoCo itself finds table contact for about
    # a quarter of these poses; the spheres stick out up to ~1.5 cm further (bulge + slack), which
    # costs the poses with the TCP below ~3.5 cm (measured: ~46 % of the MuJoCo-free ones kept).
    assert 0.6 < rates["mujoco_free"] < 0.9
    assert rates["free_open_given_mujoco"] > 0.35
    assert rates["free_any"] <= rates["free_open"]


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
