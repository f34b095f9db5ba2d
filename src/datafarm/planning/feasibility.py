"""The feasibility check every trajectory passes before it is executed or saved.

`check_trajectory` takes a timed trajectory (t (T,), q (T, 7)) and checks it at fine resolution:

- joint position limits and collisions on a dense sampling of the interpolated trajectory, dense
  enough that no joint moves more than `max_joint_step` (0.01 rad) between two checked samples;
- velocity, acceleration and jerk by finite differences of the interpolated trajectory sampled on
  a uniform grid of spacing <= `dt_check` (2 ms, the simulator's physics step). Jerk is always
  reported; it is a violation only with `check_jerk=True` (the paper's retimer rejects candidates
  on velocity and acceleration only);
- robot spheres vs the scene primitives with margin 0 (`datafarm.planning.collision`), robot
  self-collision, and a held object (`AttachedObject`, spheres fixed in the TCP frame) vs the scene
  and vs the arm links.

The report names the first violation in time: its kind, time, joint or sphere index, the value and
the limit it broke.

The held object is carried as spheres attached to the TCP frame. At the start of a carrying
segment the object still rests on its support, and at the end it touches the place surface; the
object's spheres (which bulge slightly out of the object) would read as a collision there, so the
primitives marked as `support` are ignored while the object is within `release_distance` of where
it starts or ends. Everything else is always checked.

Self-collision uses a broad phase written here (not in `collision.self_distance`): per link, a
bounding sphere of its collision spheres; sphere pairs are only evaluated for link pairs whose
bounding spheres come within the margin somewhere in the batch. The result is exactly the
`self_distance` value for every pair that could be below the margin (pairs skipped are provably
farther), at a fraction of the cost of evaluating all ~2,900 sphere pairs per configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import InputError
from datafarm.planning.collision import TABLE_MOUNTED_LINKS
from datafarm.planning.geometry import Kind, Primitives, bounding_spheres, select_columns, sphere_distances
from datafarm.planning.timing import Interp, TimedTrajectory
from datafarm.robot.kinematics import chain_arrays, fk_links
from datafarm.robot.limits import LIMITS, JointLimits
from datafarm.robot.spheres import RobotSpheres, robot_spheres, self_collision_pairs, spheres_in_base

# Links the held object is checked against: the arm up to link5. link6, link7 and the gripper
# hold the object (or sit right above it), so object-vs-those contacts are the grasp itself.
OBJECT_CHECKED_LINKS: tuple[str, ...] = ("link0", "link1", "link2", "link3", "link4", "link5")
CHUNK = 1024  # configurations per collision batch (bounds memory: CHUNK x S x P)

ViolationKind = Literal[
    "position", "velocity", "acceleration", "jerk", "scene_collision", "self_collision", "object_collision"
]


# ---------------------------------------------------------------- the held object


@dataclass(frozen=True, eq=False)
class AttachedObject:
    """A held object as spheres fixed in the TCP frame.

    centers_tcp: (K, 3) sphere centres in the TCP frame (float64); radii: (K,).
    support: (P,) bool over the scene's primitive columns, or None: primitives the object may touch
        while it is within `release_distance` (m) of its start or end position (its support).
    """

    centers_tcp: Tensor
    radii: Tensor
    support: Tensor | None = None
    release_distance: float = 0.03

    def __post_init__(self) -> None:
        K = self.radii.shape[0] if self.radii.ndim == 1 else -1
        if self.centers_tcp.shape != (K, 3) or K < 1:
            raise InputError(
                f"AttachedObject: centers_tcp must be (K, 3) and radii (K,), K >= 1; got "
                f"{tuple(self.centers_tcp.shape)} and {tuple(self.radii.shape)}"
            )
        if not bool(torch.isfinite(self.centers_tcp).all()) or not bool((self.radii > 0).all()):
            raise InputError("AttachedObject: centres must be finite and radii > 0")
        if self.support is not None and (self.support.ndim != 1 or self.support.dtype != torch.bool):
            raise InputError(f"AttachedObject.support must be a (P,) bool tensor, got {self.support.dtype}")
        if not self.release_distance >= 0:
            raise InputError(f"AttachedObject.release_distance must be >= 0, got {self.release_distance}")


def _check_pose(T: Tensor, name: str) -> Tensor:
    T = torch.as_tensor(T, dtype=torch.float64)
    if T.shape != (4, 4) or not bool(torch.isfinite(T).all()):
        raise InputError(f"{name}: expected a finite (4, 4) transform, got shape {tuple(T.shape)}")
    return T


def attached_spheres(
    T_tcp_obj: Tensor, centers_obj: Tensor, radii: Tensor, support: Tensor | None = None
) -> AttachedObject:
    """An `AttachedObject` from spheres given in the object frame: centers_obj (K, 3), radii (K,)."""
    T = _check_pose(T_tcp_obj, "T_tcp_obj")
    c = torch.as_tensor(centers_obj, dtype=torch.float64).reshape(-1, 3)
    centers_tcp = c @ T[:3, :3].T + T[:3, 3]  # (K, 3)
    return AttachedObject(centers_tcp, torch.as_tensor(radii, dtype=torch.float64).reshape(-1), support)


def attached_box(
    T_tcp_obj: Tensor, half_extents: Tensor, cell: float = 0.03, support: Tensor | None = None
) -> AttachedObject:
    """Spheres covering an object's bounding box (half extents (3,) in the object frame).

    The box is split into n_i = ceil(2 h_i / cell) equal cells per axis; one sphere sits at each
    cell centre with the radius of the cell's circumscribed sphere, so the whole box is covered
    (the spheres bulge out of it by at most cell / 2 * (sqrt(3) - 1)).
    """
    h = torch.as_tensor(half_extents, dtype=torch.float64).reshape(-1)
    if h.shape != (3,) or not bool((h > 0).all()) or not cell > 0:
        raise InputError(
            f"attached_box: half_extents must be 3 positive values and cell > 0, got {h}, {cell}"
        )
    n = torch.clamp(torch.ceil(2 * h / cell), min=1).long()  # (3,)
    size = 2 * h / n  # (3,) cell edges
    axes = [-h[i] + size[i] * (torch.arange(int(n[i]), dtype=torch.float64) + 0.5) for i in range(3)]
    centers = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)  # (K, 3)
    radius = 0.5 * float(torch.linalg.vector_norm(size))
    return attached_spheres(T_tcp_obj, centers, torch.full((centers.shape[0],), radius), support)


def _T_gripper_tcp(dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.as_tensor(np.array(chain_arrays().T_gripper_tcp), dtype=dtype, device=device)


def object_centers(T_base_link: Tensor, obj: AttachedObject) -> Tensor:
    """Held-object sphere centres in the base frame: T_base_link (..., 9, 4, 4) -> (..., K, 3)."""
    T_base_gripper = T_base_link[..., -1, :, :]  # the gripper base ("base", last of LINK_BODIES)
    T_g = _T_gripper_tcp(T_base_link.dtype, T_base_link.device)
    c = obj.centers_tcp.to(T_base_link) @ T_g[:3, :3].T + T_g[:3, 3]  # (K, 3) in the gripper frame
    return torch.einsum("...ij,kj->...ki", T_base_gripper[..., :3, :3], c) + T_base_gripper[..., None, :3, 3]


def object_scene_distance(
    centers: Tensor, obj: AttachedObject, prims: Primitives, p_start: Tensor, p_end: Tensor
) -> Tensor:
    """Signed distances of the object's spheres to the primitives: centers (..., K, 3) -> (..., K, P).

    Support primitives read +inf while the object's first sphere is within `release_distance` of
    its position p_start / p_end (3,) at the segment's ends.
    """
    d = sphere_distances(centers, obj.radii.to(centers), prims)  # (..., K, P)
    if obj.support is None:
        return d
    if obj.support.shape != (prims.num,):
        raise InputError(
            f"AttachedObject.support: expected shape ({prims.num},), got {tuple(obj.support.shape)}"
        )
    p = centers[..., 0, :].detach()  # (..., 3) the gate is not differentiated
    near = (
        torch.minimum(
            torch.linalg.vector_norm(p - p_start.to(p), dim=-1),
            torch.linalg.vector_norm(p - p_end.to(p), dim=-1),
        )
        < obj.release_distance
    )  # (...,)
    ignore = near[..., None, None] & obj.support.to(d.device)[None, :]  # (..., 1, P)
    return torch.where(ignore, torch.inf, d)


def _arm_spheres(sph: RobotSpheres) -> Tensor:
    """Indices (A,) of the robot spheres on OBJECT_CHECKED_LINKS."""
    links = torch.tensor([sph.link_names.index(n) for n in OBJECT_CHECKED_LINKS])
    return torch.isin(sph.link_index, links).nonzero()[:, 0]


def object_arm_distance(
    centers: Tensor, robot_centers: Tensor, obj: AttachedObject, sph: RobotSpheres
) -> Tensor:
    """Distances of object spheres (..., K, 3) to the arm spheres of OBJECT_CHECKED_LINKS: (..., K, A).

    Dense and exact; the planner and the checker use `object_arm_distance_broad`, which gives the
    same values for every entry that can be below its cutoff at a fraction of the cost.
    """
    arm = _arm_spheres(sph).to(centers.device)  # (A,)
    gap = centers[..., :, None, :] - robot_centers[..., None, arm, :]  # (..., K, A, 3)
    r = obj.radii.to(centers)[:, None] + sph.radii.to(centers)[arm][None, :]
    return torch.linalg.vector_norm(gap, dim=-1) - r


def object_arm_distance_broad(
    centers: Tensor, robot_centers: Tensor, obj: AttachedObject, sph: RobotSpheres, cutoff: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The entries of `object_arm_distance` that might be below `cutoff`, as flat lists.

    centers: (N, K, 3) object sphere centres; robot_centers: (N, S, 3). Returns (d, n, k, a), each
    (E,): the signed distance, the configuration, the object sphere and the arm sphere (index into
    OBJECT_CHECKED_LINKS' spheres, as in the dense version). Broad phase: one bounding sphere of
    the held object (centre = mean of its sphere centres, a rigid point of the object) against
    every arm sphere; pairs whose bound is farther than `cutoff` are provably farther for every
    object sphere and are skipped. A held box has hundreds of spheres (a tray ~280) and the arm
    links rarely come near it, so the dense (N, K, A, 3) gap was most of a carrying segment's cost.
    """
    arm = _arm_spheres(sph).to(centers.device)  # (A,)
    r_obj = obj.radii.to(centers)  # (K,)
    r_arm = sph.radii.to(centers)[arm]  # (A,)
    mean_tcp = obj.centers_tcp.mean(dim=0)
    bound_r = float((torch.linalg.vector_norm(obj.centers_tcp - mean_tcp, dim=-1) + obj.radii).max())
    rc = robot_centers[:, arm]  # (N, A, 3)
    with torch.no_grad():
        c_bound = centers.mean(dim=-2)  # (N, 3)
        d_bound = torch.linalg.vector_norm(rc - c_bound[:, None, :], dim=-1) - bound_r - r_arm  # (N, A)
        n, a = (d_bound < cutoff).nonzero(as_tuple=True)  # (E0,)
    K = centers.shape[-2]
    gap = centers[n] - rc[n, a][:, None, :]  # (E0, K, 3)
    d = torch.linalg.vector_norm(gap, dim=-1) - r_obj[None, :] - r_arm[a][:, None]  # (E0, K)
    k = torch.arange(K, device=centers.device).repeat(n.shape[0])
    return d.reshape(-1), n.repeat_interleave(K), k, a.repeat_interleave(K)


# ---------------------------------------------------------------- robot distances from sphere centres


def table_mount_mask(sph: RobotSpheres, prims: Primitives) -> Tensor:
    """(S, P) True where a sphere of a table-mounted link meets a half-space (ignored, as in collision.py)."""
    mounted = torch.tensor([sph.link_names.index(n) for n in TABLE_MOUNTED_LINKS])
    on_mount = torch.isin(sph.link_index, mounted)  # (S,)
    return on_mount[:, None] & (prims.kinds == Kind.HALFSPACE)[None, :]


def scene_distance_from_centers(centers: Tensor, sph: RobotSpheres, prims: Primitives) -> Tensor:
    """`collision.robot_scene_distance` from precomputed centres (..., S, 3) -> (..., S, P)."""
    d = sphere_distances(centers, sph.radii.to(centers), prims)
    return torch.where(table_mount_mask(sph, prims).to(d.device), torch.inf, d)


@dataclass(frozen=True, eq=False)
class _LinkBounds:
    """Per-link bounding spheres, and the self-collision sphere pairs grouped by link pair.

    member: (L, S), row l = 1/count on the spheres of link l (their centres' mean is the bound's
    centre); radius: (L,) bounding radius about that mean (rigid, so valid in any configuration).
    pairs: (Q, 2) the sphere pairs of `self_collision_pairs`, sorted by link pair;
    link_pairs: (G, 2) the distinct link pairs; start, count: (G,) their slices of `pairs`.
    """

    member: Tensor
    radius: Tensor
    pairs: Tensor
    link_pairs: Tensor
    start: Tensor
    count: Tensor


_BOUNDS: dict[int, _LinkBounds] = {}


def _link_bounds(sph: RobotSpheres) -> _LinkBounds:
    key = id(sph)
    if key not in _BOUNDS:
        L = len(sph.link_names)
        onehot = torch.nn.functional.one_hot(sph.link_index, L).T.to(torch.float64)  # (L, S)
        member = onehot / onehot.sum(dim=1, keepdim=True).clamp(min=1.0)
        mean = member @ sph.centers_link  # (L, 3) per-link mean in the link's own frame
        spread = torch.linalg.vector_norm(sph.centers_link - mean[sph.link_index], dim=-1) + sph.radii  # (S,)
        radius = torch.zeros(L, dtype=torch.float64).scatter_reduce(0, sph.link_index, spread, "amax")
        pairs = self_collision_pairs(sph)
        code = sph.link_index[pairs[:, 0]] * L + sph.link_index[pairs[:, 1]]  # (Q,)
        order = torch.argsort(code, stable=True)
        groups, count = torch.unique_consecutive(code[order], return_counts=True)
        start = torch.cumsum(count, 0) - count
        link_pairs = torch.stack([groups // L, groups % L], dim=1)
        _BOUNDS[key] = _LinkBounds(member, radius, pairs[order], link_pairs, start, count)
    return _BOUNDS[key]


def self_distance_broad(centers: Tensor, sph: RobotSpheres, margin: float) -> tuple[Tensor, Tensor, Tensor]:
    """Self-collision distances of the (configuration, sphere pair) entries that might be below `margin`.

    centers: (N, S, 3) robot sphere centres. Returns (d (E,), config (E,), pair (E,)): the signed
    distance, the configuration index and the index into `_link_bounds(sph).pairs` of each
    evaluated entry. Every entry left out is farther than `margin` (its links' bounding spheres are).
    """
    b = _link_bounds(sph)
    dev = centers.device
    link_c = torch.einsum("ls,nsk->nlk", b.member.to(centers), centers.detach())  # (N, L, 3) per-link means
    lp = b.link_pairs.to(dev)
    gap_l = torch.linalg.vector_norm(link_c[:, lp[:, 0]] - link_c[:, lp[:, 1]], dim=-1)  # (N, G)
    R = b.radius.to(centers)
    n, g = (gap_l - R[lp[:, 0]] - R[lp[:, 1]] < margin).nonzero(as_tuple=True)  # active (config, link pair)
    count = b.count.to(dev)[g]  # (A,)
    n = torch.repeat_interleave(n, count)  # (E,)
    first = torch.repeat_interleave(b.start.to(dev)[g] - (torch.cumsum(count, 0) - count), count)
    k = first + torch.arange(n.shape[0], device=dev)  # (E,) pair index
    pairs = b.pairs.to(dev)[k]  # (E, 2)
    gap = centers[n, pairs[:, 0]] - centers[n, pairs[:, 1]]  # (E, 3)
    radii = sph.radii.to(centers)
    return torch.linalg.vector_norm(gap, dim=-1) - radii[pairs[:, 0]] - radii[pairs[:, 1]], n, k


# ---------------------------------------------------------------- broad phase against the scene

BROAD_CUTOFF = 0.05  # m: pairs whose bounds are farther than margin + this are not resolved


def bound_distances(centers: Tensor, radii: Tensor | float, prims: Primitives) -> Tensor:
    """Lower bounds of the distances from spheres (N, M, 3) with radii (M,) (or one radius) to the
    scene's primitives: (N, M, P). Exact for half-spaces, through enclosing spheres for the rest."""
    pc, pr = bounding_spheres(prims)
    r = torch.as_tensor(radii, dtype=centers.dtype)
    r = r[None, :, None] if r.ndim == 1 else r
    d = torch.linalg.vector_norm(centers[:, :, None, :] - pc.to(centers), dim=-1) - pr.to(centers) - r
    plane = prims.kinds == Kind.HALFSPACE
    if bool(plane.any()):
        normal, offset = prims.plane_normal.to(centers), prims.plane_offset.to(centers)
        d_plane = torch.einsum("nmk,hk->nmh", centers, normal) - offset - r
        d[..., plane] = d_plane
    return d


@dataclass
class _Hit:
    """Smallest distance seen and the earliest entry below the margin: (config, row, column, d)."""

    d_min: float = math.inf
    first: tuple[int, int, int, float] | None = None

    def add(self, d: Tensor, rows: Tensor, cols_i: Tensor, cols_j: Tensor, margin: float) -> None:
        """d (R, I', J') over configurations `rows`, row indices cols_i, column indices cols_j."""
        if not d.numel():
            return
        self.d_min = min(self.d_min, float(d.min()))
        bad = (d < margin).nonzero()
        if bad.numel():
            k = int(torch.argmin(rows[bad[:, 0]]))
            a, i, j = (int(v) for v in bad[k])
            n = int(rows[a])
            if self.first is None or n < self.first[0]:
                self.first = (n, int(cols_i[i]), int(cols_j[j]), float(d[a, i, j]))


def robot_scene_hits(
    centers: Tensor, sph: RobotSpheres, prims: Primitives, margin: float, cutoff: float = BROAD_CUTOFF
) -> _Hit:
    """Robot spheres (N, S, 3) vs the scene through a per-link broad phase.

    Each link's bounding sphere is tested against each primitive's; for every link, only the
    configurations and primitives whose bounds come within margin + cutoff are evaluated exactly
    (that link's spheres only). The result equals the dense `scene_distance_from_centers` check for
    every entry below margin + cutoff. Why: the scene has 20-70 primitives (the plate and bowls
    are box compounds) and most of them are far from most links, so the dense (N, S, P) check was
    most of the planner's time.
    """
    b = _link_bounds(sph)
    link_c = torch.einsum("ls,nsk->nlk", b.member.to(centers), centers)  # (N, L, 3)
    near = bound_distances(link_c, b.radius.to(centers), prims) < margin + cutoff  # (N, L, P)
    mount = table_mount_mask(sph, prims)  # (S, P)
    hit = _Hit()
    for link in range(len(sph.link_names)):
        rows = near[:, link].any(dim=1).nonzero()[:, 0]
        if not rows.numel():
            continue
        cols = near[rows, link].any(dim=0).nonzero()[:, 0]
        s_idx = (sph.link_index == link).nonzero()[:, 0]
        d = sphere_distances(
            centers[rows][:, s_idx], sph.radii.to(centers)[s_idx], select_columns(prims, cols)
        )
        d = torch.where(mount[s_idx][:, cols], torch.inf, d)
        hit.add(d, rows, s_idx, cols, margin)
    return hit


def scene_hinge_broad(
    centers: Tensor, sph: RobotSpheres, prims: Primitives, margin: float, cutoff: float = BROAD_CUTOFF
) -> Tensor:
    """sum over spheres and primitives of max(0, (margin - d) / margin)^2 per configuration: (N,).

    Robot spheres (N, S, 3) vs the scene through the per-link broad phase of `robot_scene_hits`
    (differentiable in `centers`). Equal to the dense sum: every skipped pair is farther than
    margin + cutoff, where the hinge is zero.
    """
    b = _link_bounds(sph)
    with torch.no_grad():
        link_c = torch.einsum("ls,nsk->nlk", b.member.to(centers), centers)  # (N, L, 3)
        near = bound_distances(link_c, b.radius.to(centers), prims) < margin + cutoff  # (N, L, P)
    mount = table_mount_mask(sph, prims).to(centers.device)  # (S, P)
    out = centers.new_zeros(centers.shape[0])
    for link in range(len(sph.link_names)):
        rows = near[:, link].any(dim=1).nonzero()[:, 0]
        if not rows.numel():
            continue
        cols = near[rows, link].any(dim=0).nonzero()[:, 0]
        s_idx = (sph.link_index == link).nonzero()[:, 0].to(centers.device)
        sub = select_columns(prims, cols.cpu()).to(dtype=centers.dtype, device=centers.device)
        d = sphere_distances(centers[rows][:, s_idx], sph.radii.to(centers)[s_idx], sub)  # (R, s, c)
        d = torch.where(mount[s_idx][:, cols], torch.inf, d)
        pen = torch.relu((margin - d) / margin).square().flatten(1).sum(dim=1)
        out = out.index_add(0, rows, pen)
    return out


def _object_near_columns(
    c_obj: Tensor, obj: AttachedObject, prims: Primitives, margin: float, cutoff: float
) -> tuple[Tensor, Tensor, AttachedObject]:
    """(rows, cols, object with its support mask cut to cols) of configurations c_obj (N, K, 3)
    whose held-object bound comes within margin + cutoff of a primitive's bound."""
    mean_tcp = obj.centers_tcp.mean(dim=0)
    bound_r = float((torch.linalg.vector_norm(obj.centers_tcp - mean_tcp, dim=-1) + obj.radii).max())
    with torch.no_grad():
        c_bound = c_obj.mean(dim=-2, keepdim=True)  # (N, 1, 3)
        near = bound_distances(c_bound, bound_r, prims)[:, 0] < margin + cutoff  # (N, P)
        rows = near.any(dim=1).nonzero()[:, 0]
        cols = near[rows].any(dim=0).nonzero()[:, 0]
    support = obj.support[cols.cpu()] if obj.support is not None else None
    return rows, cols, AttachedObject(obj.centers_tcp, obj.radii, support, obj.release_distance)


def object_scene_hinge_broad(
    c_obj: Tensor, obj: AttachedObject, prims: Primitives, ends: tuple[Tensor, Tensor], margin: float,
    cutoff: float = BROAD_CUTOFF,
) -> Tensor:  # fmt: skip
    """Hinge penalty (N,) of the held object's spheres (N, K, 3) vs the scene, through the
    object's bounding sphere (equal to the dense sum; differentiable in c_obj)."""
    out = c_obj.new_zeros(c_obj.shape[0])
    rows, cols, sub = _object_near_columns(c_obj, obj, prims, margin, cutoff)
    if not rows.numel():
        return out
    p = select_columns(prims, cols.cpu()).to(dtype=c_obj.dtype, device=c_obj.device)
    d = object_scene_distance(c_obj[rows], sub, p, *ends)  # (R, K, C)
    pen = torch.relu((margin - d) / margin).square().flatten(1).sum(dim=1)
    return out.index_add(0, rows, pen)


def object_scene_hits(
    c_obj: Tensor, obj: AttachedObject, prims: Primitives, ends: tuple[Tensor, Tensor], margin: float,
    cutoff: float = BROAD_CUTOFF,
) -> _Hit:  # fmt: skip
    """Held-object spheres (N, K, 3) vs the scene through the object's bounding sphere (as above)."""
    hit = _Hit()
    rows, cols, sub = _object_near_columns(c_obj, obj, prims, margin, cutoff)
    if not rows.numel():
        return hit
    d = object_scene_distance(c_obj[rows], sub, select_columns(prims, cols), *ends)  # (R, K, C)
    hit.add(d, rows, torch.arange(c_obj.shape[1]), cols, margin)
    return hit


# ---------------------------------------------------------------- the report


@dataclass(frozen=True)
class Violation:
    """The first thing a trajectory breaks.

    kind: which check. time: seconds from the trajectory's first sample. index: the joint (0-6)
    for limit kinds; the robot sphere for scene and self collisions (the first sphere of the pair);
    the held object's sphere for object collisions. other: -1 for limit kinds; the primitive
    column (scene); the second sphere (self); for the object, k < P is the primitive column and
    k >= P the (k - P)-th sphere of the arm links OBJECT_CHECKED_LINKS. value, limit: the
    offending quantity and its bound (rad, rad/s, rad/s^2, rad/s^3, or m of signed distance).
    """

    kind: ViolationKind
    time: float
    index: int
    other: int
    value: float
    limit: float

    def describe(self) -> str:
        what = f"joint {self.index + 1}" if self.other < 0 else f"sphere {self.index} / {self.other}"
        return f"{self.kind} at t = {self.time:.3f} s ({what}): {self.value:.4g} vs limit {self.limit:.4g}"


@dataclass(frozen=True)
class FeasibilityReport:
    """Outcome of `check_trajectory`.

    feasible: no violation. violation: the first one in time (None when feasible).
    violations: the first violation of each kind that occurred, in time order.
    max_*_ratio: max over time and joints of |x| / limit (jerk always reported).
    min_*_distance: smallest signed distance (m) seen (+inf when nothing was checked).
    num_collision_samples: configurations collision-checked; num_derivative_samples: FD grid size.
    """

    feasible: bool
    violation: Violation | None
    violations: tuple[Violation, ...]
    max_velocity_ratio: float
    max_acceleration_ratio: float
    max_jerk_ratio: float
    min_scene_distance: float
    min_self_distance: float
    min_object_distance: float
    num_collision_samples: int
    num_derivative_samples: int


# ---------------------------------------------------------------- sampling


def collision_times(traj: TimedTrajectory, max_joint_step: float, interp: Interp) -> np.ndarray:
    """Times (N,) at which consecutive interpolated configurations differ by <= max_joint_step per joint.

    Starts from the chord lengths of each interval and refines (doubling the offending intervals)
    until the interpolated samples themselves satisfy the bound (a cubic can bow beyond its chord).
    """
    t = traj.t
    counts = np.maximum(1, np.ceil(np.abs(np.diff(traj.q, axis=0)).max(axis=1) / max_joint_step)).astype(int)
    for _ in range(6):
        times = np.concatenate(
            [t[i] + (t[i + 1] - t[i]) * np.arange(c) / c for i, c in enumerate(counts)] + [t[-1:]]
        )
        step = np.abs(np.diff(traj.sample(times, interp), axis=0)).max(axis=1)  # (N - 1,)
        interval = np.repeat(np.arange(len(counts)), counts)
        too_big = np.zeros(len(counts), dtype=bool)
        too_big[interval[step > max_joint_step * (1 + 1e-9)]] = True
        if not too_big.any():
            break
        counts[too_big] *= 2
    return times


def derivative_grid(
    traj: TimedTrajectory, dt_check: float, interp: Interp
) -> tuple[np.ndarray, np.ndarray, float]:
    """Uniform grid over the trajectory with spacing h <= dt_check: times (M,), q (M, 7), h."""
    m = max(1, math.ceil((traj.t[-1] - traj.t[0]) / dt_check - 1e-9))
    times = np.linspace(traj.t[0], traj.t[-1], m + 1)
    return times, traj.sample(times, interp), float(times[1] - times[0])


def _first_limit(x: np.ndarray, limit: np.ndarray, tol: float) -> tuple[int, int] | None:
    """(sample, joint) of the first |x| above limit (1 + tol) for x (M, 7), or None."""
    bad = np.abs(x) > limit * (1 + tol)
    if not bad.any():
        return None
    k = int(np.argmax(bad.any(axis=1)))
    return k, int(np.argmax(bad[k]))


def _derivative_violations(
    times: np.ndarray, q: np.ndarray, h: float, limits: JointLimits, check_jerk: bool, tol: float
) -> tuple[list[Violation], tuple[float, float, float]]:
    """Limit violations and max ratios of forward finite differences on a uniform grid."""
    found: list[Violation] = []
    ratios: list[float] = []
    x = q
    for kind, lim in (("velocity", limits.v_max), ("acceleration", limits.a_max), ("jerk", limits.j_max)):
        x = np.diff(x, axis=0) / h  # (M - order, 7)
        ratios.append(float((np.abs(x) / lim).max()) if len(x) else 0.0)
        hit = _first_limit(x, lim, tol) if (kind != "jerk" or check_jerk) else None
        if hit is not None:
            k, j = hit
            found.append(Violation(kind, float(times[k] - times[0]), j, -1, float(x[k, j]), float(lim[j])))  # type: ignore[arg-type]
    return found, (ratios[0], ratios[1], ratios[2])


# ---------------------------------------------------------------- collisions


def _first_negative(d: Tensor, margin: float) -> tuple[int, int, int] | None:
    """(sample, i, j) of the first entry below margin in d (N, I, J), or None."""
    bad = d < margin
    if not bool(bad.any()):
        return None
    n = int(bad.flatten(1).any(dim=1).nonzero()[0, 0])
    i, j = (int(v) for v in bad[n].nonzero()[0])
    return n, i, j


@dataclass
class _Distances:
    """Running minima and first hits over collision chunks."""

    scene: float = math.inf
    self_: float = math.inf
    obj: float = math.inf


def _chunk_collisions(
    q: Tensor,
    offset: int,
    times: np.ndarray,
    prims: Primitives,
    sph: RobotSpheres,
    obj: AttachedObject | None,
    ends: tuple[Tensor, Tensor] | None,
    margin: float,
    acc: _Distances,
) -> list[Violation]:
    """Collision violations in one chunk q (N, 7) whose first sample is `offset` in `times`."""
    found: list[Violation] = []
    T_base_link = fk_links(q)  # (N, 9, 4, 4)
    centers = spheres_in_base(T_base_link, sph)  # (N, S, 3)

    def hit(kind: ViolationKind, d: Tensor) -> None:
        first = _first_negative(d, margin)
        if first is not None:
            n, i, j = first
            found.append(Violation(kind, float(times[offset + n] - times[0]), i, j, float(d[first]), margin))

    if prims.num:
        scene = robot_scene_hits(centers, sph, prims, margin)
        acc.scene = min(acc.scene, scene.d_min)
        if scene.first is not None:
            n, i, j, d_ij = scene.first
            found.append(
                Violation("scene_collision", float(times[offset + n] - times[0]), i, j, d_ij, margin)
            )
    d_self, n_self, k_self = self_distance_broad(centers, sph, max(margin, 0.0) + 0.05)
    if d_self.numel():
        acc.self_ = min(acc.self_, float(d_self.min()))
        bad = (d_self < margin).nonzero()[:, 0]
        if bad.numel():
            e = int(bad[torch.argmin(n_self[bad])])  # the earliest configuration with a self contact
            i, j = (int(v) for v in _link_bounds(sph).pairs[k_self[e]])
            t_hit = float(times[offset + int(n_self[e])] - times[0])
            found.append(Violation("self_collision", t_hit, i, j, float(d_self[e]), margin))
    if obj is not None:
        assert ends is not None
        c_obj = object_centers(T_base_link, obj)  # (N, K, 3)
        hits: list[Violation] = []  # the earliest of object-vs-scene and object-vs-arm is reported
        if prims.num:
            on_scene = object_scene_hits(c_obj, obj, prims, ends, margin)
            acc.obj = min(acc.obj, on_scene.d_min)
            if on_scene.first is not None:
                n, i, j, d_ij = on_scene.first
                hits.append(
                    Violation("object_collision", float(times[offset + n] - times[0]), i, j, d_ij, margin)
                )
        cutoff = max(margin, 0.0) + 0.05
        d_arm, n_arm, k_arm, a_arm = object_arm_distance_broad(c_obj, centers, obj, sph, cutoff)
        if d_arm.numel():
            acc.obj = min(acc.obj, float(d_arm.min()))
            bad = (d_arm < margin).nonzero()[:, 0]
            if bad.numel():  # arm columns follow the P primitive columns
                e = int(bad[torch.argmin(n_arm[bad])])
                t_hit = float(times[offset + int(n_arm[e])] - times[0])
                k, other = int(k_arm[e]), prims.num + int(a_arm[e])
                hits.append(Violation("object_collision", t_hit, k, other, float(d_arm[e]), margin))
        if hits:
            found.append(min(hits, key=lambda v: v.time))
    return found


def _object_ends(q: np.ndarray, obj: AttachedObject | None) -> tuple[Tensor, Tensor] | None:
    """Positions (3,) of the held object's first sphere at the first and last configuration."""
    if obj is None:
        return None
    ends = torch.as_tensor(q[[0, -1]], dtype=torch.float64)
    c = object_centers(fk_links(ends), obj)  # (2, K, 3)
    return c[0, 0], c[1, 0]


def collision_violations(
    q: np.ndarray,
    times: np.ndarray,
    prims: Primitives,
    attached: AttachedObject | None = None,
    margin: float = 0.0,
    spheres: RobotSpheres | None = None,
) -> tuple[list[Violation], _Distances]:
    """First collision violation of each kind over configurations q (N, 7) at `times` (N,)."""
    sph = robot_spheres() if spheres is None else spheres
    p = prims.to(dtype=torch.float64)
    ends = _object_ends(q, attached)
    acc = _Distances()
    first: dict[str, Violation] = {}
    with torch.no_grad():
        for start in range(0, len(q), CHUNK):
            chunk = torch.as_tensor(q[start : start + CHUNK], dtype=torch.float64)
            for v in _chunk_collisions(chunk, start, times, p, sph, attached, ends, margin, acc):
                first.setdefault(v.kind, v)
    return list(first.values()), acc


# ---------------------------------------------------------------- the check


def position_violations(q: np.ndarray, times: np.ndarray, limits: JointLimits) -> list[Violation]:
    """The first sample of q (N, 7) at times (N,) below q_min and the first above q_max (at most
    one Violation each, kind "position"); positions have no tolerance: the limits are the joints'
    mechanical range."""
    found = []
    for bound_of, bad in ((limits.q_min, q < limits.q_min), (limits.q_max, q > limits.q_max)):
        if bad.any():
            k = int(np.argmax(bad.any(axis=1)))
            j = int(np.argmax(bad[k]))
            found.append(Violation("position", float(times[k]), j, -1, float(q[k, j]), float(bound_of[j])))
    return found


def _check_inputs(q: np.ndarray, t: np.ndarray) -> None:
    if q.ndim != 2 or q.shape[1] != 7 or t.shape != (q.shape[0],) or q.shape[0] < 2:
        raise InputError(
            f"check_trajectory: expected q (T, 7) and t (T,) with T >= 2, got {q.shape}, {t.shape}"
        )


def check_trajectory(
    q: np.ndarray | Tensor,
    t: np.ndarray | Tensor,
    prims: Primitives,
    *,
    attached: AttachedObject | None = None,
    limits: JointLimits = LIMITS,
    margin: float = 0.0,
    max_joint_step: float = 0.01,
    dt_check: float = 0.002,
    interp: Interp = "cubic",
    check_derivatives: bool = True,
    check_jerk: bool = False,
    limit_tolerance: float = 1e-6,
    spheres: RobotSpheres | None = None,
) -> FeasibilityReport:
    """Check a timed trajectory q (T, 7), t (T,) against limits and collisions at fine resolution.

    prims: the scene (without the held object; pass that as `attached`). margin: required
    clearance (m) for every collision check (0 = touching is the limit). interp: how the
    trajectory is interpolated between its samples ("cubic" spline or "linear"), which must be the
    way the executor interpolates it. check_derivatives=False checks positions and collisions only
    (for paths whose timing is set later). Limits are exceeded when |x| > limit (1 + limit_tolerance).
    """
    q_np = (
        np.asarray(torch.as_tensor(q).detach().cpu().double())
        if isinstance(q, Tensor)
        else np.asarray(q, float)
    )
    t_np = (
        np.asarray(torch.as_tensor(t).detach().cpu().double())
        if isinstance(t, Tensor)
        else np.asarray(t, float)
    )
    _check_inputs(q_np, t_np)
    traj = TimedTrajectory(t_np, q_np)
    found: list[Violation] = []
    ratios = (0.0, 0.0, 0.0)
    m = 0
    if check_derivatives:
        times_d, q_d, h = derivative_grid(traj, dt_check, interp)
        m = len(times_d)
        found_d, ratios = _derivative_violations(times_d, q_d, h, limits, check_jerk, limit_tolerance)
        found += found_d
    times_c = collision_times(traj, max_joint_step, interp)
    q_c = traj.sample(times_c, interp)  # (N, 7)
    found += position_violations(q_c, times_c - times_c[0], limits)
    found_c, dist = collision_violations(q_c, times_c, prims, attached, margin, spheres)
    found += found_c
    ordered = tuple(sorted(found, key=lambda v: v.time))
    return FeasibilityReport(
        feasible=not ordered,
        violation=ordered[0] if ordered else None,
        violations=ordered,
        max_velocity_ratio=ratios[0],
        max_acceleration_ratio=ratios[1],
        max_jerk_ratio=ratios[2],
        min_scene_distance=dist.scene,
        min_self_distance=dist.self_,
        min_object_distance=dist.obj,
        num_collision_samples=len(times_c),
        num_derivative_samples=m,
    )
