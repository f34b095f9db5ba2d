"""Collision spheres of the Panda + Robotiq 2F-85, generated from the model's collision meshes.

Nothing here is hand-typed: every sphere comes from the collision geoms of `mj_model()`
(geoms with `contype` or `conaffinity` set; the visual group-2 meshes are ignored).

How the spheres are made (per body group, deterministic, a few seconds for the whole robot):

1. Geometry. MuJoCo collides a mesh geom through the *convex hull* of its vertices, so each
   collision geom (mesh or box) becomes one convex piece: the hull of its vertices, placed with
   the geom's pos/quat in the frame of its group body. A body belongs to the group of its nearest
   ancestor-or-self in `LINK_BODIES`; the 2F-85 mount therefore joins link7 and every finger body
   joins "base". The fingers move with the gripper opening, so MuJoCo itself drives the gripper
   actuator (it solves the closed-loop linkage) to `gripper_openings` postures from fully open to
   fully closed; with `gripper="any"` each finger geom contributes the hull of its vertices at
   every two consecutive openings, which contains the swept finger, so the spheres are
   conservative for any opening. "open" / "closed" keep only one end.
2. Surface. Every hull is triangulated finely (longest-edge bisection to edges <= 5 mm).
3. Candidates. Grid points inside a piece (radius = inscribed distance in that piece + the
   allowed bulge) and surface points (radius = the bulge). A ball of the inscribed radius lies
   inside the convex piece, so a candidate sticks out of its piece by at most the bulge
   (`max_bulge` = 2 cm for arm links, `gripper_max_bulge` = 1 cm for the gripper).
4. Greedy set cover of surface points (one per 1 cm voxel): repeatedly take the candidate that
   contains most still-open points; a point closes once it lies within reach + `slack` of a chosen
   sphere.
5. Radii. A ball is convex, so it contains a triangle exactly when it contains its three corners:
   every surface triangle is given to the chosen sphere that needs the least growth to hold it,
   and each radius becomes its farthest assigned corner + `extra_margin` (1 mm). The whole hull
   surface is thus inside the spheres, with no sampling gap.

Only surfaces are covered: an obstacle that intersects a piece either crosses the piece's surface
(then a sphere overlaps it) or lies entirely inside the robot link, which cannot happen for
obstacles larger than a link.
"""

from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import mujoco
import numpy as np
import torch
from scipy.spatial import ConvexHull

from datafarm.errors import ConfigError, InputError
from datafarm.robot.kinematics import LINK_BODIES
from datafarm.robot.limits import HOME, LIMITS
from datafarm.robot.model import GRIPPER_ACTUATOR, GRIPPER_BODY, arm_dof_indices, arm_qpos_indices, mj_model

GripperSpan = Literal["any", "open", "closed"]


@dataclass(frozen=True)
class SphereFitConfig:
    """Knobs of the sphere generator, in metres (see the module docstring for the algorithm)."""

    max_bulge: float = 0.02  # how far an arm-link sphere may stick out of its convex piece
    gripper_max_bulge: float = 0.01  # the same for the gripper, which works close to objects
    slack: float = 0.004  # growth allowed to swallow a leftover point instead of adding a sphere
    cover_spacing: float = 0.01  # voxel size of the surface points the set cover must cover
    grid_spacing: float = 0.01  # spacing of the interior candidate centres
    triangle_spacing: float = 0.005  # max edge of the surface triangles the radii must contain
    extra_margin: float = 0.001  # added to every radius (MuJoCo's tolerances, finger sweep bow)
    gripper_openings: int = 5  # finger postures from open to closed

    def __post_init__(self) -> None:
        for name in ("max_bulge", "gripper_max_bulge", "cover_spacing", "grid_spacing", "triangle_spacing"):
            if not 0.0 < getattr(self, name) < 0.1:
                raise ConfigError(f"SphereFitConfig.{name} must be in (0, 0.1) m, got {getattr(self, name)}")
        for name in ("slack", "extra_margin"):
            if not 0.0 <= getattr(self, name) < 0.02:
                raise ConfigError(f"SphereFitConfig.{name} must be in [0, 0.02) m, got {getattr(self, name)}")
        if self.gripper_openings < 2:
            raise ConfigError(f"SphereFitConfig.gripper_openings must be >= 2, got {self.gripper_openings}")


@dataclass(frozen=True, eq=False)
class RobotSpheres:
    """Spheres fixed in the robot's body frames (float64 tensors on the CPU).

    link_index: (S,) int64, index into `link_names` (= the frame index of `fk_links`)
    centers_link: (S, 3) centre of each sphere in its link's frame
    radii: (S,)
    link_names: the body names, `LINK_BODIES`
    """

    link_index: torch.Tensor
    centers_link: torch.Tensor
    radii: torch.Tensor
    link_names: tuple[str, ...]

    def __post_init__(self) -> None:
        S = self.radii.shape[0]
        assert self.link_index.shape == (S,) and self.centers_link.shape == (S, 3)
        assert int(self.link_index.max()) < len(self.link_names)
        assert bool(torch.all(self.link_index[1:] >= self.link_index[:-1])), "spheres must be grouped by link"
        assert bool(torch.all(self.radii > 0))

    @property
    def num_spheres(self) -> int:
        return int(self.radii.shape[0])


# ---------------------------------------------------------------- geometry of the model


@lru_cache(maxsize=1)
def _model() -> mujoco.MjModel:
    """One compiled robot model for this module (compiling takes ~1 s); never mutated."""
    return mj_model()


def _body_group(model: mujoco.MjModel) -> np.ndarray:
    """Group index (into LINK_BODIES) of every body, -1 for bodies outside the robot. (nbody,)"""
    group_of = {model.body(name).id: k for k, name in enumerate(LINK_BODIES)}
    groups = np.full(model.nbody, -1)
    for b in range(model.nbody):
        a = b
        while a != 0 and a not in group_of:
            a = model.body_parentid[a]
        groups[b] = group_of.get(a, -1)
    return groups


def _geom_vertices(model: mujoco.MjModel, g: int) -> np.ndarray:
    """Vertices of a collision geom in the geom's own frame, (n, 3)."""
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        start = model.mesh_vertadr[m]
        return np.asarray(model.mesh_vert[start : start + model.mesh_vertnum[m]], dtype=np.float64)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return signs * model.geom_size[g]
    raise AssertionError(f"robot collision geom {g} has unsupported type {model.geom_type[g]}")


def _collision_geoms(model: mujoco.MjModel, groups: np.ndarray) -> list[int]:
    """Robot geoms that take part in collisions."""
    collide = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    return [g for g in range(model.ngeom) if collide[g] and groups[model.geom_bodyid[g]] >= 0]


def gripper_postures(model: mujoco.MjModel, count: int) -> np.ndarray:
    """qpos of the robot with the gripper at `count` openings, open first, closed last. (count, nq)

    The 2F-85 is a closed-loop linkage held by equality constraints, so we let MuJoCo solve it:
    with gravity and contacts off, the gripper actuator is set to `count` evenly spaced commands
    from 0 (open) to its maximum (closed, the joint limit) and the fingers settle at each.
    """
    sim = copy.copy(model)
    sim.opt.gravity[:] = 0.0
    sim.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(sim)
    act = sim.actuator(GRIPPER_ACTUATOR).id
    arm = arm_qpos_indices(sim)
    fingers = np.setdiff1d(np.arange(sim.nv), arm_dof_indices(sim))
    postures = []
    lo, hi = (float(x) for x in sim.actuator_ctrlrange[act])
    for u in np.linspace(lo, hi, count):
        data.ctrl[act] = u
        for step in range(5000):
            mujoco.mj_step(sim, data)
            if step > 50 and np.abs(data.qvel[fingers]).max() < 1e-3:
                break
        qpos = data.qpos.copy()
        qpos[arm] = HOME  # the arm pose does not matter: only finger poses relative to "base" are used
        postures.append(qpos)
    return np.stack(postures)


def _T_group_geom(model: mujoco.MjModel, data: mujoco.MjData, groups: np.ndarray, g: int) -> np.ndarray:
    """Pose of geom g in its group body's frame (after mj_kinematics), (4, 4)."""
    body = model.body(LINK_BODIES[groups[model.geom_bodyid[g]]]).id
    T_w_b = _pose(data.xpos[body], data.xmat[body])
    T_w_g = _pose(data.geom_xpos[g], data.geom_xmat[g])
    return np.linalg.inv(T_w_b) @ T_w_g


def _pose(p: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(xmat).reshape(3, 3)
    T[:3, 3] = p
    return T


def _geom_vertices_in_groups(model: mujoco.MjModel, qpos: np.ndarray) -> dict[int, np.ndarray]:
    """Vertices of every robot collision geom in its group body's frame at `qpos`: {geom: (n, 3)}."""
    groups = _body_group(model)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    out = {}
    for g in _collision_geoms(model, groups):
        T = _T_group_geom(model, data, groups, g)
        out[g] = _geom_vertices(model, g) @ T[:3, :3].T + T[:3, 3]
    return out


def _convex_pieces(gripper: GripperSpan, openings: int) -> list[tuple[int, np.ndarray]]:
    """Every collision geom as (group index, vertices in the group frame (n, 3)) of a convex piece.

    A finger geom (one that moves relative to "base") yields, for gripper="any", one piece per
    pair of consecutive sampled openings: the hull of its vertices at both. For a motion that is
    nearly a translation this hull contains every posture in between (the finger joints turn by
    < 0.21 rad per step, so rotation bows the path by < 0.3 mm, inside `extra_margin`).
    """
    model = _model()
    groups = _body_group(model)
    postures = gripper_postures(model, openings)
    postures = {"any": postures, "open": postures[:1], "closed": postures[-1:]}[gripper]
    snapshots = [_geom_vertices_in_groups(model, q) for q in postures]
    owners = {model.body(n).id for n in LINK_BODIES}
    pieces: list[tuple[int, np.ndarray]] = []
    for g, verts in snapshots[0].items():
        body = model.geom_bodyid[g]
        moves = LINK_BODIES[groups[body]] == "base" and body not in owners
        if moves and len(snapshots) > 1:
            pieces += [
                (int(groups[body]), np.concatenate([a[g], b[g]])) for a, b in itertools.pairwise(snapshots)
            ]
        else:
            pieces.append((int(groups[body]), verts))
    return pieces


# ---------------------------------------------------------------- covering the surface


def _refine(verts: np.ndarray, tris: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Split triangles at the midpoint of their longest edge until every edge is <= spacing.

    verts: (V, 3), tris: (T, 3) vertex indices. Longest-edge bisection keeps the count of
    triangles near area / spacing^2 even for the long slivers that convex hulls are full of.
    """
    done, active = [], tris
    while len(active):
        corners = verts[active]  # (A, 3, 3)
        edge = np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=-1)  # edge k: corner k -> k+1
        k = np.argmax(edge, axis=1)  # (A,)
        split = edge[np.arange(len(active)), k] > spacing
        done.append(active[~split])
        t, k = active[split], k[split]
        a, b, c = (t[np.arange(len(t)), (k + s) % 3] for s in range(3))
        mid = len(verts) + np.arange(len(t))
        verts = np.concatenate([verts, (verts[a] + verts[b]) / 2])
        active = np.concatenate([np.column_stack([a, mid, c]), np.column_stack([mid, b, c])])
    return verts, np.concatenate(done)


def _hull_surface(hull: ConvexHull, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The hull's surface as small triangles with edges <= spacing: vertices (V, 3), triangles (T, 3)."""
    used = np.unique(hull.simplices)
    remap = np.zeros(len(hull.points), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return _refine(hull.points[used], remap[hull.simplices], spacing)


def _interior_candidates(hulls: list[ConvexHull], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid points inside any piece and their inscribed radius in that piece, (n, 3), (n,)."""
    lo = np.min([h.min_bound for h in hulls], axis=0)
    hi = np.max([h.max_bound for h in hulls], axis=0)
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # (G, 3)
    depth = np.zeros(len(grid))
    for h in hulls:
        # hull.equations hold unit outward normals n and offsets b: n.x + b <= 0 inside.
        inside = -(grid @ h.equations[:, :3].T + h.equations[:, 3]).max(axis=1)  # (G,)
        depth = np.maximum(depth, inside)
    keep = depth > 0
    return grid[keep], depth[keep]


def _voxel_subsample(points: np.ndarray, size: float) -> np.ndarray:
    """One point per occupied voxel of edge `size` (the first in sorted voxel order). (m, 3)"""
    cell = np.floor(points / size).astype(np.int64)
    cell -= cell.min(axis=0)
    key = (cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1]) * (cell[:, 2].max() + 1) + cell[:, 2]
    _, first = np.unique(key, return_index=True)
    return points[np.sort(first)]


def _pairwise_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between rows of a (n, 3) and b (m, 3), (n, m), without an (n, m, 3) temporary."""
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(sq, 0.0, out=sq), out=sq)


def _greedy_cover(dist: np.ndarray, reach: np.ndarray, slack: float) -> list[int]:
    """Greedy set cover of points by candidate spheres; returns the chosen candidates in order.

    dist: (C, M) candidate-to-point distances; reach: (C,) candidate radii. Each step takes the
    candidate that contains the most still-open points; a point closes once it lies within
    reach + slack of a chosen sphere (the final radii grow by at most `slack` to take it in).
    Candidate m of the last M rows sits on point m, so every point can be closed.
    """
    covers = (dist <= reach[:, None]).astype(np.float32)  # (C, M)
    near = dist <= (reach + slack)[:, None]  # (C, M)
    open_ = np.ones(dist.shape[1], dtype=bool)
    chosen: list[int] = []
    while open_.any():
        best = int(np.argmax(covers @ open_.astype(np.float32)))
        chosen.append(best)
        open_ &= ~near[best]
    return chosen


def _exact_radii(centers: np.ndarray, reach: np.ndarray, verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Radii that make the spheres contain every triangle: (k,), 0 for spheres left with none.

    A ball is convex, so a triangle lies inside it exactly when its three corners do. Each
    triangle goes to the sphere that needs the least growth beyond its reach to contain it.
    """
    corner = _pairwise_distance(centers, verts)[:, tris].max(axis=-1)  # (k, T)
    owner = np.argmin(corner - reach[:, None], axis=0)  # (T,)
    radii = np.zeros(len(centers))
    np.maximum.at(radii, owner, corner[owner, np.arange(tris.shape[0])])
    return radii


def _fit_group(
    vertex_sets: list[np.ndarray], bulge: float, slack: float, cfg: SphereFitConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Spheres covering the surfaces of the convex hulls of `vertex_sets`: centres (k, 3), radii (k,)."""
    hulls = [ConvexHull(v) for v in vertex_sets]
    surfaces = [_hull_surface(h, cfg.triangle_spacing) for h in hulls]
    offsets = np.cumsum([0] + [len(v) for v, _ in surfaces])
    verts = np.concatenate([v for v, _ in surfaces])  # (V, 3)
    tris = np.concatenate([t + o for (_, t), o in zip(surfaces, offsets[:-1], strict=True)])  # (T, 3)
    points = _voxel_subsample(verts, cfg.cover_spacing)  # (M, 3)
    inner, depth = _interior_candidates(hulls, cfg.grid_spacing)
    centers = np.concatenate([inner, points])  # (C, 3): inside, and on the surface
    reach = np.concatenate([depth, np.zeros(len(points))]) + bulge  # (C,)
    chosen = _greedy_cover(_pairwise_distance(centers, points), reach, slack)
    radii = _exact_radii(centers[chosen], reach[chosen], verts, tris)
    used = radii > 0
    return centers[chosen][used], radii[used] + cfg.extra_margin


@lru_cache(maxsize=8)
def robot_spheres(gripper: GripperSpan = "any", config: SphereFitConfig | None = None) -> RobotSpheres:
    """The robot's collision spheres, generated from the collision meshes (cached).

    gripper: which finger postures the "base" group covers: "any" (every opening from open to
    closed; conservative whatever the gripper does), "open" or "closed".
    """
    if gripper not in ("any", "open", "closed"):
        raise InputError(f"gripper must be 'any', 'open' or 'closed', got {gripper!r}")
    cfg = config or SphereFitConfig()
    pieces = _convex_pieces(gripper, cfg.gripper_openings)
    index, centers, radii = [], [], []
    for k in range(len(LINK_BODIES)):
        gripper_group = LINK_BODIES[k] == GRIPPER_BODY
        bulge = cfg.gripper_max_bulge if gripper_group else cfg.max_bulge
        c, r = _fit_group([v for group, v in pieces if group == k], bulge, cfg.slack, cfg)
        index.append(np.full(len(r), k))
        centers.append(c)
        radii.append(r)
    return RobotSpheres(
        link_index=torch.from_numpy(np.concatenate(index)).long(),
        centers_link=torch.from_numpy(np.concatenate(centers)),
        radii=torch.from_numpy(np.concatenate(radii)),
        link_names=LINK_BODIES,
    )


def spheres_in_base(T_base_link: torch.Tensor, spheres: RobotSpheres) -> torch.Tensor:
    """Sphere centres in the base frame.

    T_base_link: (..., 9, 4, 4) link frames in `LINK_BODIES` order (from `fk_links`).
    Returns (..., S, 3) in T_base_link's dtype and device.
    """
    n_links = len(spheres.link_names)
    if T_base_link.shape[-3:] != (n_links, 4, 4):
        raise InputError(
            f"T_base_link must have shape (..., {n_links}, 4, 4), got {tuple(T_base_link.shape)}"
        )
    c = spheres.centers_link.to(T_base_link)  # (S, 3), sorted by link
    counts = torch.bincount(spheres.link_index, minlength=n_links).tolist()
    # One small matmul per link (spheres are stored grouped by link): far faster on a CPU than
    # gathering a 4x4 frame per sphere.
    parts = [
        c_l @ T_base_link[..., k, :3, :3].transpose(-1, -2) + T_base_link[..., k, None, :3, 3]
        for k, c_l in enumerate(torch.split(c, counts))
        if len(c_l)
    ]
    return torch.cat(parts, dim=-2)  # (..., S, 3)


# ---------------------------------------------------------------- self-collision pairs

# Link pairs whose spheres stay this far apart over every sampled configuration are treated
# as unable to touch (a sampled estimate, as in MoveIt's "never in collision" matrix).
NEVER_CLEARANCE = 0.05
# Link pairs closer than this at HOME are skipped, so that HOME is collision-free for any
# planner margin below it (the planner's default margin is 0.01 m).
HOME_CLEARANCE = 0.02
NUM_PAIR_SAMPLES = 4096


def _link_pair_clearance(spheres: RobotSpheres, q: torch.Tensor) -> torch.Tensor:
    """Smallest sphere-surface distance between every two links over configurations q (N, 7).

    Returns (L, L), symmetric, +inf on the diagonal.
    """
    from datafarm.robot.kinematics import fk_links  # kinematics imports nothing from here

    centers = spheres_in_base(fk_links(q), spheres)  # (N, S, 3)
    gap = torch.cdist(centers, centers) - spheres.radii[:, None] - spheres.radii[None, :]  # (N, S, S)
    gap = gap.amin(dim=0)  # (S, S)
    L = len(spheres.link_names)
    onehot = torch.nn.functional.one_hot(spheres.link_index, L).bool()  # (S, L)
    # min over the spheres of link a and of link b, as two masked reductions: (S, S) -> (L, L)
    per_a = torch.where(onehot.T[:, :, None], gap[None], torch.inf).amin(dim=1)  # (L, S)
    out = torch.where(onehot.T[None, :, :], per_a[:, None, :], torch.inf).amin(dim=2)  # (L, L)
    return out.fill_diagonal_(torch.inf)


@lru_cache(maxsize=8)
def self_collision_pairs(spheres: RobotSpheres) -> torch.Tensor:
    """Sphere index pairs (i, j), i < j, to check for self-collision: (P, 2) int64.

    The rule, per pair of links (a, b) in `LINK_BODIES` order:
    - skip adjacent links (|a - b| == 1; "base" follows link7): they share a joint and their
      spheres overlap around it by construction;
    - skip pairs whose spheres overlap, or come within HOME_CLEARANCE (2 cm), at the DROID reset
      posture `HOME`: that is an artefact of the approximation, not a collision (this drops
      link5-link7, which sit 8 mm apart at HOME);
    - skip pairs whose spheres stay more than NEVER_CLEARANCE (5 cm) apart over NUM_PAIR_SAMPLES
      (4,096) configurations drawn uniformly within the joint limits (fixed seed): they cannot
      come close (e.g. link0-link2, which only turn about axes through the shoulder).
    Every sphere pair of the remaining link pairs is returned.
    """
    gen = torch.Generator().manual_seed(0)
    lo, hi = (torch.tensor(np.array(x)) for x in (LIMITS.q_min, LIMITS.q_max))
    q = lo + (hi - lo) * torch.rand(NUM_PAIR_SAMPLES, 7, generator=gen, dtype=torch.float64)
    at_home = _link_pair_clearance(spheres, torch.tensor(np.array(HOME))[None])
    anywhere = _link_pair_clearance(spheres, q)
    L = len(spheres.link_names)
    a, b = torch.triu_indices(L, L, offset=2)
    keep = (at_home[a, b] >= HOME_CLEARANCE) & (anywhere[a, b] <= NEVER_CLEARANCE)
    pair_ok = torch.zeros(L, L, dtype=torch.bool)
    pair_ok[a[keep], b[keep]] = True
    i, j = torch.triu_indices(spheres.num_spheres, spheres.num_spheres, offset=1)
    li, lj = spheres.link_index[i], spheres.link_index[j]
    ok = pair_ok[torch.minimum(li, lj), torch.maximum(li, lj)]
    return torch.stack([i[ok], j[ok]], dim=1)
