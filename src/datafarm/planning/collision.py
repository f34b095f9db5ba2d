"""Collision distances of the robot, from its spheres: to scene primitives and to itself.

Everything is batched over the leading dimensions of q, differentiable with autograd (the
trajectory optimiser minimises `collision_cost`), and follows q's dtype and device.

The table is bolted under the robot: link0 stands on it and link1 turns just above it, so
half-spaces (the table) are ignored for the spheres of link0 and link1; those entries of
`robot_scene_distance` read +inf. Boxes, cylinders, spheres and capsules are checked against
every link, link0 included.
"""

from __future__ import annotations

import torch
from torch import Tensor

from datafarm.planning.geometry import Kind, Primitives, sphere_distances
from datafarm.robot.kinematics import fk_links
from datafarm.robot.spheres import RobotSpheres, robot_spheres, self_collision_pairs, spheres_in_base

# Links whose spheres ignore half-spaces (the table they are mounted on).
TABLE_MOUNTED_LINKS: tuple[str, ...] = ("link0", "link1")


def _spheres(spheres: RobotSpheres | None) -> RobotSpheres:
    return robot_spheres() if spheres is None else spheres


def _ignored(spheres: RobotSpheres, prims: Primitives) -> Tensor:
    """(S, P) True where a sphere of a table-mounted link meets a half-space."""
    mounted = torch.tensor([spheres.link_names.index(n) for n in TABLE_MOUNTED_LINKS])
    on_mount = torch.isin(spheres.link_index, mounted)  # (S,)
    return on_mount[:, None] & (prims.kinds == Kind.HALFSPACE)[None, :]


def robot_scene_distance(q: Tensor, prims: Primitives, spheres: RobotSpheres | None = None) -> Tensor:
    """Signed distances of the robot spheres to the primitives: q (..., 7) -> (..., S, P).

    Negative = penetration. Entries the module docstring says are ignored are +inf.
    """
    sph = _spheres(spheres)
    centers = spheres_in_base(fk_links(q), sph)  # (..., S, 3)
    d = sphere_distances(centers, sph.radii, prims)  # (..., S, P)
    return torch.where(_ignored(sph, prims).to(d.device), torch.inf, d)


def self_distance(q: Tensor, spheres: RobotSpheres | None = None) -> Tensor:
    """Signed distances between the sphere pairs of `self_collision_pairs`: q (..., 7) -> (..., P)."""
    sph = _spheres(spheres)
    pairs = self_collision_pairs(sph).to(q.device)  # (P, 2)
    centers = spheres_in_base(fk_links(q), sph)  # (..., S, 3)
    gap = centers[..., pairs[:, 0], :] - centers[..., pairs[:, 1], :]  # (..., P, 3)
    radii = sph.radii.to(centers)
    return torch.linalg.vector_norm(gap, dim=-1) - radii[pairs[:, 0]] - radii[pairs[:, 1]]


def collision_cost(
    q: Tensor,
    prims: Primitives,
    margin: float = 0.01,
    spheres: RobotSpheres | None = None,
    self_collision: bool = True,
) -> Tensor:
    """Hinge-squared collision penalty: q (..., 7) -> (...,).

    sum over sphere-primitive (and sphere-sphere) pairs of max(0, margin - d)^2, in m^2: zero when
    every sphere keeps `margin` metres of clearance, smooth (C^1) in q otherwise.
    """
    d = robot_scene_distance(q, prims, spheres)  # (..., S, P)
    cost = torch.clamp(margin - d, min=0.0).square().sum(dim=(-1, -2))
    if self_collision:
        cost = cost + torch.clamp(margin - self_distance(q, spheres), min=0.0).square().sum(dim=-1)
    return cost


def in_collision(
    q: Tensor, prims: Primitives, margin: float = 0.0, spheres: RobotSpheres | None = None
) -> Tensor:
    """True where a sphere comes closer than `margin` to a primitive or to another link: (...,) bool."""
    with torch.no_grad():
        scene = robot_scene_distance(q, prims, spheres).flatten(-2).lt(margin).any(dim=-1)
        return scene | self_distance(q, spheres).lt(margin).any(dim=-1)
