"""Collision distances of the robot, from its spheres: to scene primitives and to itself.

Everything is batched over the leading dimensions of q, differentiable with autograd (the
trajectory optimiser minimises `collision_cost`), and follows q's dtype and device.

The table is bolted under the robot: link0 stands on it and link1 turns just above it, so
half-spaces (the table) are ignored for the spheres of link0 and link1; those entries of
`robot_scene_distance` read +inf. Boxes, cylinders, spheres and capsules are checked against
every link, link0 included.

Speed: `robot_scene_distance` does not call the generic per-type SDFs of `geometry` (which
broadcast (..., S, P, 3) temporaries through batched 3x3 products). It brings every sphere centre
into the frames of all primitives of a type with one flat matrix product (`_frame_maps`:
boxes, cylinders and capsules by their rotation, half-spaces by their normal), then applies the
type's closed-form distance. The results equal `sphere_distances` (a test checks it); the
Python work is one step per primitive type, never one per primitive.
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from datafarm.errors import InputError
from datafarm.planning.geometry import Kind, Primitives
from datafarm.robot.kinematics import fk_links
from datafarm.robot.spheres import RobotSpheres, robot_spheres, self_collision_pairs, spheres_in_base

# Links whose spheres ignore half-spaces (the table they are mounted on).
TABLE_MOUNTED_LINKS: tuple[str, ...] = ("link0", "link1")


def _spheres(spheres: RobotSpheres | None) -> RobotSpheres:
    return robot_spheres() if spheres is None else spheres


@lru_cache(maxsize=32)
def _mounted(spheres: RobotSpheres) -> Tensor:
    """(S,) True on the spheres of the table-mounted links (computed once per sphere set)."""
    mounted = torch.tensor([spheres.link_names.index(n) for n in TABLE_MOUNTED_LINKS])
    return torch.isin(spheres.link_index, mounted)


def _ignored(spheres: RobotSpheres, prims: Primitives) -> Tensor:
    """(S, P) True where a sphere of a table-mounted link meets a half-space."""
    return _mounted(spheres)[:, None] & (prims.kinds == Kind.HALFSPACE)[None, :]


def _capsule_frames(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Frames of capsules with z along a -> b: rotations (*B, K, 3, 3), centres and half-lengths."""
    axis = b - a  # (*B, K, 3)
    half = 0.5 * torch.linalg.vector_norm(axis, dim=-1)  # (*B, K)
    z = axis / (2.0 * half.clamp(min=1e-12))[..., None]
    z = torch.where((half > 1e-12)[..., None], z, torch.tensor([0.0, 0.0, 1.0]).to(z))
    helper = torch.where(
        (z[..., :1].abs() < 0.9), torch.tensor([1.0, 0.0, 0.0]).to(z), torch.tensor([0.0, 1.0, 0.0]).to(z)
    )
    x = torch.linalg.cross(helper, z, dim=-1)
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    R = torch.stack([x, torch.linalg.cross(z, x, dim=-1), z], dim=-1)  # columns x, y, z
    return R, 0.5 * (a + b), half


def _norm(x: Tensor) -> Tensor:
    """Euclidean norm over a short last axis (..., k) -> (...), written out component by component:
    torch's reductions over an innermost axis of 2-3 entries are several times slower on a CPU.
    The 1e-30 keeps the gradient finite (zero) at the origin."""
    sq = x[..., 0] * x[..., 0]
    for j in range(1, x.shape[-1]):
        sq = sq + x[..., j] * x[..., j]
    return torch.sqrt(sq + 1e-30)


def _frame_maps(R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Frames R (*B, M, 3, 3), t (*B, M, 3) as a linear map: W (*B, 3, 3M), bias (*B, 3M).

    For a point x, (x @ W - bias)[3 m + j] = (R_m^T (x - t_m))[j], its coordinates in frame m.
    """
    W = R.transpose(-3, -2).reshape(*R.shape[:-3], 3, -1)  # W[i, 3 m + j] = R_m[i, j]
    bias = (t[..., None, :] @ R)[..., 0, :].reshape(*t.shape[:-2], -1)  # t_m . R_m[:, j]
    return W, bias


def _apply(x: Tensor, W: Tensor, bias: Tensor) -> Tensor:
    """x (..., S, 3) @ W (*B, 3, K) - bias (*B, K) -> (..., S, K).

    One flat matrix product when the scene is unbatched: a CPU runs that far faster than the
    broadcast batched product of 3-row matrices.
    """
    if W.ndim == 2:
        return (x.reshape(-1, 3) @ W - bias).reshape(*x.shape[:-1], W.shape[-1])
    return x @ W - bias[..., None, :]


def _box_distance(x: Tensor, p: Primitives) -> Tensor:
    q = _apply(x, *_frame_maps(p.box_pose[..., :3, :3], p.box_pose[..., :3, 3])).unflatten(-1, (-1, 3))
    q = q.abs() - p.box_half[..., None, :, :]  # (..., S, Nb, 3)
    return _norm(q.clamp(min=0.0)) + q.amax(dim=-1).clamp(max=0.0)


def _cylinder_distance(x: Tensor, p: Primitives) -> Tensor:
    local = _apply(x, *_frame_maps(p.cyl_pose[..., :3, :3], p.cyl_pose[..., :3, 3])).unflatten(-1, (-1, 3))
    radial = _norm(local[..., :2]) - p.cyl_radius[..., None, :]
    axial = local[..., 2].abs() - p.cyl_half_height[..., None, :]
    d = torch.stack([radial, axial], dim=-1)  # (..., S, Nc, 2)
    return _norm(d.clamp(min=0.0)) + d.amax(dim=-1).clamp(max=0.0)


def _sphere_distance(x: Tensor, p: Primitives) -> Tensor:
    # |x|^2 - 2 x.c + |c|^2 would be one product too, but loses digits near contact in float32.
    gap = x[..., :, None, :] - p.sphere_center[..., None, :, :]  # (..., S, Ns, 3)
    return _norm(gap) - p.sphere_radius[..., None, :]


def _capsule_distance(x: Tensor, p: Primitives) -> Tensor:
    R, t, half = _capsule_frames(p.capsule_a, p.capsule_b)
    local = _apply(x, *_frame_maps(R, t)).unflatten(-1, (-1, 3))  # (..., S, Nk, 3) z along the axis
    beyond = (local[..., 2].abs() - half[..., None, :]).clamp(min=0.0)
    d = torch.cat([local[..., :2], beyond[..., None]], dim=-1)
    return _norm(d) - p.capsule_radius[..., None, :]


def _halfspace_distance(x: Tensor, p: Primitives) -> Tensor:
    return _apply(x, p.plane_normal.transpose(-1, -2), p.plane_offset)


def scene_distances(centers: Tensor, radii: Tensor, prims: Primitives) -> Tensor:
    """Signed distances of spheres to primitives: centers (..., S, 3), radii (S,) -> (..., S, P).

    The same numbers as `geometry.sphere_distances`, through one flat matrix product per
    primitive type (`_frame_maps`); types without primitives are skipped.
    """
    if radii.shape != centers.shape[-2:-1]:
        raise InputError(f"radii: expected shape ({centers.shape[-2]},), got {tuple(radii.shape)}")
    p = prims.to(dtype=centers.dtype, device=centers.device)
    kernels = (_box_distance, _cylinder_distance, _sphere_distance, _capsule_distance, _halfspace_distance)
    parts = [f(centers, p) for f, n in zip(kernels, p.counts, strict=True) if n > 0]
    if not parts:
        return centers.new_zeros((*centers.shape[:-1], 0))
    batch = torch.broadcast_shapes(*(x.shape[:-1] for x in parts))  # (..., S)
    d = torch.cat([x.expand(*batch, x.shape[-1]) for x in parts], dim=-1)
    return d - radii.to(centers)[:, None]


def robot_scene_distance(q: Tensor, prims: Primitives, spheres: RobotSpheres | None = None) -> Tensor:
    """Signed distances of the robot spheres to the primitives: q (..., 7) -> (..., S, P).

    Negative = penetration. Entries the module docstring says are ignored are +inf.
    """
    sph = _spheres(spheres)
    centers = spheres_in_base(fk_links(q), sph)  # (..., S, 3)
    d = scene_distances(centers, sph.radii, prims)  # (..., S, P)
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
