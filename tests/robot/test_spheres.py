"""The collision spheres cover the model's collision geometry and follow the link frames."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

from datafarm.errors import ConfigError, InputError
from datafarm.robot import HOME, fk_links
from datafarm.robot.model import arm_qpos_indices
from datafarm.robot.spheres import (
    HOME_CLEARANCE,
    LINK_BODIES,
    PartFit,
    RobotSpheres,
    SphereFitConfig,
    _body_group,
    _collision_geoms,
    _geom_vertices,
    fit_spheres,
    gripper_postures,
    robot_spheres,
    self_collision_pairs,
    spheres_in_base,
)


def _depth_of_vertices(model: mujoco.MjModel, qpos: np.ndarray, gripper: str) -> dict[str, float]:
    """Per body: the smallest depth of its outer collision vertices inside the spheres (m, > 0 = inside).

    A vertex strictly inside another collision geom of the same link group is not on the robot's
    outer surface and need not be covered (see the module docstring); every other one must be.
    """
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    T = torch.zeros(len(LINK_BODIES), 4, 4, dtype=torch.float64)
    for k, name in enumerate(LINK_BODIES):
        T[k, :3, :3] = torch.from_numpy(data.body(name).xmat.reshape(3, 3).copy())
        T[k, :3, 3] = torch.from_numpy(data.body(name).xpos.copy())
        T[k, 3, 3] = 1.0
    s = robot_spheres(gripper)  # type: ignore[arg-type]
    c, r = spheres_in_base(T, s).numpy(), s.radii.numpy()
    groups = _body_group(model)
    geoms = _collision_geoms(model, groups)
    world = {
        g: _geom_vertices(model, g) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g] for g in geoms
    }
    hulls = {g: ConvexHull(v) for g, v in world.items()}
    out: dict[str, float] = {}
    for g in geoms:
        v = world[g]
        outer = np.ones(len(v), dtype=bool)
        for h in geoms:
            if h != g and groups[model.geom_bodyid[h]] == groups[model.geom_bodyid[g]]:
                eq = hulls[h].equations
                outer &= (v @ eq[:, :3].T + eq[:, 3]).max(axis=1) > -1e-6
        depth = (
            (r[None] - np.linalg.norm(v[outer][:, None] - c[None], axis=-1)).max(axis=1).min(initial=np.inf)
        )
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


def _lowest(spheres: RobotSpheres) -> float:
    """How far the gripper's spheres reach along the approach axis z of the gripper frame (m)."""
    grip = spheres.link_index == LINK_BODIES.index("base")
    return float((spheres.centers_link[grip, 2] + spheres.radii[grip]).max())


def test_sphere_set_shape_and_tightness() -> None:
    for gripper in ("any", "open", "closed"):
        s = robot_spheres(gripper)  # type: ignore[arg-type]
        assert s.link_names == LINK_BODIES
        assert 60 <= s.num_spheres <= 260
        assert set(s.link_index.tolist()) == set(range(len(LINK_BODIES)))  # every link has spheres
        assert float(s.radii.max()) < 0.1 and float(s.radii.min()) > 0.002
    # The pads end at z = 0.1497 m (open) and 0.1626 m (closed) in the gripper frame; the fingertip
    # spheres may stick out by max_bulge + slack + extra_margin = 6 mm, the swept ones by 1.4 cm.
    fit = SphereFitConfig()
    tip = fit.fingertip.max_bulge + fit.fingertip.slack + fit.extra_margin
    assert 0.1497 < _lowest(robot_spheres("open")) <= 0.1497 + tip + 1e-9
    assert 0.1626 < _lowest(robot_spheres("closed")) <= 0.1626 + tip + 1e-9
    swept = fit.swept.max_bulge + fit.swept.slack + fit.extra_margin
    assert 0.1626 < _lowest(robot_spheres("any")) <= 0.1626 + swept + 1e-9


@pytest.mark.slow
def test_fit_is_deterministic_and_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DATAFARM_CACHE_DIR", str(tmp_path))
    fresh = fit_spheres("open")
    cached = robot_spheres.__wrapped__("open", None)  # fits once more, then writes the cache file
    assert torch.equal(fresh.centers_link, cached.centers_link) and torch.equal(fresh.radii, cached.radii)
    files = list(tmp_path.glob("spheres-*.npz"))
    assert len(files) == 1
    loaded = robot_spheres.__wrapped__("open", None)  # now read from the file
    assert torch.equal(loaded.radii, fresh.radii) and torch.equal(loaded.link_index, fresh.link_index)
    files[0].write_bytes(b"not an npz")  # a corrupt cache file is refitted, not trusted
    assert torch.equal(robot_spheres.__wrapped__("open", None).radii, fresh.radii)


def test_part_fit_config_is_checked() -> None:
    with pytest.raises(ConfigError, match="triangle_spacing"):
        PartFit(0.003, 0.001, 0.002, 0.005)  # triangles too big for a sphere of that bulge to hold
    with pytest.raises(ConfigError, match="slack"):
        PartFit(0.01, -0.001, 0.005, 0.01)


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
