"""Collision spheres of the Panda + Robotiq 2F-85, generated from the model's collision meshes.

Nothing here is hand-typed: every sphere comes from the collision geoms of `mj_model()`
(geoms with `contype` or `conaffinity` set; the visual group-2 meshes are ignored).

Which set to use (`robot_spheres(gripper=...)`): the fingers move, so the spheres of the
gripper depend on its opening. The planner knows the gripper state of every segment:
- "open": the fingers fully open (approach, retreat, transit with an empty hand). The tightest
  set near the fingertips: the open pads end 2.0 cm below the TCP.
- "closed": the fingers fully closed on nothing (the pads then reach 3.3 cm below the TCP).
- "any": swept over every opening from open to closed, so it is conservative whatever the
  gripper does: use it while holding an object (the fingers sit at the object's width), while
  the gripper opens or closes, and whenever the state is unknown. This is the default.

How the spheres are made (per body group and part, deterministic):

1. Geometry. MuJoCo collides a mesh geom through the *convex hull* of its vertices, so each
   collision geom (mesh or box) becomes one convex piece: the hull of its vertices, placed with
   the geom's pos/quat in the frame of its group body. A body belongs to the group of its nearest
   ancestor-or-self in `LINK_BODIES`; the 2F-85 mount therefore joins link7 and every finger body
   joins "base". The fingers move with the gripper opening, so MuJoCo itself drives the gripper
   actuator (it solves the closed-loop linkage) to `gripper_openings` postures from fully open to
   fully closed; with `gripper="any"` each finger geom contributes the hull of its vertices at
   every two consecutive openings, which contains the swept finger.
2. Parts. Each piece is an arm piece (links and the mount), the palm (the 2F-85 housing), a
   fingertip piece (followers and pads, the only parts below the TCP), a linkage piece (drivers,
   couplers, spring links) or, for "any", a swept finger piece. Each part has its own `PartFit`:
   the fingertips work next to objects and the table, so they get small spheres that stick out
   of the geometry by at most 4 + 1 + 1 = 6 mm; the arm links get fewer, coarser ones.
3. Surface. Every hull is triangulated finely (longest-edge bisection to edges <= the part's
   `triangle_spacing`).
4. Candidates. Grid points inside a piece (reach = inscribed distance in that piece + `max_bulge`)
   and the centroid of every surface triangle (reach = `max_bulge`). A ball of the inscribed
   radius lies inside the convex piece, so a candidate's ball sticks out by at most `max_bulge`.
5. Greedy set cover of the surface triangles (by area): repeatedly take the candidate whose ball
   holds the most still-open triangle area; a triangle closes once a chosen ball grown by `slack`
   holds it. A ball is convex, so it holds a triangle exactly when it holds its three corners:
   the test is exact, with no sampling gap.
6. Radii. Every triangle goes to the chosen sphere that needs the least growth to hold it, and
   each radius becomes its farthest assigned corner + `extra_margin`. So the whole hull surface
   lies inside the spheres, and no sphere sticks out of its part's geometry by more than
   `max_bulge + slack + extra_margin`.

Only surfaces are covered: an obstacle that intersects a piece either crosses the piece's surface
(then a sphere overlaps it) or lies entirely inside the robot link, which cannot happen for
obstacles larger than a link.

Fitting takes a few seconds, so the fitted arrays are cached in a small .npz under the user's
cache folder (`$DATAFARM_CACHE_DIR`, else `$XDG_CACHE_HOME/datafarm`, else `~/.cache/datafarm`),
keyed by a hash of the convex pieces (the model's collision geometry at the sampled openings),
the configuration and the algorithm's version; `fit_spheres` always fits afresh.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np
import torch
from scipy import sparse
from scipy.spatial import ConvexHull, cKDTree

from datafarm.errors import ConfigError, InputError
from datafarm.robot.kinematics import LINK_BODIES
from datafarm.robot.limits import HOME, LIMITS
from datafarm.robot.model import GRIPPER_ACTUATOR, GRIPPER_BODY, arm_dof_indices, arm_qpos_indices, mj_model

GripperSpan = Literal["any", "open", "closed"]
Part = Literal["arm", "palm", "linkage", "fingertip", "swept"]
PARTS: tuple[Part, ...] = ("arm", "palm", "linkage", "fingertip", "swept")
# Finger bodies that reach below the TCP (the 2F-85's followers and pads): fitted tightest.
FINGERTIP_SUFFIXES = ("_follower", "_pad")
# Bumped whenever the fitting algorithm changes, so stale cache files are never read.
FIT_VERSION = 2


@dataclass(frozen=True)
class PartFit:
    """How tightly one part of the robot is fitted, in metres (see the module docstring).

    max_bulge: how far a candidate sphere may stick out of its convex piece
    slack: growth a chosen sphere may take to swallow a nearby triangle instead of adding a sphere
    grid_spacing: spacing of the interior candidate centres
    triangle_spacing: longest edge of the surface triangles the spheres must hold
    """

    max_bulge: float
    slack: float
    grid_spacing: float
    triangle_spacing: float

    def __post_init__(self) -> None:
        for name in ("max_bulge", "grid_spacing", "triangle_spacing"):
            if not 0.0 < getattr(self, name) < 0.1:
                raise ConfigError(f"PartFit.{name} must be in (0, 0.1) m, got {getattr(self, name)}")
        if not 0.0 <= self.slack < 0.02:
            raise ConfigError(f"PartFit.slack must be in [0, 0.02) m, got {self.slack}")
        # A centroid is within 2/3 of the longest edge of every corner: a sphere of reach
        # max_bulge on the centroid then always holds its own triangle, so the cover completes.
        if 2.0 * self.triangle_spacing / 3.0 >= self.max_bulge:
            raise ConfigError(
                f"PartFit.triangle_spacing ({self.triangle_spacing}) must be < 1.5 * max_bulge"
                f" ({self.max_bulge})"
            )


@dataclass(frozen=True)
class SphereFitConfig:
    """Knobs of the sphere generator: one `PartFit` per part, and the shared ones (metres)."""

    arm: PartFit = field(default_factory=lambda: PartFit(0.02, 0.004, 0.01, 0.012))
    palm: PartFit = field(default_factory=lambda: PartFit(0.008, 0.002, 0.005, 0.008))  # 2F-85 housing
    linkage: PartFit = field(default_factory=lambda: PartFit(0.01, 0.003, 0.005, 0.012))  # above the TCP
    fingertip: PartFit = field(default_factory=lambda: PartFit(0.004, 0.001, 0.003, 0.005))  # pads, followers
    swept: PartFit = field(default_factory=lambda: PartFit(0.01, 0.003, 0.006, 0.012))  # fingers in "any"
    extra_margin: float = 0.001  # added to every radius (MuJoCo's tolerances, finger sweep bow)
    gripper_openings: int = 5  # finger postures from open to closed ("any" sweeps between them)

    def __post_init__(self) -> None:
        for name in PARTS:
            if not isinstance(getattr(self, name), PartFit):
                raise ConfigError(
                    f"SphereFitConfig.{name} must be a PartFit, got {type(getattr(self, name))}"
                )
        if not 0.0 <= self.extra_margin < 0.02:
            raise ConfigError(f"SphereFitConfig.extra_margin must be in [0, 0.02) m, got {self.extra_margin}")
        if self.gripper_openings < 2:
            raise ConfigError(f"SphereFitConfig.gripper_openings must be >= 2, got {self.gripper_openings}")

    def part(self, name: Part) -> PartFit:
        fit: PartFit = getattr(self, name)
        return fit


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


@dataclass(frozen=True, eq=False)
class Piece:
    """One convex piece: its group (index into LINK_BODIES), part and vertices in the group frame (n, 3)."""

    group: int
    part: Part
    vertices: np.ndarray


def _part_of(model: mujoco.MjModel, groups: np.ndarray, body: int) -> Part:
    """The part of a body: "palm" for the gripper body itself, "fingertip" for the followers and
    pads, "linkage" for the other finger bodies (they move with the opening), else "arm"."""
    if LINK_BODIES[groups[body]] != GRIPPER_BODY:
        return "arm"
    if body == model.body(GRIPPER_BODY).id:
        return "palm"
    return "fingertip" if model.body(body).name.endswith(FINGERTIP_SUFFIXES) else "linkage"


def _convex_pieces(gripper: GripperSpan, openings: int) -> list[Piece]:
    """Every collision geom as convex pieces (vertices in its group frame).

    A finger geom yields, for gripper="any", one piece per pair of consecutive sampled openings:
    the hull of its vertices at both. For a motion that is nearly a translation this hull holds
    every posture in between (the finger joints turn by < 0.21 rad per step, so rotation bows the
    path by < 0.3 mm, inside `extra_margin`).
    """
    model = _model()
    groups = _body_group(model)
    postures = gripper_postures(model, openings)
    postures = {"any": postures, "open": postures[:1], "closed": postures[-1:]}[gripper]
    snapshots = [_geom_vertices_in_groups(model, q) for q in postures]
    pieces: list[Piece] = []
    for g, verts in snapshots[0].items():
        body = int(model.geom_bodyid[g])
        part = _part_of(model, groups, body)
        if part in ("linkage", "fingertip") and len(snapshots) > 1:
            pieces += [
                Piece(int(groups[body]), "swept", np.concatenate([a[g], b[g]]))
                for a, b in itertools.pairwise(snapshots)
            ]
        else:
            pieces.append(Piece(int(groups[body]), part, verts))
    return pieces


# ---------------------------------------------------------------- the fingers as they close

PAD_GEOMS = ("left_pad1", "right_pad1")  # the pads' contact boxes: their inner faces bound the opening


@dataclass(frozen=True, eq=False)
class FingerSweep:
    """The 2F-85's moving fingers at P postures from fully open to fully closed (float64, read-only).

    opening: (P,) gap between the pad faces (m), open first; vertices: (P, V, 3) the convex-hull
    vertices of every finger collision geom (pads, followers, the linkage) in the gripper body's
    frame, the same V points in every posture (each geom is rigid: only its pose changes).
    """

    opening: np.ndarray
    vertices: np.ndarray

    def tip_depth(self, T_gripper_tcp: np.ndarray) -> np.ndarray:
        """How far (m) the fingers reach past the TCP along its approach axis (z) at each posture,
        (P,), for the TCP at `T_gripper_tcp` (4, 4) in the gripper frame: the pad tips."""
        z_tcp = T_gripper_tcp[:3, 2]  # the approach axis in the gripper frame
        return (self.vertices @ z_tcp).max(-1) - T_gripper_tcp[:3, 3] @ z_tcp


@lru_cache(maxsize=2)
def finger_sweep(postures: int = 11) -> FingerSweep:
    """The finger geometry at `postures` evenly spaced gripper commands (MuJoCo solves the
    linkage, `gripper_postures`); ~1 s, computed once per process. A convex geom's lowest point
    over a plane is one of its hull vertices, so the vertices are all a support check needs."""
    model = _model()
    groups = _body_group(model)
    snapshots = [_geom_vertices_in_groups(model, q) for q in gripper_postures(model, postures)]
    moving = ("linkage", "fingertip")
    fingers = [g for g in snapshots[0] if _part_of(model, groups, int(model.geom_bodyid[g])) in moving]
    hull = {g: ConvexHull(snapshots[0][g]).vertices for g in fingers}
    vertices = np.stack([np.concatenate([snap[g][hull[g]] for g in fingers]) for snap in snapshots])
    pads = [model.geom(name).id for name in PAD_GEOMS]
    opening = np.array([sum(float(np.abs(snap[g][:, 1]).min()) for g in pads) for snap in snapshots])
    for a in (opening, vertices):
        a.setflags(write=False)
    return FingerSweep(opening, vertices)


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


def _hull_triangles(hull: ConvexHull, spacing: float) -> np.ndarray:
    """The hull's surface as triangles with edges <= spacing: corners (T, 3, 3)."""
    used = np.unique(hull.simplices)
    remap = np.zeros(len(hull.points), dtype=np.int64)
    remap[used] = np.arange(len(used))
    verts, tris = _refine(hull.points[used], remap[hull.simplices], spacing)
    return verts[tris]


def _interior_candidates(hull: ConvexHull, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid points inside the hull and their inscribed radius there, (n, 3), (n,).

    The grid is offset by half a spacing from the hull's bounding box, so thin pieces (a 4 mm
    pad wall) still get points near their middle plane.
    """
    lo, hi = hull.min_bound, hull.max_bound
    axes = [np.arange(a, b, spacing) + ((b - a) % spacing) / 2 for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # (G, 3)
    # hull.equations hold unit outward normals n and offsets b: n.x + b <= 0 inside.
    depth = -(grid @ hull.equations[:, :3].T + hull.equations[:, 3]).max(axis=1)  # (G,)
    keep = depth > 0
    return grid[keep], depth[keep]


def _triangle_area(corners: np.ndarray) -> np.ndarray:
    """Areas of triangles (T, 3, 3) -> (T,)."""
    return 0.5 * np.linalg.norm(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=-1
    )


def _holding_pairs(
    centers: np.ndarray, reach: np.ndarray, corners: np.ndarray, chunk: int = 256
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse (candidate, triangle) pairs where the triangle's farthest corner is within `reach`.

    centers: (C, 3), reach: (C,), corners: (T, 3, 3). Returns rows, cols, farthest-corner distance
    (nnz,). KD-trees over the centroids, and chunks of candidates of similar reach, keep time and
    memory near the number of kept pairs instead of C x T.
    """
    centroid = corners.mean(axis=1)  # (T, 3)
    spread = float(np.linalg.norm(corners - centroid[:, None], axis=-1).max())
    tree = cKDTree(centroid)
    by_reach = np.argsort(reach, kind="stable")
    out = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))]
    for start in range(0, len(centers), chunk):
        idx = by_reach[start : start + chunk]
        pairs = cKDTree(centers[idx]).sparse_distance_matrix(
            tree, float(reach[idx].max()) + spread, output_type="ndarray"
        )
        rows, cols = idx[pairs["i"]], pairs["j"].astype(np.int64)
        far = np.linalg.norm(corners[cols] - centers[rows][:, None], axis=-1).max(axis=1)  # (n,)
        keep = far <= reach[rows]
        out.append((rows[keep], cols[keep], far[keep]))
    rows, cols, far = (np.concatenate(x) for x in zip(*out, strict=True))
    return rows, cols, far


def _outer_triangles(corners: np.ndarray, piece: np.ndarray, hulls: list[ConvexHull]) -> np.ndarray:
    """Mask (T,) of the triangles not strictly inside another piece of the same rigid part.

    A triangle inside another convex piece (all three corners inside it) is not on the boundary
    of the union of the pieces, and only that boundary needs covering (module docstring).
    Overlapping finger links and the swept finger pieces make this much of their surface.
    """
    keep = np.ones(len(corners), dtype=bool)
    for k, h in enumerate(hulls):
        lo, hi = h.min_bound, h.max_bound
        in_box = ((corners >= lo) & (corners <= hi)).all(axis=(1, 2))  # (T,) cheap prefilter
        idx = np.flatnonzero(keep & in_box & (piece != k))
        if len(idx) == 0:
            continue
        pts = corners[idx].reshape(-1, 3)  # (3 n, 3)
        depth = -(pts @ h.equations[:, :3].T + h.equations[:, 3]).max(axis=-1)  # (3 n,)
        keep[idx[(depth.reshape(-1, 3) > 1e-6).all(axis=1)]] = False
    return keep


def _greedy_cover(
    rows: np.ndarray, cols: np.ndarray, excess: np.ndarray, area: np.ndarray, n_cand: int
) -> np.ndarray:
    """Greedy weighted set cover of triangles; returns the chosen candidates in order.

    rows, cols, excess: sparse (candidate, triangle) pairs and how far the farthest corner lies
    beyond the candidate's reach (<= slack). Each step takes the candidate that fully holds the
    most still-open area (excess <= 0); it closes every triangle it holds within reach + slack.
    """
    T = len(area)
    holds = sparse.csr_matrix(((excess <= 0).astype(np.float64), (rows, cols)), shape=(n_cand, T))
    closes = sparse.csr_matrix((np.ones(len(rows), dtype=bool), (rows, cols)), shape=(n_cand, T))
    open_area = area.astype(np.float64).copy()
    chosen: list[int] = []
    while open_area.any():
        gain = holds @ open_area  # (C,)
        best = int(np.argmax(gain))
        assert gain[best] > 0, "a triangle no candidate holds"
        chosen.append(best)
        open_area[closes.indices[closes.indptr[best] : closes.indptr[best + 1]]] = 0.0
    return np.array(chosen, dtype=np.int64)


def _assigned_radii(
    chosen: np.ndarray, rows: np.ndarray, cols: np.ndarray, far: np.ndarray, excess: np.ndarray, T: int
) -> np.ndarray:
    """Radii (k,) making the chosen spheres hold every triangle; 0 for spheres given none.

    Each triangle goes to the chosen sphere whose reach it exceeds least (every triangle has one
    within slack, by the cover), and a radius is its farthest assigned corner.
    """
    slot = np.full(rows.max() + 1, -1)
    slot[chosen] = np.arange(len(chosen))
    mine = slot[rows] >= 0
    r, c, f, e = slot[rows[mine]], cols[mine], far[mine], excess[mine]
    order = np.lexsort((e, c))  # by triangle, then by excess
    first = order[np.r_[True, c[order][1:] != c[order][:-1]]]
    assert len(first) == T, "a triangle left uncovered"
    radii = np.zeros(len(chosen))
    np.maximum.at(radii, r[first], f[first])
    return radii


def _fit_part(
    vertex_sets: list[np.ndarray], fit: PartFit, extra_margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Spheres holding the outer surface of the convex hulls of `vertex_sets`: centres (k, 3), radii (k,)."""
    hulls = [ConvexHull(v) for v in vertex_sets]
    surfaces = [_hull_triangles(h, fit.triangle_spacing) for h in hulls]
    piece = np.concatenate([np.full(len(t), k) for k, t in enumerate(surfaces)])
    corners = np.concatenate(surfaces)  # (T, 3, 3)
    corners = corners[_outer_triangles(corners, piece, hulls)]
    inner = [_interior_candidates(h, fit.grid_spacing) for h in hulls]
    centers = np.concatenate([c for c, _ in inner])  # (C, 3)
    reach = np.concatenate([d for _, d in inner]) + fit.max_bulge  # (C,)
    rows, cols, far = _holding_pairs(centers, reach + fit.slack, corners)
    # Triangles no interior candidate holds get a candidate on their centroid (which holds them).
    orphan = np.setdiff1d(np.arange(len(corners)), cols[far <= reach[rows]])
    extra = corners[orphan].mean(axis=1)  # (n, 3)
    r2, c2, f2 = _holding_pairs(extra, np.full(len(extra), fit.max_bulge + fit.slack), corners)
    rows, cols, far = np.r_[rows, r2 + len(centers)], np.r_[cols, c2], np.r_[far, f2]
    centers, reach = np.r_[centers, extra], np.r_[reach, np.full(len(extra), fit.max_bulge)]
    excess = far - reach[rows]  # (nnz,) <= slack
    chosen = _greedy_cover(rows, cols, excess, _triangle_area(corners), len(centers))
    radii = _assigned_radii(chosen, rows, cols, far, excess, len(corners))
    used = radii > 0
    return centers[chosen][used], radii[used] + extra_margin


def fit_spheres(gripper: GripperSpan = "any", config: SphereFitConfig | None = None) -> RobotSpheres:
    """Fit the robot's spheres afresh (no cache); `robot_spheres` is the cached entry point."""
    _check_span(gripper)
    cfg = config or SphereFitConfig()
    return _fit_pieces(_convex_pieces(gripper, cfg.gripper_openings), cfg)


def _fit_pieces(pieces: list[Piece], cfg: SphereFitConfig) -> RobotSpheres:
    index, centers, radii = [], [], []
    for k in range(len(LINK_BODIES)):
        for part in PARTS:
            sets = [p.vertices for p in pieces if p.group == k and p.part == part]
            if sets:
                c, r = _fit_part(sets, cfg.part(part), cfg.extra_margin)
                index.append(np.full(len(r), k))
                centers.append(c)
                radii.append(r)
    return _as_spheres(np.concatenate(index), np.concatenate(centers), np.concatenate(radii))


def _as_spheres(index: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> RobotSpheres:
    return RobotSpheres(
        link_index=torch.from_numpy(np.asarray(index, dtype=np.int64)),
        centers_link=torch.from_numpy(np.asarray(centers, dtype=np.float64)),
        radii=torch.from_numpy(np.asarray(radii, dtype=np.float64)),
        link_names=LINK_BODIES,
    )


def _check_span(gripper: str) -> None:
    if gripper not in ("any", "open", "closed"):
        raise InputError(f"gripper must be 'any', 'open' or 'closed', got {gripper!r}")


# ---------------------------------------------------------------- the cache


def cache_dir() -> Path:
    """Where fitted spheres are cached: $DATAFARM_CACHE_DIR, $XDG_CACHE_HOME/datafarm or ~/.cache/datafarm."""
    if os.environ.get("DATAFARM_CACHE_DIR"):
        return Path(os.environ["DATAFARM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "datafarm"


def _cache_key(gripper: GripperSpan, cfg: SphereFitConfig, pieces: list[Piece]) -> str:
    """Hash of everything the fit depends on: the pieces' geometry, the config and FIT_VERSION."""
    h = hashlib.sha256(f"{FIT_VERSION}|{gripper}|{cfg!r}".encode())
    for p in pieces:
        h.update(f"{p.group}{p.part}".encode())
        h.update(np.ascontiguousarray(p.vertices, dtype=np.float64).tobytes())
    return h.hexdigest()[:24]


def _load_cached(path: Path) -> RobotSpheres | None:
    try:
        with np.load(path) as f:
            return _as_spheres(f["link_index"], f["centers_link"], f["radii"])
    except (OSError, KeyError, ValueError, AssertionError):
        return None  # missing, unreadable or corrupt: fit again


def _save_cached(path: Path, spheres: RobotSpheres) -> None:
    """Write atomically (temp file + rename); a read-only cache folder only costs the next fit."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(
            tmp,
            link_index=spheres.link_index.numpy(),
            centers_link=spheres.centers_link.numpy(),
            radii=spheres.radii.numpy(),
        )
        os.replace(tmp, path)
    except OSError:
        pass


@lru_cache(maxsize=8)
def robot_spheres(gripper: GripperSpan = "any", config: SphereFitConfig | None = None) -> RobotSpheres:
    """The robot's collision spheres for a gripper state (cached in memory and on disk).

    gripper: "open", "closed" or "any" (every opening; the default): see the module docstring
    for which one a planner segment needs.
    """
    _check_span(gripper)
    cfg = config or SphereFitConfig()
    pieces = _convex_pieces(gripper, cfg.gripper_openings)
    path = cache_dir() / f"spheres-{_cache_key(gripper, cfg, pieces)}.npz"
    cached = _load_cached(path)
    if cached is not None:
        return cached
    spheres = _fit_pieces(pieces, cfg)
    _save_cached(path, spheres)
    return spheres


@lru_cache(maxsize=16)
def _link_transform_matrix(spheres: RobotSpheres, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(L * 4, S) matrix A with A[4 l + i, s] = (centre_s, 1)[i] where sphere s is on link l, else 0.

    With X[..., j, 4 l + i] = T_base_link[..., l, j, i], every sphere centre in the base frame is
    (X @ A)[..., j, s]: one matrix product for all links, instead of a gather of a 4x4 frame per
    sphere (slow and memory-hungry on a CPU) or a Python loop of small products per link.
    """
    L, S = len(spheres.link_names), spheres.num_spheres
    homogeneous = torch.cat([spheres.centers_link, torch.ones(S, 1, dtype=torch.float64)], dim=1)  # (S, 4)
    A = torch.zeros(L, 4, S, dtype=torch.float64)
    A[spheres.link_index, :, torch.arange(S)] = homogeneous
    return A.reshape(L * 4, S).to(dtype=dtype, device=device)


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
    A = _link_transform_matrix(spheres, T_base_link.dtype, T_base_link.device)  # (L * 4, S)
    X = T_base_link[..., :3, :].transpose(-3, -2).reshape(*T_base_link.shape[:-3], 3, n_links * 4)
    return (X @ A).transpose(-1, -2)  # (..., S, 3)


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
    Every sphere pair of the remaining link pairs is returned. The result is cached on disk next
    to the fitted spheres (the sampling takes seconds and every planning process needs it).
    """
    h = hashlib.sha256()
    for x in (spheres.link_index, spheres.centers_link, spheres.radii):
        h.update(x.numpy().tobytes())
    h.update(repr((NEVER_CLEARANCE, HOME_CLEARANCE, NUM_PAIR_SAMPLES, tuple(HOME))).encode())
    path = cache_dir() / f"selfpairs-{h.hexdigest()[:24]}.npy"
    try:
        return torch.from_numpy(np.load(path))
    except (OSError, ValueError):
        pass
    pairs = _self_collision_pairs(spheres)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
        np.save(tmp, pairs.numpy())
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache only costs the next process the sampling
    return pairs


def _self_collision_pairs(spheres: RobotSpheres) -> torch.Tensor:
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
