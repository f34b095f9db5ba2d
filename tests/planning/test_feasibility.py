"""The fine-resolution feasibility check: each violation kind on hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.planning.collision import self_distance
from datafarm.planning.feasibility import (
    attached_box,
    check_trajectory,
    collision_times,
    object_arm_distance,
    object_arm_distance_broad,
    object_centers,
    object_scene_distance,
    object_scene_hinge_broad,
    robot_scene_hits,
    scene_distance_from_centers,
    scene_hinge_broad,
    self_distance_broad,
)
from datafarm.planning.geometry import make_primitives, table_halfspace
from datafarm.planning.timing import TimedTrajectory
from datafarm.robot import HOME, LIMITS, fk
from datafarm.robot.kinematics import fk_links
from datafarm.robot.spheres import robot_spheres, self_collision_pairs, spheres_in_base

HOME_NP = np.asarray(HOME)
TABLE = make_primitives(halfspaces=[table_halfspace()])


def timed(q_of_t, duration: float, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Samples (t (n,), q (n, 7)) of q_of_t(t) -> (7,) over [0, duration]."""
    t = np.linspace(0.0, duration, n)
    return t, np.stack([q_of_t(s) for s in t])


def joint_motion(j: int, f) -> callable:
    def q(s: float) -> np.ndarray:
        out = HOME_NP.copy()
        out[j] += f(s)
        return out

    return q


def box(center: list[float], half: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor(center, dtype=torch.float64)
    return T, torch.tensor(half, dtype=torch.float64)


def kinds(report) -> set[str]:
    return {v.kind for v in report.violations}


def test_slow_motion_is_feasible() -> None:
    t, q = timed(joint_motion(0, lambda s: 0.3 * (1 - np.cos(np.pi * s / 3)) / 2), 3.0)
    r = check_trajectory(q, t, TABLE)
    assert r.feasible and r.violation is None and r.violations == ()
    assert 0 < r.max_velocity_ratio < 0.1 and r.max_acceleration_ratio < 0.05
    assert r.min_scene_distance > 0.05 and r.min_self_distance > 0
    assert r.num_derivative_samples >= 1500  # 3 s at <= 2 ms


def test_position_limit() -> None:
    q_max7 = LIMITS.q_max[6]
    t, q = timed(joint_motion(6, lambda s: 1.8 * s), 2.0)  # the wrist turns past its upper limit
    r = check_trajectory(q, t, TABLE)
    assert r.violation is not None and r.violation.kind == "position" and r.violation.index == 6
    assert r.violation.limit == pytest.approx(q_max7)
    assert r.violation.time == pytest.approx((q_max7 - HOME_NP[6]) / 1.8, abs=0.02)


def test_velocity_limit_only() -> None:
    t, q = timed(joint_motion(0, lambda s: 3.0 * s), 0.2)  # 3 rad/s > 2.175, no acceleration
    r = check_trajectory(q, t, TABLE)
    assert kinds(r) == {"velocity"} and r.violation.index == 0
    assert r.max_velocity_ratio == pytest.approx(3.0 / 2.175, rel=1e-6)


def test_acceleration_limit_only() -> None:
    t, q = timed(joint_motion(1, lambda s: 0.5 * 20.0 * s**2), 0.05)  # 20 rad/s^2 > 7.5, v <= 1
    r = check_trajectory(q, t, TABLE)
    assert kinds(r) == {"acceleration"} and r.violation.index == 1
    assert r.max_acceleration_ratio == pytest.approx(20.0 / 7.5, rel=1e-3)


def test_jerk_reported_and_checked_on_request() -> None:
    t, q = timed(joint_motion(0, lambda s: 9000.0 * s**3 / 6), 0.01, n=50)  # 9000 rad/s^3 > 7500
    plain = check_trajectory(q, t, TABLE, dt_check=0.0005)
    assert "jerk" not in kinds(plain) and plain.max_jerk_ratio == pytest.approx(1.2, rel=1e-3)
    strict = check_trajectory(q, t, TABLE, dt_check=0.0005, check_jerk=True)
    assert "jerk" in kinds(strict)


def test_scene_collision_names_sphere_and_primitive() -> None:
    p_tcp = fk(torch.tensor(HOME_NP))[:3, 3]
    scene = make_primitives(
        boxes=[box([float(p_tcp[0]), -0.3, float(p_tcp[2])], [0.05, 0.05, 0.05])],
        halfspaces=[table_halfspace()],
    )
    t, q = timed(joint_motion(0, lambda s: -0.8 * s), 2.0)  # sweep the TCP toward -y through the box
    r = check_trajectory(q, t, scene)
    assert r.violation is not None and r.violation.kind == "scene_collision"
    assert r.violation.other == 0  # the box column, not the table
    assert 0.5 < r.violation.time < 2.0 and r.min_scene_distance < 0
    # the same motion without the box is fine
    assert check_trajectory(q, t, TABLE).feasible


def test_self_collision() -> None:
    t, q = timed(joint_motion(5, lambda s: -HOME_NP[5] * s), 10.0)  # joint 6 down to 0: hand hits forearm
    r = check_trajectory(q, t, TABLE)
    assert r.violation is not None and r.violation.kind == "self_collision"
    assert r.violation.index != r.violation.other and r.min_self_distance < 0


def test_self_distance_broad_phase_is_exact() -> None:
    sph = robot_spheres()
    gen = torch.Generator().manual_seed(0)
    q = torch.tensor(HOME_NP) + 0.8 * torch.randn(200, 7, generator=gen, dtype=torch.float64)
    ref = self_distance(q, sph)  # (N, Q) in self_collision_pairs order
    d, n, k = self_distance_broad(spheres_in_base(fk_links(q), sph), sph, 0.05)
    from datafarm.planning.feasibility import _link_bounds

    lookup = {tuple(p): i for i, p in enumerate(self_collision_pairs(sph).tolist())}
    orig = torch.tensor([lookup[tuple(p)] for p in _link_bounds(sph).pairs.tolist()])
    assert torch.allclose(d, ref[n, orig[k]])
    covered = torch.zeros_like(ref, dtype=torch.bool)
    covered[n, orig[k]] = True
    assert bool(covered[ref < 0.05].all())  # no pair within the margin is skipped
    assert len(d) < 0.6 * ref.numel()


def test_held_object_collision_and_support() -> None:
    T_tcp_obj = torch.eye(4, dtype=torch.float64)
    T_tcp_obj[2, 3] = 0.10  # object 10 cm further along the TCP's approach axis (down at HOME)
    q0 = HOME_NP.copy()
    p_obj = fk(torch.tensor(q0)) @ T_tcp_obj
    z_obj = float(p_obj[2, 3])
    obj = attached_box(T_tcp_obj, [0.03, 0.03, 0.03])
    # a plate under the object, clear of the robot itself
    plate = box([float(p_obj[0, 3]), 0.0, z_obj - 0.04], [0.08, 0.08, 0.01])
    scene = make_primitives(boxes=[plate], halfspaces=[table_halfspace()])
    t, q = timed(joint_motion(0, lambda s: 0.2 * s), 1.0, n=20)
    alone = check_trajectory(q, t, scene)
    assert alone.feasible
    held = check_trajectory(q, t, scene, attached=obj)
    assert held.violation is not None and held.violation.kind == "object_collision"
    assert held.violation.time == 0.0 and held.violation.other == 0  # the plate column
    # resting on the plate at the start: the plate is its support
    support = torch.tensor([True, False])
    obj_on = attached_box(T_tcp_obj, [0.03, 0.03, 0.03], support=support)
    t2, q2 = timed(joint_motion(1, lambda s: -0.3 * s), 1.0, n=20)  # lift away (shoulder back)
    lifted = check_trajectory(q2, t2, scene, attached=obj_on)
    assert "object_collision" not in kinds(lifted)


def test_object_arm_broad_phase_keeps_every_near_pair() -> None:
    """The broad phase returns the dense distances of every (config, object sphere, arm sphere) near entry."""
    gen = torch.Generator().manual_seed(3)
    T_tcp_obj = torch.eye(4, dtype=torch.float64)
    T_tcp_obj[2, 3] = 0.05
    obj = attached_box(T_tcp_obj, [0.15, 0.10, 0.03])  # a tray-sized box: ~100 spheres
    q = torch.tensor(HOME_NP) + 0.8 * (torch.rand(300, 7, generator=gen, dtype=torch.float64) - 0.5)
    q[:, 3] = torch.clamp(q[:, 3] - 1.0, min=LIMITS.q_min[3] + 0.05)  # fold the elbow toward the object
    sph = robot_spheres("any")
    T = fk_links(q)
    centers, c_obj = spheres_in_base(T, sph), object_centers(T, obj)
    ref = object_arm_distance(c_obj, centers, obj, sph)  # (N, K, A)
    cutoff = 0.05
    d, n, k, a = object_arm_distance_broad(c_obj, centers, obj, sph, cutoff)
    torch.testing.assert_close(d, ref[n, k, a])
    covered = torch.zeros_like(ref, dtype=torch.bool)
    covered[n, k, a] = True
    near = ref < cutoff
    assert int(near.sum()) > 0  # the test configurations do bring the arm near the object
    assert bool(covered[near].all())
    assert len(d) < 0.5 * ref.numel()


def test_scene_broad_phase_matches_the_dense_check() -> None:
    """Same smallest near distance and same earliest contact as the dense (N, S, P) evaluation."""
    from datafarm.planning.geometry import make_primitives

    gen = torch.Generator().manual_seed(5)
    p_tcp = fk(torch.tensor(HOME_NP))[:3, 3]
    x, y, z = (float(v) for v in p_tcp)
    boxes = [box([x + dx, y + dy, z - 0.12], [0.04, 0.03, 0.05]) for dx, dy in ((0.0, 0.0), (0.1, 0.2))]
    scene = make_primitives(boxes=boxes, halfspaces=[table_halfspace()])
    q = torch.tensor(HOME_NP) + 0.6 * (torch.rand(400, 7, generator=gen, dtype=torch.float64) - 0.5)
    sph = robot_spheres("open")
    centers = spheres_in_base(fk_links(q), sph)
    dense = scene_distance_from_centers(centers, sph, scene)  # (N, S, P)
    for margin in (0.0, 0.02):
        hit = robot_scene_hits(centers, sph, scene, margin)
        near = dense[dense < margin + 0.05]
        assert near.numel() > 0
        assert hit.d_min == pytest.approx(float(near.min()))
        bad = (dense < margin).flatten(1).any(dim=1)
        assert bool(bad.any())  # some sampled configurations do collide
        assert hit.first is not None and hit.first[0] == int(bad.nonzero()[0, 0])
        n, i, j, d = hit.first
        assert d == pytest.approx(float(dense[n, i, j])) and d < margin


def test_scene_hinge_broad_equals_the_dense_hinge_and_its_gradient() -> None:
    gen = torch.Generator().manual_seed(6)
    x, y, z = (float(v) for v in fk(torch.tensor(HOME_NP))[:3, 3])
    scene = make_primitives(boxes=[box([x, y, z - 0.1], [0.04, 0.03, 0.05])], halfspaces=[table_halfspace()])
    q = torch.tensor(HOME_NP) + 0.5 * (torch.rand(200, 7, generator=gen, dtype=torch.float64) - 0.5)
    sph, margin = robot_spheres("open"), 0.015
    c1 = spheres_in_base(fk_links(q), sph).requires_grad_(True)
    dense = (
        torch.relu((margin - scene_distance_from_centers(c1, sph, scene)) / margin).square().sum(dim=(1, 2))
    )
    (g_dense,) = torch.autograd.grad(dense.sum(), c1)
    c2 = c1.detach().clone().requires_grad_(True)
    broad = scene_hinge_broad(c2, sph, scene, margin)
    (g_broad,) = torch.autograd.grad(broad.sum(), c2)
    assert float(dense.detach().sum()) > 0  # some configurations are within the margin
    torch.testing.assert_close(broad, dense)
    torch.testing.assert_close(g_broad, g_dense)


def test_object_scene_hinge_broad_equals_the_dense_hinge() -> None:
    gen = torch.Generator().manual_seed(8)
    T_tcp_obj = torch.eye(4, dtype=torch.float64)
    T_tcp_obj[2, 3] = 0.06
    x, y, z = (float(v) for v in fk(torch.tensor(HOME_NP))[:3, 3])
    scene = make_primitives(
        boxes=[box([x, y, z - 0.12], [0.05, 0.05, 0.02]), box([x + 0.3, y, 0.1], [0.05, 0.05, 0.1])],
        halfspaces=[table_halfspace()],
    )
    obj = attached_box(T_tcp_obj, [0.04, 0.03, 0.03], support=torch.tensor([True, False, False]))
    q = torch.tensor(HOME_NP) + 0.4 * (torch.rand(150, 7, generator=gen, dtype=torch.float64) - 0.5)
    c = object_centers(fk_links(q), obj).requires_grad_(True)
    ends = (c[0, 0].detach(), c[-1, 0].detach())
    margin = 0.015
    dense = torch.relu((margin - object_scene_distance(c, obj, scene, *ends)) / margin).square().sum((1, 2))
    broad = object_scene_hinge_broad(c, obj, scene, ends, margin)
    assert float(dense.detach().sum()) > 0
    torch.testing.assert_close(broad, dense)
    (g1,) = torch.autograd.grad(dense.sum(), c)
    (g2,) = torch.autograd.grad(broad.sum(), c)
    torch.testing.assert_close(g2, g1)


def test_attached_box_covers_the_box() -> None:
    gen = torch.Generator().manual_seed(1)
    half = torch.tensor([0.05, 0.02, 0.08], dtype=torch.float64)
    obj = attached_box(torch.eye(4, dtype=torch.float64), half, cell=0.03)
    pts = (torch.rand(2000, 3, generator=gen, dtype=torch.float64) * 2 - 1) * half
    inside = (torch.cdist(pts, obj.centers_tcp) <= obj.radii).any(dim=1)
    assert bool(inside.all())
    assert obj.radii.max() < 0.03


def test_collision_times_bound_joint_steps() -> None:
    traj = TimedTrajectory(np.array([0.0, 1.0, 2.0]), np.stack([HOME_NP, HOME_NP + 0.5, HOME_NP - 0.3]))
    times = collision_times(traj, 0.01, "cubic")
    assert np.abs(np.diff(traj.sample(times), axis=0)).max() <= 0.01 + 1e-12
    assert times[0] == 0.0 and times[-1] == 2.0


def test_bad_inputs() -> None:
    with pytest.raises(InputError):
        check_trajectory(np.zeros((5, 6)), np.arange(5.0), TABLE)
    with pytest.raises(InputError, match="strictly increasing"):
        check_trajectory(np.zeros((3, 7)), np.array([0.0, 0.0, 1.0]), TABLE)
    with pytest.raises(InputError):
        attached_box(torch.eye(4), [0.1, -0.1, 0.1])
