"""The collision spheres cover the model's collision geometry and follow the link frames."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from datafarm.errors import InputError
from datafarm.robot import HOME, fk_links
from datafarm.robot.model import arm_qpos_indices
from datafarm.robot.spheres import (
    HOME_CLEARANCE,
    LINK_BODIES,
    SphereFitConfig,
    _body_group,
    _collision_geoms,
    _geom_vertices,
    gripper_postures,
    robot_spheres,
    self_collision_pairs,
    spheres_in_base,
)


def _depth_of_vertices(model: mujoco.MjModel, qpos: np.ndarray, gripper: str) -> dict[str, float]:
    """Per body: the smallest depth of its collision vertices inside the spheres (m, > 0 = inside)."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    T = torch.zeros(len(LINK_BODIES), 4, 4, dtype=torch.float64)
    for k, name in enumerate(LINK_BODIES):
        T[k, :3, :3] = torch.from_numpy(data.body(name).xmat.reshape(3, 3).copy())
        T[k, :3, 3] = torch.from_numpy(data.body(name).xpos.copy())
        T[k, 3, 3] = 1.0
    s = robot_spheres(gripper)
    c, r = spheres_in_base(T, s).numpy(), s.radii.numpy()
    out: dict[str, float] = {}
    for g in _collision_geoms(model, _body_group(model)):
        v = _geom_vertices(model, g) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        depth = (r[None] - np.linalg.norm(v[:, None] - c[None], axis=-1)).max(axis=1).min()
        name = model.body(model.geom_bodyid[g]).name
        out[name] = min(out.get(name, np.inf), float(depth))
    return out


def test_every_collision_vertex_is_inside_a_sphere(
    robot_model: mujoco.MjModel, rng: np.random.Generator
) -> None:
    postures = gripper_postures(robot_model, 7)  # includes openings the fit never saw
    arm = arm_qpos_indices(robot_model)
    margin = SphereFitConfig().extra_margin
    for opening in (1, 3, 5):
        qpos = postures[opening].copy()
        qpos[arm] = rng.uniform(robot_model.jnt_range[:7, 0], robot_model.jnt_range[:7, 1])
        depth = _depth_of_vertices(robot_model, qpos, "any")
        assert min(depth.values()) >= margin - 2e-4, depth
    for gripper, opening in (("open", 0), ("closed", 6)):
        assert min(_depth_of_vertices(robot_model, postures[opening], gripper).values()) >= margin - 2e-4


def test_sphere_set_shape_and_size() -> None:
    s = robot_spheres()
    assert s.link_names == LINK_BODIES
    assert 60 <= s.num_spheres <= 160
    assert set(s.link_index.tolist()) == set(range(len(LINK_BODIES)))  # every link has spheres
    assert float(s.radii.max()) < 0.1 and float(s.radii.min()) > 0.005
    # fatness of the gripper: the open pads end at z = 0.1497 m in the gripper frame
    open_base = robot_spheres("open")
    grip = open_base.link_index == LINK_BODIES.index("base")
    lowest = (open_base.centers_link[grip, 2] + open_base.radii[grip]).max()
    assert 0.1497 < float(lowest) < 0.1497 + 0.02


def test_generation_is_deterministic() -> None:
    fresh = robot_spheres.__wrapped__("open", None)
    cached = robot_spheres("open")
    assert torch.equal(fresh.centers_link, cached.centers_link) and torch.equal(fresh.radii, cached.radii)


def test_spheres_follow_fk_links(robot_model: mujoco.MjModel) -> None:
    q = torch.tensor(np.array(HOME))
    s = robot_spheres()
    c = spheres_in_base(fk_links(q), s)
    data = mujoco.MjData(robot_model)
    data.qpos[arm_qpos_indices(robot_model)] = HOME
    mujoco.mj_kinematics(robot_model, data)
    k = s.num_spheres - 1  # the last sphere sits on the gripper base
    body = data.body(s.link_names[int(s.link_index[k])])
    expected = body.xmat.reshape(3, 3) @ s.centers_link[k].numpy() + body.xpos
    np.testing.assert_allclose(c[k].numpy(), expected, atol=1e-9)
    assert spheres_in_base(fk_links(q.expand(2, 3, 7)), s).shape == (2, 3, s.num_spheres, 3)


def test_self_collision_pairs_follow_the_rule() -> None:
    s = robot_spheres()
    pairs = self_collision_pairs(s)
    links = s.link_index[pairs]  # (P, 2)
    assert bool((pairs[:, 0] < pairs[:, 1]).all())
    assert bool(((links[:, 0] - links[:, 1]).abs() >= 2).all())  # no adjacent links, no same link
    link_pairs = {tuple(sorted(p)) for p in links.tolist()}
    base = LINK_BODIES.index("base")
    assert (0, base) in link_pairs and (2, base) in link_pairs  # the gripper can reach the base and link2
    assert (0, 2) not in link_pairs  # link2 only turns about axes through the shoulder
    c = spheres_in_base(fk_links(torch.tensor(np.array(HOME))), s)
    gap = (c[pairs[:, 0]] - c[pairs[:, 1]]).norm(dim=-1) - s.radii[pairs[:, 0]] - s.radii[pairs[:, 1]]
    assert float(gap.min()) >= HOME_CLEARANCE


def test_bad_input() -> None:
    with pytest.raises(InputError, match="gripper"):
        robot_spheres("half")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="T_base_link"):
        spheres_in_base(torch.zeros(8, 4, 4), robot_spheres())
