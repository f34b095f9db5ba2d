"""Placements sampled jointly for every place action of a skeleton (batched particles).

A greedy planner that places the first toy in the middle of the plate can leave no room for
the next two. cuTAMP avoids this by sampling the continuous parameters of a whole skeleton at
once and refining them together; this module does the same for placements:

1. P particles, each assigning a planar pose (x, y, yaw in the target region's frame) to
   every place action of the skeleton at once: a tensor (P, A, 3).
2. Vectorised constraint violations (metres, hinge): each object's footprint inside its target
   region's inside area (stability: the parts low enough to touch the floor rest on the flat
   inside, shrunk by a margin; parts above the rim may overhang it); no overlap between the
   placed objects, nor with the objects present at that step of the skeleton (objects not
   moved, containers, objects not yet picked), with clearance margins; a table placement also
   keeps its footprint centre in the workspace and stays `container_clearance` away from every
   container (the banana goes beside the tray, not against it).
3. All particles are refined together by Adam on the summed squared violations; a particle
   counts as feasible when every violation is ~0 (`tol`). Feasible particles are scored by
   their smallest slack (the tightest gap, capped), so spread-out arrangements come first.

Footprints are unions of discs that *cover* each object's top view (`footprint_discs`), so
disc-disc separation implies the real footprints are separated (conservative). Every object
rests upright: its frame sits on the support's floor and only its yaw varies.

`greedy_placements` is the baseline that motivates this: it places the actions one at a time,
each at the most central feasible spot, with the earlier ones frozen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import ConfigError, InputError
from datafarm.planning.symbolic import TABLE, Action, Problem, Skeleton, is_container, place_actions
from datafarm.tasks.objects import ObjectKind, RoundContainer, Tray
from datafarm.tasks.scenes import WorkspaceConfig

_PAD = 0.001  # the optimiser aims 1 mm inside every constraint
_DTYPE = torch.float32  # ample for millimetre tolerances, twice as fast as float64


@dataclass(frozen=True)
class PlacementConfig:
    """Knobs of the placement sampler (metres, radians).

    clearance: between footprints of objects that are both on the table/in a region at once;
    container_clearance: between a table placement and any container; region_margin: the inside
    area is shrunk by this; disc_spacing: footprint discretisation; num_best: particles returned;
    score_cap: gaps beyond this do not raise the score; tol: largest violation counted as 0;
    pile_depth: containers at least this deep inside (the bowls, not the plate or the tray) hold
    piles: objects placed in the same one are not kept apart, a later one that overlaps an
    earlier one is released on top of it (the walls keep the pile in).
    """

    num_particles: int = 512
    iterations: int = 80
    rounds: int = 2
    lr_xy: float = 0.008
    lr_yaw: float = 0.1
    clearance: float = 0.02
    container_clearance: float = 0.05
    region_margin: float = 0.004
    disc_spacing: float = 0.015
    num_best: int = 16
    score_cap: float = 0.05
    tol: float = 1e-5
    pile_depth: float = 0.04

    def __post_init__(self) -> None:
        for name in ("num_particles", "num_best", "rounds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"PlacementConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.iterations < 0:
            raise ConfigError(f"PlacementConfig.iterations must be >= 0, got {self.iterations}")
        for name in ("clearance", "container_clearance", "region_margin", "score_cap"):
            if not 0.0 <= getattr(self, name) <= 0.2:
                raise ConfigError(f"PlacementConfig.{name} must be in [0, 0.2] m, got {getattr(self, name)}")
        for name in ("lr_xy", "lr_yaw", "disc_spacing", "tol"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"PlacementConfig.{name} must be > 0, got {getattr(self, name)}")


# --- footprints ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Footprint:
    """Discs covering an object's top view, in the object frame.

    centers: (D, 2); radii: (D,); z_low: (D,) lowest point of the part a disc covers, above the
    object's support plane (parts above a container's rim may overhang it).
    """

    centers: np.ndarray
    radii: np.ndarray
    z_low: np.ndarray


def _grid_discs(
    cx: float, cy: float, yaw: float, hx: float, hy: float, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Discs covering the rectangle (half extents hx, hy) centred at (cx, cy) turned by yaw."""
    nx, ny = max(1, math.ceil(2 * hx / spacing)), max(1, math.ceil(2 * hy / spacing))
    sx, sy = 2 * hx / nx, 2 * hy / ny
    gx = -hx + sx * (np.arange(nx) + 0.5)
    gy = -hy + sy * (np.arange(ny) + 0.5)
    local = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    c, s = math.cos(yaw), math.sin(yaw)
    pts = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
    return pts, np.full(len(pts), 0.5 * math.hypot(sx, sy))


def _segment_discs(a: np.ndarray, b: np.ndarray, r: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Discs covering the top view of a capsule from a to b (3,): a stadium of radius r."""
    length = float(np.linalg.norm(b[:2] - a[:2]))
    n = max(1, math.ceil(length / spacing)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    step = length / (n - 1)
    # A point within r of the segment is within sqrt(r^2 + (step / 2)^2) of the nearest centre.
    return a[:2] + t * (b[:2] - a[:2]), np.full(n, math.hypot(r, step / 2.0))


def footprint_discs(kind: ObjectKind, spacing: float = 0.015) -> Footprint:
    """Discs covering `kind`'s footprint: one disc for a round container, a grid for the tray,
    per primitive for the rest (spheres exact, capsules as disc chains, boxes as grids)."""
    if isinstance(kind, RoundContainer):
        return Footprint(np.zeros((1, 2)), np.array([kind.radius]), np.zeros(1))
    if isinstance(kind, Tray):
        c, r = _grid_discs(0.0, 0.0, 0.0, *kind.half_extents, 2 * spacing)
        return Footprint(c, r, np.zeros(len(r)))
    centers, radii, lows = [], [], []
    for prim in kind.primitives():
        pos = np.asarray(prim.pos, dtype=float)
        low = pos[2] - (prim.support(np.array([0.0, 0.0, -1.0])) + pos[2])
        if prim.type == "sphere":
            c, r = pos[None, :2], np.array([prim.size[0]])
        elif prim.type == "capsule":
            axis = _rotate_z_axis(prim.quat) * prim.size[1]
            c, r = _segment_discs(pos - axis, pos + axis, prim.size[0], spacing)
        else:
            u = _rotate_x_axis(prim.quat)
            yaw = math.atan2(u[1], u[0])
            ex, ey = (
                np.array([math.cos(yaw), math.sin(yaw), 0.0]),
                np.array([-math.sin(yaw), math.cos(yaw), 0.0]),
            )
            hx, hy = prim.support(ex) - pos @ ex, prim.support(ey) - pos @ ey
            c, r = _grid_discs(pos[0], pos[1], yaw, hx, hy, spacing)
        centers.append(c)
        radii.append(r)
        lows.append(np.full(len(r), low))
    return Footprint(np.concatenate(centers), np.concatenate(radii), np.concatenate(lows))


def _rotate_z_axis(quat: tuple[float, ...]) -> np.ndarray:
    w, x, y, z = quat
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def _rotate_x_axis(quat: tuple[float, ...]) -> np.ndarray:
    w, x, y, z = quat
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


# --- regions ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegionGeometry:
    """A target region in its own frame (the container's frame, the world for the table).

    T_world_region: (4, 4), upright; shape "disc" (radius) or "rect" (half_extents, centre
    `center`); floor_z / top_z: support height and rim height in the region frame (parts whose
    lowest point is above the rim may overhang); center_box: (cx, cy, hx, hy) where the
    footprint centre itself must lie (the table's reachable workspace), or None.
    """

    name: str
    T_world_region: np.ndarray
    shape: str
    radius: float = 0.0
    half_extents: tuple[float, float] = (0.0, 0.0)
    center: tuple[float, float] = (0.0, 0.0)
    floor_z: float = 0.0
    top_z: float = math.inf
    center_box: tuple[float, float, float, float] | None = None


def region_geometry(
    problem: Problem, region: str, workspace: WorkspaceConfig | None = None
) -> RegionGeometry:
    """The geometry of `region` in `problem` (a container's inside, or the table workspace)."""
    if region == TABLE:
        ws = workspace or WorkspaceConfig()
        (x0, x1), (y0, y1) = ws.table_x, ws.table_y
        (cx0, cx1), (cy0, cy1) = ws.x_range, ws.y_range
        box = ((cx0 + cx1) / 2, (cy0 + cy1) / 2, (cx1 - cx0) / 2, (cy1 - cy0) / 2)
        return RegionGeometry(
            TABLE,
            np.eye(4),
            "rect",
            half_extents=((x1 - x0) / 2, (y1 - y0) / 2),
            center=((x0 + x1) / 2, (y0 + y1) / 2),
            center_box=box,
        )
    kind = problem.kind(region)
    if not isinstance(kind, (RoundContainer, Tray)):
        raise InputError(f"region {region!r} is not a container or the table")
    T = np.asarray(problem.poses[region], dtype=float)
    if abs(T[2, 2] - 1.0) > 1e-6:
        raise InputError(f"region {region!r}: the container is not upright, cannot place on it")
    inside = kind.inside
    return RegionGeometry(
        region, T, inside.shape, inside.radius, inside.half_extents, (0.0, 0.0), inside.floor_z, inside.top_z
    )


# --- the batched problem ------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Batch:
    """Tensors of one joint placement problem with A place actions, D discs each, O obstacle discs.

    disc_c (A, D, 2), disc_r (A, D), disc_pad (A, D) True for real discs, contained (A, D) discs
    that must lie inside the region; R_reg (A, 2, 2), t_reg (A, 2) region -> world in the plane;
    region params per action; pairs (Q, 2) action index pairs a < b; pile_id (A,) region index
    for actions into a deep container (objects there may pile up, they are not separated), else -1;
    obs_c (O, 2), obs_r (O,); obs_clear (A, O) required gap, -inf where the obstacle is absent at
    that action's step.
    """

    disc_c: Tensor
    disc_r: Tensor
    disc_pad: Tensor
    contained: Tensor
    R_reg: Tensor
    t_reg: Tensor
    is_disc: Tensor
    region_r: Tensor
    region_h: Tensor
    region_c: Tensor
    center_box: Tensor
    has_box: Tensor
    pairs: Tensor
    pile_id: Tensor
    obs_c: Tensor
    obs_r: Tensor
    obs_clear: Tensor
    lo: Tensor
    hi: Tensor


def _world_discs(problem: Problem, obj: str, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Footprint discs of `obj` at its initial pose, world x-y: centres (D, 2), radii (D,)."""
    fp = footprint_discs(problem.kind(obj), spacing)
    T = np.asarray(problem.poses[obj], dtype=float)
    return fp.centers @ T[:2, :2].T + T[:2, 3], fp.radii


def _present_obstacles(problem: Problem, skeleton: Skeleton, step: int, action: Action) -> list[str]:
    """Objects at their initial pose when `action` (at index `step`) is executed, minus the held
    object and the target container: those not picked before `step`."""
    picked = {a.obj for a in skeleton[:step] if a.name == "pick"}
    return [o for o in problem.objects if o not in picked and o != action.obj and o != action.region]


def _build_batch(
    problem: Problem, skeleton: Skeleton, cfg: PlacementConfig, workspace: WorkspaceConfig | None
) -> _Batch:
    places = place_actions(skeleton)
    objs = [a.obj for _, a in places]
    if len(set(objs)) != len(objs):
        raise InputError(
            f"skeleton places an object more than once: {objs}; joint placement needs one place per object"
        )
    fps = [footprint_discs(problem.kind(o), cfg.disc_spacing) for o in objs]
    regions = [region_geometry(problem, a.region or TABLE, workspace) for _, a in places]
    A, D = len(places), max(len(f.radii) for f in fps)
    disc_c, disc_r = np.zeros((A, D, 2)), np.zeros((A, D))
    pad, contained = np.zeros((A, D), bool), np.zeros((A, D), bool)
    for a, (fp, reg) in enumerate(zip(fps, regions, strict=True)):
        n = len(fp.radii)
        disc_c[a, :n], disc_r[a, :n], pad[a, :n] = fp.centers, fp.radii, True
        contained[a, :n] = fp.z_low + reg.floor_z < reg.top_z
    obs_names = list(problem.objects)
    obs_c, obs_r, owner = [], [], []
    for i, o in enumerate(obs_names):
        c, r = _world_discs(problem, o, cfg.disc_spacing)
        obs_c.append(c)
        obs_r.append(r)
        owner.append(np.full(len(r), i))
    owner_arr = np.concatenate(owner)
    obs_clear = np.full((A, len(owner_arr)), -np.inf)
    for a, (step, action) in enumerate(places):
        for o in _present_obstacles(problem, skeleton, step, action):
            gap = (
                cfg.container_clearance
                if action.region == TABLE and is_container(problem.kind(o))
                else cfg.clearance
            )
            obs_clear[a, owner_arr == obs_names.index(o)] = gap
    keep = _relevant_obstacles(regions, fps, np.concatenate(obs_c), np.concatenate(obs_r), obs_clear)
    b = _assemble(
        regions,
        disc_c,
        disc_r,
        pad,
        contained,
        np.concatenate(obs_c)[keep],
        np.concatenate(obs_r)[keep],
        obs_clear[:, keep],
    )
    names = [r.name for r in regions]
    pile = [names.index(r.name) if r.top_z - r.floor_z >= cfg.pile_depth else -1 for r in regions]
    return _Batch(**{**{k: getattr(b, k) for k in b.__dataclass_fields__}, "pile_id": torch.tensor(pile)})


def _relevant_obstacles(
    regions: list[RegionGeometry],
    fps: list[Footprint],
    obs_c: np.ndarray,
    obs_r: np.ndarray,
    obs_clear: np.ndarray,
) -> np.ndarray:
    """(O,) bool: obstacle discs present at some action and close enough to its region to matter."""
    keep = np.zeros(len(obs_r), dtype=bool)
    for a, (reg, fp) in enumerate(zip(regions, fps, strict=True)):
        reach = float(np.max(np.linalg.norm(fp.centers, axis=1) + fp.radii))  # footprint radius
        extent = reg.radius if reg.shape == "disc" else math.hypot(*reg.half_extents)
        center = reg.T_world_region[:2, :2] @ np.asarray(reg.center) + reg.T_world_region[:2, 3]
        dist = np.linalg.norm(obs_c - center, axis=1) - obs_r
        keep |= np.isfinite(obs_clear[a]) & (dist <= extent + reach + obs_clear[a] + 1e-6)
    return keep


def _assemble(
    regions: list[RegionGeometry],
    disc_c: np.ndarray,
    disc_r: np.ndarray,
    pad: np.ndarray,
    contained: np.ndarray,
    obs_c: np.ndarray,
    obs_r: np.ndarray,
    obs_clear: np.ndarray,
) -> _Batch:
    """Pack per-action region parameters and the sampling bounds into a `_Batch`."""
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=_DTYPE)  # noqa: E731
    A = len(regions)
    boxes = [r.center_box or (0.0, 0.0, math.inf, math.inf) for r in regions]
    lo, hi = [], []
    for r in regions:
        if r.center_box is not None:
            cx, cy, hx, hy = r.center_box
        elif r.shape == "disc":
            cx, cy, hx, hy = 0.0, 0.0, r.radius, r.radius
        else:
            (cx, cy), (hx, hy) = r.center, r.half_extents
        lo.append((cx - hx, cy - hy))
        hi.append((cx + hx, cy + hy))
    return _Batch(
        disc_c=t(disc_c),
        disc_r=t(disc_r),
        disc_pad=torch.as_tensor(pad),
        contained=torch.as_tensor(contained & pad),
        R_reg=t([r.T_world_region[:2, :2] for r in regions]),
        t_reg=t([r.T_world_region[:2, 3] for r in regions]),
        is_disc=torch.tensor([r.shape == "disc" for r in regions]),
        region_r=t([r.radius for r in regions]),
        region_h=t([r.half_extents for r in regions]),
        region_c=t([r.center for r in regions]),
        center_box=t(boxes),
        has_box=torch.tensor([r.center_box is not None for r in regions]),
        pairs=torch.triu_indices(A, A, 1).T.contiguous(),
        pile_id=torch.full((A,), -1),
        obs_c=t(obs_c),
        obs_r=t(obs_r),
        obs_clear=t(obs_clear),
        lo=t(lo),
        hi=t(hi),
    )


# --- constraints --------------------------------------------------------------------------


def _discs_in_region(params: Tensor, b: _Batch) -> Tensor:
    """Footprint disc centres in each region's frame: params (P, A, 3) -> (P, A, D, 2)."""
    c, s = torch.cos(params[..., 2]), torch.sin(params[..., 2])  # (P, A)
    R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (P, A, 2, 2)
    return torch.einsum("paij,adj->padi", R, b.disc_c) + params[..., None, :2]


def _world(params: Tensor, b: _Batch) -> Tensor:
    """Footprint disc centres in the world plane: params (P, A, 3) -> (P, A, D, 2)."""
    return torch.einsum("aij,padj->padi", b.R_reg, _discs_in_region(params, b)) + b.t_reg[:, None, :]


def _pair_gaps(p_world: Tensor, b: _Batch, piles_too: bool = False) -> Tensor:
    """Disc-disc gaps (surface to surface) of every placed pair a < b: (P, A(A-1)/2, D, D).

    Pairs in the same deep container (a pile) read +inf unless `piles_too`.
    """
    ia, ib = b.pairs[:, 0], b.pairs[:, 1]
    diff = p_world[:, ia, :, None, :] - p_world[:, ib, None, :, :]  # (P, Q, D, D, 2)
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    gap = dist - b.disc_r[ia, :, None] - b.disc_r[ib, None, :]
    real = b.disc_pad[ia, :, None] & b.disc_pad[ib, None, :]  # (Q, D, D)
    if not piles_too:
        real = real & ~_piled_pairs(b)[:, None, None]
    return torch.where(real, gap, torch.inf)


def _piled_pairs(b: _Batch) -> Tensor:
    """(Q,) True for the placed pairs in the same deep container (a pile)."""
    ia, ib = b.pairs[:, 0], b.pairs[:, 1]
    return (b.pile_id[ia] == b.pile_id[ib]) & (b.pile_id[ia] >= 0)


def _obstacle_gaps(p_world: Tensor, b: _Batch) -> Tensor:
    """Gaps minus the required clearance, placed discs vs present obstacle discs: (P, A, D, O)."""
    diff = p_world[..., None, :] - b.obs_c  # (P, A, D, O, 2)
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    slack = dist - b.disc_r[..., None] - b.obs_r - b.obs_clear[:, None, :]
    return torch.where(b.disc_pad[..., None] & torch.isfinite(b.obs_clear)[:, None, :], slack, torch.inf)


def constraint_excess(
    params: Tensor, b: _Batch, cfg: PlacementConfig
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Signed constraint excess (m; > 0 violates, -inf where absent) of particles params (P, A, 3):
    containment (P, A, D), centre box (P, A, 2), placed pairs (P, Q, D, D), obstacles (P, A, D, O)."""
    inside = _containment(_discs_in_region(params, b), b, cfg.region_margin)
    box = b.center_box
    box_e = torch.where(b.has_box[:, None], (params[..., :2] - box[:, :2]).abs() - box[:, 2:], -torch.inf)
    p_world = _world(params, b)
    return inside, box_e, cfg.clearance - _pair_gaps(p_world, b), -_obstacle_gaps(p_world, b)


def _containment(p_reg: Tensor, b: _Batch, margin: float) -> Tensor:
    """How far (signed) each contained disc sticks out of its region's inside shrunk by `margin`."""
    r = b.disc_r + margin  # (A, D)
    rel = p_reg - b.region_c[:, None, :]  # (P, A, D, 2)
    e_disc = torch.sqrt((rel * rel).sum(-1) + 1e-12) + r - b.region_r[:, None]
    e_rect = (rel.abs() + r[..., None] - b.region_h[:, None, :]).amax(-1)
    return torch.where(b.contained, torch.where(b.is_disc[:, None], e_disc, e_rect), -torch.inf)


def total_violation(
    params: Tensor, b: _Batch, cfg: PlacementConfig, pad: float = 0.0
) -> tuple[Tensor, Tensor]:
    """Summed hinge violations (P,) with every requirement raised by `pad` (the optimiser aims a
    little inside the feasible set), and the largest excess at pad 0 (P,; <= tol is feasible)."""
    parts = constraint_excess(params, b, cfg)
    worst = torch.stack([_rowmax(e) for e in parts], -1).amax(-1)
    total = sum((torch.relu(e + pad).flatten(1).sum(-1) for e in parts), params.new_zeros(params.shape[0]))
    return total, worst


def _rowmax(v: Tensor) -> Tensor:
    """Max over all but the first dim; -inf for empty rows: (P, ...) -> (P,)."""
    return v.flatten(1).amax(-1) if v[0].numel() else v.new_full((v.shape[0],), -torch.inf)


def spread_score(params: Tensor, b: _Batch, cfg: PlacementConfig) -> Tensor:
    """Smallest gap beyond the required clearance over all placed pairs and obstacles, capped (P,).

    Pairs in a pile (the same bowl) count with their plain gap, negative where they overlap: a
    pile is allowed, but an arrangement side by side ranks first, and otherwise the one with the
    least overlap (a toy dropped onto the middle of a round plush toy rolls off it and can go
    over the bowl's rim).
    """
    p_world = _world(params, b)
    clearance = torch.where(_piled_pairs(b), 0.0, cfg.clearance)[None, :, None, None]  # (1, Q, 1, 1)
    pair = _pair_gaps(p_world, b, piles_too=True) - clearance
    slack = pair.flatten(1).amin(-1) if pair[0].numel() else params.new_full((params.shape[0],), torch.inf)
    obs = _obstacle_gaps(p_world, b)
    if obs[0].numel():
        slack = torch.minimum(slack, obs.flatten(1).amin(-1))
    return slack.clamp(max=cfg.score_cap)


# --- sampling and refinement ---------------------------------------------------------------


def _initial_particles(b: _Batch, num: int, gen: torch.Generator) -> Tensor:
    """Uniform particles (num, A, 3) in each region's sampling box (a disc region: in the disc)."""
    u = torch.rand((num, b.lo.shape[0], 3), generator=gen, dtype=_DTYPE)
    xy = b.lo + (b.hi - b.lo) * u[..., :2]
    # In a disc region draw uniformly in the disc (sqrt of a uniform radius) instead of its box.
    rho = torch.sqrt(u[..., 0]) * b.region_r
    phi = 2 * math.pi * u[..., 1]
    disc_xy = torch.stack([rho * torch.cos(phi), rho * torch.sin(phi)], -1)
    xy = torch.where((b.is_disc & ~b.has_box)[:, None], disc_xy, xy)
    yaw = (2 * u[..., 2] - 1) * math.pi
    return torch.cat([xy, yaw[..., None]], -1)


def refine(
    params: Tensor, b: _Batch, cfg: PlacementConfig, gen: torch.Generator, frozen: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Refine all particles together; returns each particle's first feasible state (P, A, 3) and
    whether it has one (P,). frozen: (A,) bool, actions that are not moved.

    Rounds of Adam on the summed (padded) violations; between rounds the worse half of the
    particles is replaced by jittered copies of the better half (the particles that are
    closest to feasible get more samples around them). Stops once 2 x num_best are feasible.
    """
    scale = torch.tensor([cfg.lr_xy, cfg.lr_xy, cfg.lr_yaw], dtype=_DTYPE)
    if frozen is not None:
        scale = scale * (~frozen).to(_DTYPE)[:, None]  # (A, 3)
    x, best = params.clone(), params.clone()
    found = torch.zeros(params.shape[0], dtype=torch.bool)
    per_round = max(1, -(-cfg.iterations // cfg.rounds))
    for r in range(cfg.rounds):
        x, total = _adam_round(x, b, cfg, scale, per_round, best, found)
        if int(found.sum()) >= 2 * cfg.num_best:
            break
        if r + 1 < cfg.rounds:
            x = _resample(x, total, found, scale, gen)
    return best, found


def _adam_round(
    x0: Tensor, b: _Batch, cfg: PlacementConfig, scale: Tensor, steps: int, best: Tensor, found: Tensor
) -> tuple[Tensor, Tensor]:
    """`steps` Adam steps with a cosine-decaying step size; records first-feasible states in
    `best` / `found` in place. Returns the particles and their last summed violation (P,).

    Adam's step is ~lr whatever the gradient's scale, so per-dimension step sizes come from
    optimising z in x = x0 + scale * z with lr = 1 (a frozen action has scale 0).
    """
    z = torch.zeros_like(x0, requires_grad=True)
    opt = torch.optim.Adam([z], lr=1.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=0.05)
    x, total = x0, x0.new_zeros(x0.shape[0])
    for _ in range(steps + 1):
        x = x0 + scale * z
        total, worst = total_violation(x, b, cfg, pad=_PAD)
        now = (worst <= cfg.tol) & ~found
        best[now] = x.detach()[now]
        found |= now
        if int(found.sum()) >= 2 * cfg.num_best:
            break
        opt.zero_grad()
        total.sum().backward()
        opt.step()
        sched.step()
    return x.detach(), total.detach()


def _resample(x: Tensor, total: Tensor, found: Tensor, scale: Tensor, gen: torch.Generator) -> Tensor:
    """Replace the worse half of the not-yet-feasible particles by jittered copies of the better half."""
    open_idx = torch.nonzero(~found)[:, 0]
    if open_idx.numel() < 2:
        return x
    order = open_idx[torch.argsort(total[open_idx])]
    half = order.numel() // 2
    src, dst = order[:half], order[order.numel() - half :]
    noise = torch.randn((half, *x.shape[1:]), generator=gen, dtype=_DTYPE) * scale * 2.5
    x = x.clone()
    x[dst] = x[src] + noise
    return x


# --- results ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PlacementSet:
    """Feasible joint placements of a skeleton's place actions, best first.

    actions: the place actions in skeleton order; steps: their index in the skeleton;
    T_world_obj: (K, A, 4, 4) object poses; xy_yaw: (K, A, 3) in the regions' frames;
    score: (K,) smallest slack (m, capped); num_feasible of num_particles were feasible.
    K == 0 means no feasible placement was found.
    """

    actions: tuple[Action, ...]
    steps: tuple[int, ...]
    T_world_obj: Tensor
    xy_yaw: Tensor
    score: Tensor
    num_feasible: int
    num_particles: int

    def __len__(self) -> int:
        return int(self.score.shape[0])


def object_poses(
    params: Tensor,
    problem: Problem,
    actions: list[Action],
    workspace: WorkspaceConfig | None = None,
    lift: Tensor | None = None,
) -> Tensor:
    """World poses (..., A, 4, 4) of placement params (..., A, 3): upright, on the region's floor
    raised by lift (..., A) (m; a piled object rests on the one below)."""
    out = torch.zeros((*params.shape[:-1], 4, 4), dtype=_DTYPE)
    for a, action in enumerate(actions):
        reg = region_geometry(problem, action.region or TABLE, workspace)
        c, s = torch.cos(params[..., a, 2]), torch.sin(params[..., a, 2])
        T = torch.zeros((*params.shape[:-2], 4, 4), dtype=_DTYPE)
        T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
        T[..., 2, 2] = T[..., 3, 3] = 1.0
        T[..., 0, 3], T[..., 1, 3], T[..., 2, 3] = params[..., a, 0], params[..., a, 1], reg.floor_z
        if lift is not None:
            T[..., 2, 3] += lift[..., a]
        out[..., a, :, :] = torch.as_tensor(reg.T_world_region, dtype=_DTYPE) @ T
    return out


def pile_lift(params: Tensor, b: _Batch, heights: list[float]) -> Tensor:
    """Release heights above the floor (K, A) for piles: an object whose footprint overlaps an
    earlier one in the same deep container rests on top of it (its lift + height)."""
    K, A = params.shape[0], params.shape[1]
    lift = torch.zeros((K, A), dtype=_DTYPE)
    if K == 0 or b.pairs.shape[0] == 0:
        return lift
    gaps = _pair_gaps(_world(params, b), b, piles_too=True).flatten(2).amin(-1)  # (K, Q)
    for q, (i, j) in enumerate(b.pairs.tolist()):  # i < j: i is placed first
        if b.pile_id[i] >= 0 and b.pile_id[i] == b.pile_id[j]:
            on_top = gaps[:, q] < 0.0
            lift[:, j] = torch.where(on_top, torch.maximum(lift[:, j], lift[:, i] + heights[i]), lift[:, j])
    return lift


def _result(
    params: Tensor,
    ok: Tensor,
    score: Tensor,
    problem: Problem,
    skeleton: Skeleton,
    cfg: PlacementConfig,
    workspace: WorkspaceConfig | None,
) -> PlacementSet:
    places = place_actions(skeleton)
    order = torch.argsort(torch.where(ok, score, -torch.inf), descending=True)[
        : min(cfg.num_best, int(ok.sum()))
    ]
    best = params[order].detach()
    acts = [a for _, a in places]
    lift = pile_lift(
        best, _build_batch(problem, skeleton, cfg, workspace), [problem.kind(a.obj).height for a in acts]
    )
    return PlacementSet(
        actions=tuple(acts),
        steps=tuple(i for i, _ in places),
        T_world_obj=object_poses(best, problem, acts, workspace, lift),
        xy_yaw=best,
        score=score[order].detach(),
        num_feasible=int(ok.sum()),
        num_particles=int(ok.numel()),
    )


def joint_placements(
    problem: Problem,
    skeleton: Skeleton,
    config: PlacementConfig | None = None,
    seed: int = 0,
    workspace: WorkspaceConfig | None = None,
) -> PlacementSet:
    """Jointly sampled and refined placements for every place action of `skeleton`."""
    cfg = config or PlacementConfig()
    if not place_actions(skeleton):
        raise InputError("skeleton has no place action")
    b = _build_batch(problem, skeleton, cfg, workspace)
    gen = torch.Generator().manual_seed(seed)
    with torch.enable_grad():
        params, ok = refine(_initial_particles(b, cfg.num_particles, gen), b, cfg, gen)
    with torch.no_grad():
        _, worst = total_violation(params, b, cfg)
        ok &= worst <= cfg.tol
        score = spread_score(params, b, cfg)
    return _result(params, ok, score, problem, skeleton, cfg, workspace)


def greedy_placements(
    problem: Problem,
    skeleton: Skeleton,
    config: PlacementConfig | None = None,
    seed: int = 0,
    workspace: WorkspaceConfig | None = None,
) -> PlacementSet:
    """Baseline: one action at a time, each at the most central feasible spot of its region,
    the earlier ones frozen (the first lands in the middle). Same sampler and constraints as
    `joint_placements`; returns at most one placement (none if some action finds no spot)."""
    cfg = config or PlacementConfig()
    b = _build_batch(problem, skeleton, cfg, workspace)
    A = b.lo.shape[0]
    gen = torch.Generator().manual_seed(seed)
    chosen = torch.zeros((1, A, 3), dtype=_DTYPE)
    for a in range(A):
        active = torch.zeros(A, dtype=torch.bool)
        active[: a + 1] = True
        sub = _sub_batch(b, active)
        parts = _initial_particles(sub, cfg.num_particles, gen)
        parts[0, :, :2] = torch.where(
            sub.has_box[:, None], sub.center_box[:, :2], sub.region_c
        )  # the centre itself
        parts[:, :a] = chosen[:, :a]
        frozen = torch.arange(a + 1) < a
        with torch.enable_grad():
            parts, ok = refine(parts, sub, cfg, gen, frozen)
        center = torch.where(sub.has_box[a], sub.center_box[a, :2], sub.region_c[a])
        dist = torch.linalg.vector_norm(parts[:, a, :2] - center, dim=-1)
        if not bool(ok.any()):
            return _result(
                chosen,
                torch.zeros(1, dtype=torch.bool),
                torch.zeros(1, dtype=_DTYPE),
                problem,
                skeleton,
                cfg,
                workspace,
            )
        chosen[0, a] = parts[int(torch.where(ok, dist, torch.inf).argmin()), a]
    with torch.no_grad():
        score = spread_score(chosen, b, cfg)
    return _result(chosen, torch.ones(1, dtype=torch.bool), score, problem, skeleton, cfg, workspace)


def _sub_batch(b: _Batch, active: Tensor) -> _Batch:
    """The batch restricted to the actions where `active` (A,) is True."""
    idx = torch.nonzero(active)[:, 0]
    fields = {k: getattr(b, k) for k in b.__dataclass_fields__}
    out = {k: v[idx] for k, v in fields.items() if k not in ("pairs", "obs_c", "obs_r")}  # per-action fields
    n = int(idx.numel())
    out["pairs"] = torch.triu_indices(n, n, 1).T.contiguous()  # idx is a prefix 0..n-1
    out["obs_c"], out["obs_r"] = b.obs_c, b.obs_r
    return _Batch(**out)
