"""Scene primitives and their batched, differentiable signed distance functions.

A scene is a `Primitives`: boxes, cylinders, spheres, capsules and half-spaces (the table),
one group of tensors per type, so one object holds any mix. Distances are exact Euclidean
signed distances: positive outside, negative inside (minus the depth to the nearest surface).

Primitive columns are always ordered boxes, cylinders, spheres, capsules, half-spaces; the
`kinds` tensor says which column is which. The primitive tensors may carry leading batch
dimensions (*B) that broadcast against the points' leading dimensions, e.g. one scene per
planning problem.

Frames: poses are T_base_prim (4, 4) in the robot base frame. A cylinder's axis is the z axis of
its pose; a half-space {p : n . p >= offset} is free space, so the table top is n = (0, 0, 1),
offset = TABLE_TOP_Z.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum

import torch
from torch import Tensor

from datafarm.errors import InputError
from datafarm.robot.model import TABLE_TOP_Z


class Kind(IntEnum):
    """Primitive type codes, in column order."""

    BOX = 0
    CYLINDER = 1
    SPHERE = 2
    CAPSULE = 3
    HALFSPACE = 4


@dataclass(frozen=True, eq=False)
class Primitives:
    """Scene primitives of mixed types. N_k is the count of each type (may be 0).

    box_pose: (*B, Nb, 4, 4), box_half: (*B, Nb, 3) half-extents along the pose's axes
    cyl_pose: (*B, Nc, 4, 4) axis = pose z, cyl_radius: (*B, Nc), cyl_half_height: (*B, Nc)
    sphere_center: (*B, Ns, 3), sphere_radius: (*B, Ns)
    capsule_a, capsule_b: (*B, Nk, 3) segment ends, capsule_radius: (*B, Nk)
    plane_normal: (*B, Nh, 3) unit outward normal of free space, plane_offset: (*B, Nh)
    """

    box_pose: Tensor
    box_half: Tensor
    cyl_pose: Tensor
    cyl_radius: Tensor
    cyl_half_height: Tensor
    sphere_center: Tensor
    sphere_radius: Tensor
    capsule_a: Tensor
    capsule_b: Tensor
    capsule_radius: Tensor
    plane_normal: Tensor
    plane_offset: Tensor

    def __post_init__(self) -> None:
        _check_poses("box_pose", self.box_pose)
        _check_poses("cyl_pose", self.cyl_pose)
        for name in ("box_half", "cyl_radius", "cyl_half_height", "sphere_radius", "capsule_radius"):
            _check_positive(name, getattr(self, name))
        for name in ("sphere_center", "capsule_a", "capsule_b", "plane_offset"):
            _check_finite(name, getattr(self, name))
        norm_err = (self.plane_normal.norm(dim=-1) - 1.0).abs()
        if norm_err.numel() and bool(norm_err.max() > 1e-5):
            raise InputError(f"plane_normal: normal {_first(norm_err > 1e-5)} is not a unit vector")

    @property
    def counts(self) -> tuple[int, int, int, int, int]:
        """Number of boxes, cylinders, spheres, capsules, half-spaces."""
        return (
            self.box_half.shape[-2],
            self.cyl_radius.shape[-1],
            self.sphere_radius.shape[-1],
            self.capsule_radius.shape[-1],
            self.plane_offset.shape[-1],
        )

    @property
    def num(self) -> int:
        """P, the number of primitives (columns of every distance array)."""
        return sum(self.counts)

    @property
    def kinds(self) -> Tensor:
        """(P,) int64 `Kind` code of each column."""
        return torch.repeat_interleave(torch.arange(len(Kind)), torch.tensor(self.counts))

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Primitives:
        """The same primitives with every tensor cast to `dtype` and moved to `device`."""
        return Primitives(
            **{f.name: getattr(self, f.name).to(device=device, dtype=dtype) for f in fields(self)}
        )


def select_columns(prims: Primitives, cols: Tensor) -> Primitives:
    """The primitives of columns `cols` (K,) (ascending, unbatched scene), in the same kind order."""
    counts = torch.tensor(prims.counts)
    start = torch.cumsum(counts, 0) - counts
    keep = []
    for k in range(len(Kind)):
        lo, n = int(start[k]), int(counts[k])
        keep.append(cols[(cols >= lo) & (cols < lo + n)] - lo)
    ib, ic, i_s, ik, ih = keep
    return Primitives(
        prims.box_pose[ib], prims.box_half[ib], prims.cyl_pose[ic], prims.cyl_radius[ic],
        prims.cyl_half_height[ic], prims.sphere_center[i_s], prims.sphere_radius[i_s], prims.capsule_a[ik],
        prims.capsule_b[ik], prims.capsule_radius[ik], prims.plane_normal[ih], prims.plane_offset[ih],
    )  # fmt: skip


def bounding_spheres(prims: Primitives) -> tuple[Tensor, Tensor]:
    """A sphere enclosing each primitive of an unbatched scene: centres (P, 3), radii (P,).

    Half-spaces are unbounded: their rows are zeros and +inf (broad phases treat them exactly).
    """
    p = prims
    c = torch.cat([
        p.box_pose[:, :3, 3], p.cyl_pose[:, :3, 3], p.sphere_center, 0.5 * (p.capsule_a + p.capsule_b),
        torch.zeros_like(p.plane_normal),
    ])  # fmt: skip
    r = torch.cat([
        torch.linalg.vector_norm(p.box_half, dim=-1),
        torch.sqrt(p.cyl_radius**2 + p.cyl_half_height**2),
        p.sphere_radius,
        0.5 * torch.linalg.vector_norm(p.capsule_b - p.capsule_a, dim=-1) + p.capsule_radius,
        torch.full_like(p.plane_offset, torch.inf),
    ])  # fmt: skip
    return c, r


def _first(bad: Tensor) -> int:
    """Flat index of the first True entry."""
    return int(bad.reshape(-1).nonzero()[0, 0])


def _check_finite(name: str, x: Tensor) -> None:
    if not bool(torch.isfinite(x).all()):
        raise InputError(f"{name}: entry {_first(~torch.isfinite(x))} (flat index) is not finite")


def _check_positive(name: str, x: Tensor) -> None:
    _check_finite(name, x)
    if bool((x <= 0).any()):
        raise InputError(
            f"{name}: entry {_first(x <= 0)} (flat index) must be > 0, got {x.reshape(-1)[_first(x <= 0)]}"
        )


def _check_poses(name: str, T: Tensor) -> None:
    if T.shape[-2:] != (4, 4):
        raise InputError(f"{name}: expected shape (..., N, 4, 4), got {tuple(T.shape)}")
    _check_finite(name, T)
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))  # (..., N)
    bad = (err > 1e-4) | (torch.linalg.det(R) < 0)
    if bad.numel() and bool(bad.any()):
        raise InputError(f"{name}: pose {_first(bad)} (flat index) does not hold a proper rotation matrix")


# ---------------------------------------------------------------- building scenes


def _stack(items: list[Tensor], shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    if not items:
        return torch.zeros((0, *shape), dtype=dtype)
    return torch.stack([torch.as_tensor(x, dtype=dtype) for x in items])


def make_primitives(
    *,
    boxes: list[tuple[Tensor, Tensor]] | None = None,
    cylinders: list[tuple[Tensor, float, float]] | None = None,
    spheres: list[tuple[Tensor, float]] | None = None,
    capsules: list[tuple[Tensor, Tensor, float]] | None = None,
    halfspaces: list[tuple[Tensor, float]] | None = None,
    dtype: torch.dtype = torch.float64,
) -> Primitives:
    """An unbatched scene from lists of primitives.

    boxes: (T_base_box (4, 4), half_extents (3,)); cylinders: (T_base_cyl, radius, half_height);
    spheres: (center (3,), radius); capsules: (a (3,), b (3,), radius); halfspaces: (normal (3,), offset).
    """
    boxes, cylinders, spheres = boxes or [], cylinders or [], spheres or []
    capsules, halfspaces = capsules or [], halfspaces or []

    def col(items: list, k: int, shape: tuple[int, ...]) -> Tensor:
        return _stack([torch.as_tensor(it[k], dtype=dtype) for it in items], shape, dtype)

    return Primitives(
        box_pose=col(boxes, 0, (4, 4)),
        box_half=col(boxes, 1, (3,)),
        cyl_pose=col(cylinders, 0, (4, 4)),
        cyl_radius=col(cylinders, 1, ()),
        cyl_half_height=col(cylinders, 2, ()),
        sphere_center=col(spheres, 0, (3,)),
        sphere_radius=col(spheres, 1, ()),
        capsule_a=col(capsules, 0, (3,)),
        capsule_b=col(capsules, 1, (3,)),
        capsule_radius=col(capsules, 2, ()),
        plane_normal=col(halfspaces, 0, (3,)),
        plane_offset=col(halfspaces, 1, ()),
    )


def table_halfspace(top_z: float = TABLE_TOP_Z) -> tuple[Tensor, float]:
    """The table as a half-space entry for `make_primitives`: free where z >= top_z."""
    return torch.tensor([0.0, 0.0, 1.0]), top_z


# ---------------------------------------------------------------- signed distances


def _norm(x: Tensor) -> Tensor:
    """Euclidean norm over the last axis with a zero (not NaN) gradient at the origin."""
    sq = (x * x).sum(dim=-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def _to_local(points: Tensor, T: Tensor) -> Tensor:
    """points (..., N, 3) in frames T (*B, M, 4, 4) -> (..., N, M, 3) coordinates p_prim = R^T (p - t)."""
    R, t = T[..., :3, :3], T[..., :3, 3]  # (*B, M, 3, 3), (*B, M, 3)
    # (p - t)^T R as one batched matmul per frame: ~5x faster on a CPU than an einsum.
    local = (points[..., None, :, :] @ R).transpose(-2, -3)  # (..., N, M, 3)
    return local - (t[..., None, :] @ R)[..., 0, :][..., None, :, :]


def sdf_box(points: Tensor, pose: Tensor, half: Tensor) -> Tensor:
    """Signed distance of points (..., N, 3) to boxes pose (*B, M, 4, 4), half (*B, M, 3) -> (..., N, M)."""
    q = _to_local(points, pose).abs() - half[..., None, :, :]  # (..., N, M, 3)
    outside = _norm(torch.clamp(q, min=0.0))
    inside = torch.clamp(q.amax(dim=-1), max=0.0)
    return outside + inside


def sdf_cylinder(points: Tensor, pose: Tensor, radius: Tensor, half_height: Tensor) -> Tensor:
    """Signed distance to cylinders (axis = pose z): pose (*B, M, 4, 4), radius, half_height (*B, M)."""
    local = _to_local(points, pose)  # (..., N, M, 3)
    d_radial = _norm(local[..., :2]) - radius[..., None, :]
    d_axial = local[..., 2].abs() - half_height[..., None, :]
    d = torch.stack([d_radial, d_axial], dim=-1)  # (..., N, M, 2)
    return _norm(torch.clamp(d, min=0.0)) + torch.clamp(d.amax(dim=-1), max=0.0)


def sdf_sphere(points: Tensor, center: Tensor, radius: Tensor) -> Tensor:
    """Signed distance to spheres center (*B, M, 3), radius (*B, M) -> (..., N, M)."""
    return _norm(points[..., :, None, :] - center[..., None, :, :]) - radius[..., None, :]


def sdf_capsule(points: Tensor, a: Tensor, b: Tensor, radius: Tensor) -> Tensor:
    """Signed distance to capsules (segment a-b, radius): a, b (*B, M, 3), radius (*B, M) -> (..., N, M)."""
    ab = b - a  # (*B, M, 3)
    ap = points[..., :, None, :] - a[..., None, :, :]  # (..., N, M, 3)
    length_sq = (ab * ab).sum(-1).clamp(min=1e-18)[..., None, :]  # degenerate capsule = sphere
    t = ((ap * ab[..., None, :, :]).sum(-1) / length_sq).clamp(0.0, 1.0)  # (..., N, M)
    return _norm(ap - t[..., None] * ab[..., None, :, :]) - radius[..., None, :]


def sdf_halfspace(points: Tensor, normal: Tensor, offset: Tensor) -> Tensor:
    """Signed distance to half-spaces {n . p >= offset} (free side positive): normal (*B, M, 3)."""
    return (points[..., :, None, :] * normal[..., None, :, :]).sum(-1) - offset[..., None, :]


def point_distances(points: Tensor, prims: Primitives) -> Tensor:
    """Signed distances of points (..., N, 3) to every primitive: (..., N, P), columns in `kinds` order."""
    if points.shape[-1] != 3:
        raise InputError(f"points: expected shape (..., N, 3), got {tuple(points.shape)}")
    p = prims.to(dtype=points.dtype, device=points.device)
    parts = [
        sdf_box(points, p.box_pose, p.box_half),
        sdf_cylinder(points, p.cyl_pose, p.cyl_radius, p.cyl_half_height),
        sdf_sphere(points, p.sphere_center, p.sphere_radius),
        sdf_capsule(points, p.capsule_a, p.capsule_b, p.capsule_radius),
        sdf_halfspace(points, p.plane_normal, p.plane_offset),
    ]
    batch = torch.broadcast_shapes(*(x.shape[:-1] for x in parts))  # (..., N)
    return torch.cat([x.expand(*batch, x.shape[-1]) for x in parts], dim=-1)


def sphere_distances(centers: Tensor, radii: Tensor, prims: Primitives) -> Tensor:
    """Signed distances of spheres to primitives: centers (..., S, 3), radii (S,) -> (..., S, P).

    The distance of a sphere is its centre's distance minus its radius (exact for every type).
    """
    if radii.shape != centers.shape[-2:-1]:
        raise InputError(f"radii: expected shape ({centers.shape[-2]},), got {tuple(radii.shape)}")
    return point_distances(centers, prims) - radii.to(centers)[:, None]
