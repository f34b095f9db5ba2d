"""Grasps from object geometry: twins, approach directions, widths, pre-grasp/lift, filtering."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.planning.grasps import (
    GRIPPER_MAX_WIDTH,
    GraspConfig,
    filter_grasps,
    finger_support_clearance,
    gripper_clearance,
    lift_poses,
    object_grasps,
    pregrasp_poses,
    world_tcp_poses,
)
from datafarm.planning.symbolic import pose_matrix
from datafarm.robot.kinematics import chain_arrays
from datafarm.robot.spheres import finger_sweep, robot_spheres
from datafarm.tasks.objects import CATALOG

MOVABLE = ("blue_elephant", "brown_plush", "pink_plush", "banana")
DOWN = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)


@pytest.mark.parametrize("name", MOVABLE)
def test_twins_are_pi_apart_about_the_approach_axis(name: str) -> None:
    g = object_grasps(CATALOG[name])
    idx = torch.arange(len(g))
    assert torch.equal(g.twin_index[g.twin_index], idx)
    T, Tt = g.T_obj_tcp, g.T_obj_tcp[g.twin_index]
    R_rel = T[:, :3, :3].transpose(-1, -2) @ Tt[:, :3, :3]  # twin in the grasp's own frame
    Rz_pi = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(R_rel, Rz_pi.expand_as(R_rel), atol=1e-12, rtol=0)
    torch.testing.assert_close(T[:, :3, 3], Tt[:, :3, 3])  # same TCP point
    assert g.twin(3) == 2 and g.twin(2) == 3


@pytest.mark.parametrize("name", MOVABLE)
def test_approach_axis_and_closing_axis(name: str) -> None:
    g = object_grasps(CATALOG[name])
    z, y = g.T_obj_tcp[:, :3, 2], g.T_obj_tcp[:, :3, 1]
    top = g.tilt == 0
    assert int(top.sum()) > 0
    torch.testing.assert_close(z[top], DOWN.expand_as(z[top]), atol=1e-12, rtol=0)
    # Tilted grasps lean by |tilt| from straight down; the closing axis stays horizontal.
    angle = torch.acos((z @ DOWN).clamp(-1, 1))
    torch.testing.assert_close(angle, g.tilt.abs(), atol=1e-9, rtol=0)
    assert float(y[:, 2].abs().max()) < 1e-12
    tilted = g.tilt[~top].abs()
    assert float(tilted.min()) >= math.radians(20) - 1e-9 and float(tilted.max()) <= math.radians(40) + 1e-9


def test_toy_closing_axis_crosses_the_body() -> None:
    g = object_grasps(CATALOG["brown_plush"])
    y = g.T_obj_tcp[:, :3, 1]
    torch.testing.assert_close(y[:, 1].abs(), torch.ones(len(g), dtype=torch.float64))  # along object y
    h = CATALOG["brown_plush"].body_half_length
    assert float(g.T_obj_tcp[:, 0, 3].abs().max()) <= h + 1e-12  # on the straight part


@pytest.mark.parametrize("name", MOVABLE)
def test_widths_fit_the_gripper(name: str) -> None:
    g = object_grasps(CATALOG[name])
    assert float(g.width.max()) <= GRIPPER_MAX_WIDTH
    assert bool((g.open_width >= g.width).all()) and float(g.open_width.max()) <= GRIPPER_MAX_WIDTH
    torch.testing.assert_close(g.width, torch.full_like(g.width, CATALOG[name].grasp_width))


def test_world_pregrasp_and_lift_poses() -> None:
    g = object_grasps(CATALOG["pink_plush"], GraspConfig(tilts_deg=(0.0,)))
    T_world_obj = torch.from_numpy(pose_matrix((0.5, 0.1, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4))))
    T = world_tcp_poses(T_world_obj, g.T_obj_tcp)  # (G, 4, 4)
    assert T.shape == (len(g), 4, 4)
    torch.testing.assert_close(T[:, :3, 2], DOWN.expand(len(g), 3), atol=1e-12, rtol=0)  # still top-down
    pre = pregrasp_poses(T, 0.10)
    torch.testing.assert_close(pre[:, 2, 3] - T[:, 2, 3], torch.full((len(g),), 0.10, dtype=torch.float64))
    torch.testing.assert_close(pre[:, :3, :3], T[:, :3, :3])
    up = lift_poses(T, 0.07)
    torch.testing.assert_close(
        up[:, :3, 3] - T[:, :3, 3], torch.tensor([0.0, 0.0, 0.07], dtype=torch.float64).expand(len(g), 3)
    )


def test_containers_have_no_grasps() -> None:
    with pytest.raises(InputError, match="not movable"):
        object_grasps(CATALOG["plate"])


def test_filter_drops_grasps_whose_gripper_hits_the_head() -> None:
    kind = CATALOG["blue_elephant"]
    spheres = robot_spheres("open")
    g = object_grasps(kind)
    clearance = gripper_clearance(g, kind, spheres)
    kept = filter_grasps(g, kind, spheres)
    assert 0 < len(kept) < len(g)
    # Leaning over the head (+x side of the toy) collides; leaning away from it is clear.
    over_head = (g.tilt > math.radians(35)) & (g.T_obj_tcp[:, 0, 3] >= 0.0)
    assert bool((clearance[over_head] < 0).all())
    away = (g.tilt < -math.radians(25)) & (g.T_obj_tcp[:, 0, 3] < 0.0)
    assert bool((clearance[away] >= 0).all())
    # Links stay consistent: a twin is kept only with its partner.
    linked = kept.twin_index >= 0
    assert torch.equal(kept.twin_index[kept.twin_index[linked]], torch.nonzero(linked)[:, 0])
    assert bool((gripper_clearance(kept, kind, spheres) >= 0).all())
    assert np.isfinite(clearance.numpy()).all()


def _one_site(height: float, tilts_deg: tuple[float, ...]) -> GraspConfig:
    """Grasps at the body's middle only, the TCP `height` above its axis."""
    return GraspConfig(offsets=(0.0,), height_offsets=(height,), tilts_deg=tilts_deg)


def test_finger_support_clearance_follows_the_closing_pads() -> None:
    """Top-down, the lowest finger point is the pad tip at the first swept posture past the
    grasp's width; tilting about the closing axis lowers one pad edge by its half-width x sin."""
    sweep = finger_sweep()
    tip_depth = sweep.tip_depth(chain_arrays().T_gripper_tcp)  # below the TCP
    assert np.all(np.diff(sweep.opening) < 0)
    assert sweep.opening[0] == pytest.approx(GRIPPER_MAX_WIDTH, abs=1e-3)
    assert tip_depth[0] == pytest.approx(0.0197, abs=5e-4)  # open: the shallowest
    assert tip_depth.max() == pytest.approx(0.0329, abs=5e-4)
    g = object_grasps(CATALOG["pink_plush"], _one_site(0.0, (0.0, 20.0)))
    width = float(g.width[0])
    past = int(np.sum(sweep.opening >= width))  # the first posture at or past the width
    h = g.T_obj_tcp[:, 2, 3].numpy()
    clearance = finger_support_clearance(g).numpy()
    top_down = g.tilt.numpy() == 0.0
    np.testing.assert_allclose(clearance[top_down], h[top_down] - tip_depth[past], atol=1e-6)
    tilt = math.radians(20.0)
    lower = clearance[~top_down] - (h[~top_down] - tip_depth[past] * math.cos(tilt))
    assert np.all(lower < -0.003)  # the pad's outer edge (x = +-1.1 cm) dips 3.8 mm more
    # Raised by 1 cm, the same grasps clear the plane by 1 cm more.
    g_up = object_grasps(CATALOG["pink_plush"], _one_site(0.01, (0.0, 20.0)))
    np.testing.assert_allclose(finger_support_clearance(g_up).numpy(), clearance + 0.01, atol=1e-9)


def test_every_movable_object_keeps_grasps_whose_closing_fingers_clear_the_table() -> None:
    """The planner's grasp filter leaves grasps for every object, all clear of the support by the
    margin; the low tilted plush grasp that drove a pad into the table in tray seed 4 is dropped."""
    from datafarm.planning.symbolic import problem_from_scene
    from datafarm.planning.tamp import PlannerConfig, _movable_grasps
    from datafarm.tasks.scenes import sample_scene

    cfg = PlannerConfig()
    problems = [problem_from_scene(sample_scene(task, 0)) for task in ("sort", "tray")]
    for name in MOVABLE:
        problem = next(p for p in problems if name in p.poses)
        kept = _movable_grasps(problem, name, cfg)
        assert len(kept) >= 16, name  # the banana keeps 24, the toys 52-83
        assert bool((finger_support_clearance(kept) >= cfg.finger_clearance).all())
    g = object_grasps(CATALOG["pink_plush"], _one_site(0.0, (20.0,)))
    assert float(g.T_obj_tcp[0, 2, 3]) >= cfg.min_tcp_height  # the old filter admitted it
    assert float(finger_support_clearance(g)[0]) < 0.0
