"""Antipodal grasps of the movable objects for the Robotiq 2F-85, from the objects' geometry.

TiPToP gets its grasps from M2T2; here the simulator's object geometry gives them directly.
Every movable object (plush toys, the banana) is a horizontal body of round cross-section, so
a parallel-jaw grasp is antipodal when the closing axis crosses the body at right angles to its
local axis (object y for a toy; the normal of the banana's arc at the grasp point). For each
object we enumerate:

- grasp sites along the body axis (`GraspConfig.offsets`, clipped to the straight part);
- TCP heights above the body axis (`height_offsets`), so that a flat object (the banana) can
  be held without the finger tips scraping the support;
- the approach axis (TCP z) pointing straight down (tilt 0) or tilted about the closing axis
  (TCP y) by +-20..40 degrees (`tilts_deg`), which keeps both pads on the body;
- both representatives of the parallel-jaw symmetry: the grasp and its twin rotated by pi
  about the approach axis (the paper's x and x R_pi). They sit next to each other (indices
  2k, 2k + 1) and `GraspSet.twin_index` links them, because endpoint selection chooses between
  them (paper, appendix "IK candidate generation and grasp symmetry").

TCP frame (`datafarm.robot`): z = approach axis (out of the gripper), y = closing axis, origin
midway along the pads. A top-down grasp with closing axis along object y therefore has
R_obj_tcp = [x, y, z] = [(-1, 0, 0), (0, 1, 0), (0, 0, -1)].

`gripper_clearance` checks each grasp against the object itself and its support plane with the
robot's collision spheres (2F-85 open, plus link7); `filter_grasps` drops the grasps that
collide and unlinks a twin whose partner was dropped (that grasp then has no admitted twin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import ConfigError, InputError
from datafarm.planning.geometry import Primitives, make_primitives, point_distances
from datafarm.robot.kinematics import chain_arrays
from datafarm.robot.model import GRIPPER_BODY
from datafarm.robot.spheres import FingerSweep, RobotSpheres, finger_sweep
from datafarm.tasks.objects import Banana, ObjectKind, PlushToy, Primitive

GRIPPER_MAX_WIDTH = 0.085  # Robotiq 2F-85 stroke, m

# Top-down grasp with the closing axis along object y: columns are the TCP's x, y, z axes.
_R_TOP_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class GraspConfig:
    """How grasps are enumerated and what goes with them (metres, degrees).

    offsets: grasp sites along the body axis from its middle (clipped to the straight part);
    height_offsets: TCP heights above the body axis; tilts_deg: rotation of the approach axis
    about the closing axis (0 = top-down); open_margin: jaw opening beyond the object's width
    before closing; pregrasp_offset: retreat along -z_tcp for the pre-grasp pose; lift_height:
    straight up after closing; clearance_margin: smallest allowed gripper-object distance.
    """

    offsets: tuple[float, ...] = (-0.02, -0.01, 0.0, 0.01)
    height_offsets: tuple[float, ...] = (0.0, 0.008, 0.015)
    tilts_deg: tuple[float, ...] = (0.0, -20.0, 20.0, -30.0, 30.0, -40.0, 40.0)
    open_margin: float = 0.02
    pregrasp_offset: float = 0.10
    lift_height: float = 0.10
    clearance_margin: float = 0.0

    def __post_init__(self) -> None:
        if not self.offsets or not self.height_offsets or not self.tilts_deg:
            raise ConfigError("GraspConfig: offsets, height_offsets and tilts_deg must be non-empty")
        if any(abs(t) > 60.0 for t in self.tilts_deg):
            raise ConfigError(f"GraspConfig.tilts_deg must lie in [-60, 60], got {self.tilts_deg}")
        if any(h < 0.0 for h in self.height_offsets):
            raise ConfigError(f"GraspConfig.height_offsets must be >= 0, got {self.height_offsets}")
        for name in ("open_margin", "pregrasp_offset", "lift_height"):
            if not 0.0 <= getattr(self, name) <= 0.5:
                raise ConfigError(f"GraspConfig.{name} must be in [0, 0.5] m, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class GraspSet:
    """G grasps of one object kind, float64 tensors.

    T_obj_tcp: (G, 4, 4) TCP pose in the object frame at grasp time; width: (G,) jaw width at
    contact; open_width: (G,) opening before closing; tilt: (G,) approach tilt (rad, 0 =
    top-down); twin_index: (G,) int64 index of the pi-twin about the approach axis, -1 if the
    twin is not admitted (twin_index[twin_index[i]] == i otherwise).
    """

    kind: str
    T_obj_tcp: Tensor
    width: Tensor
    open_width: Tensor
    tilt: Tensor
    twin_index: Tensor

    def __post_init__(self) -> None:
        G = self.T_obj_tcp.shape[0]
        assert self.T_obj_tcp.shape == (G, 4, 4)
        assert all(t.shape == (G,) for t in (self.width, self.open_width, self.tilt, self.twin_index))
        linked = self.twin_index >= 0
        assert bool((self.twin_index[self.twin_index[linked]] == torch.nonzero(linked)[:, 0]).all())

    def __len__(self) -> int:
        return int(self.T_obj_tcp.shape[0])

    def twin(self, i: int) -> int | None:
        """Index of grasp i's pi-twin, or None when the twin is not admitted."""
        if not 0 <= i < len(self):
            raise InputError(f"grasp index {i} out of range for {len(self)} grasps of {self.kind!r}")
        j = int(self.twin_index[i])
        return None if j < 0 else j

    def subset(self, keep: Tensor) -> GraspSet:
        """The grasps where `keep` (G,) bool is True; twins whose partner is dropped get -1."""
        keep = keep.to(torch.bool)
        new_index = torch.cumsum(keep.long(), 0) - 1  # old index -> new index
        twin = self.twin_index.clone()
        partner_kept = (twin >= 0) & keep[twin.clamp(min=0)]
        twin = torch.where(partner_kept, new_index[twin.clamp(min=0)], torch.full_like(twin, -1))
        return GraspSet(
            self.kind,
            self.T_obj_tcp[keep],
            self.width[keep],
            self.open_width[keep],
            self.tilt[keep],
            twin[keep],
        )


# --- enumeration ------------------------------------------------------------------------


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grasp_sites(kind: ObjectKind, offsets: tuple[float, ...]) -> list[tuple[np.ndarray, float]]:
    """Grasp points on the body axis (object frame, (3,)) and the yaw of the closing axis there.

    Plush toy: along the straight part of the body capsule (x in [-h, h]), closing along y.
    Banana: along the arc y = bend (2x / L)^2 near its middle, closing along the arc's normal.
    """
    if isinstance(kind, PlushToy):
        h = kind.body_half_length
        xs = sorted({min(max(o, -h), h) for o in offsets})
        return [(np.array([x, 0.0, kind.grasp_z]), 0.0) for x in xs]
    if isinstance(kind, Banana):
        reach = kind.length / 4.0  # stay on the two middle segments
        xs = sorted({min(max(o, -reach), reach) for o in offsets})
        k = kind.bend * 4.0 / kind.length**2
        return [(np.array([x, k * x * x, kind.grasp_z]), math.atan(2.0 * k * x)) for x in xs]
    raise InputError(f"object kind {kind.name!r} is not movable: no grasps (containers never move)")


def grasp_pose(p_obj: np.ndarray, yaw: float, tilt: float, flip: bool) -> np.ndarray:
    """T_obj_tcp (4, 4): TCP at p_obj, closing axis at `yaw` in the x-y plane, approach tilted
    by `tilt` about the closing axis from straight down; `flip` rotates by pi about the approach axis."""
    R = _rot_z(yaw) @ _R_TOP_DOWN @ _rot_y(tilt) @ _rot_z(math.pi if flip else 0.0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p_obj
    return T


def object_grasps(kind: ObjectKind, config: GraspConfig | None = None) -> GraspSet:
    """Every enumerated grasp of `kind` (no collision filtering), twins at indices 2k and 2k + 1.

    Raises InputError for a container (not movable) or an object wider than the gripper.
    """
    cfg = config or GraspConfig()
    sites = grasp_sites(kind, cfg.offsets)  # InputError for containers
    width = float(getattr(kind, "grasp_width", math.inf))
    if width > GRIPPER_MAX_WIDTH:
        raise InputError(
            f"object {kind.name!r}: grasp width {width:.3f} m exceeds the gripper's {GRIPPER_MAX_WIDTH} m"
        )
    poses, tilts = [], []
    for p_obj, yaw in sites:
        for dz in cfg.height_offsets:
            for tilt in cfg.tilts_deg:
                p = p_obj + np.array([0.0, 0.0, dz])
                for flip in (False, True):
                    poses.append(grasp_pose(p, yaw, math.radians(tilt), flip))
                    tilts.append(math.radians(tilt))
    G = len(poses)
    twin = torch.arange(G) ^ 1  # 2k <-> 2k + 1
    open_width = min(width + cfg.open_margin, GRIPPER_MAX_WIDTH)
    return GraspSet(
        kind=kind.name,
        T_obj_tcp=torch.from_numpy(np.stack(poses)),
        width=torch.full((G,), width, dtype=torch.float64),
        open_width=torch.full((G,), open_width, dtype=torch.float64),
        tilt=torch.tensor(tilts, dtype=torch.float64),
        twin_index=twin,
    )


# --- poses that go with a grasp -----------------------------------------------------------


def world_tcp_poses(T_world_obj: Tensor, T_obj_tcp: Tensor) -> Tensor:
    """TCP poses for object poses (..., 4, 4) and grasps (G, 4, 4): (..., G, 4, 4)."""
    return T_world_obj[..., None, :, :] @ T_obj_tcp


def pregrasp_poses(T_world_tcp: Tensor, offset: float) -> Tensor:
    """Retreat `offset` m back along each TCP's approach axis (-z_tcp): (..., 4, 4) -> (..., 4, 4)."""
    T = T_world_tcp.clone()
    T[..., :3, 3] = T_world_tcp[..., :3, 3] - offset * T_world_tcp[..., :3, 2]
    return T


def lift_poses(T_world_tcp: Tensor, height: float) -> Tensor:
    """The same TCP poses raised `height` m along world z: (..., 4, 4) -> (..., 4, 4)."""
    T = T_world_tcp.clone()
    T[..., 2, 3] = T_world_tcp[..., 2, 3] + height
    return T


# --- collision check against the object itself --------------------------------------------


def _quat_matrix(quat: tuple[float, ...]) -> np.ndarray:
    w, x, y, z = quat
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def object_primitives(
    kind: ObjectKind,
    T_world_obj: np.ndarray | None = None,
    support_plane: bool = False,
    skip: tuple[int, ...] = (),
) -> Primitives:
    """The planner's `Primitives` of `kind` posed at T_world_obj (4, 4) (identity: object frame).

    support_plane adds the half-space below the object's frame (z >= 0 in the object frame);
    skip leaves out the primitives with these indices in `kind.primitives()`.
    """
    T_wo = np.eye(4) if T_world_obj is None else np.asarray(T_world_obj, dtype=np.float64)
    boxes: list = []
    cyls: list = []
    spheres: list = []
    caps: list = []
    for i, prim in enumerate(kind.primitives()):
        if i in skip:
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _quat_matrix(prim.quat), prim.pos
        _append_primitive(prim, T_wo @ T, boxes, cyls, spheres, caps)
    halfspaces = []
    if support_plane:
        n = T_wo[:3, 2]
        halfspaces.append((torch.from_numpy(n.copy()), float(n @ T_wo[:3, 3])))
    return make_primitives(boxes=boxes, cylinders=cyls, spheres=spheres, capsules=caps, halfspaces=halfspaces)


def held_primitives(kind: ObjectKind) -> tuple[int, ...]:
    """Indices in `kind.primitives()` of the body part the fingers close on (toy: the body
    capsule and the flat seat under it, the last primitive; banana: its two middle segments).
    The open fingers straddle it by design."""
    if isinstance(kind, PlushToy):
        return (0, len(kind.primitives()) - 1)
    if isinstance(kind, Banana):
        return (kind.segments // 2 - 1, kind.segments // 2)
    raise InputError(f"object kind {kind.name!r} is not movable: no grasps (containers never move)")


def _append_primitive(
    prim: Primitive, T: np.ndarray, boxes: list, cyls: list, spheres: list, caps: list
) -> None:
    """Sort one posed sim primitive into the lists `make_primitives` takes."""
    s = prim.size
    if prim.type == "box":
        boxes.append((torch.from_numpy(T), torch.tensor(s[:3], dtype=torch.float64)))
    elif prim.type == "cylinder":
        cyls.append((torch.from_numpy(T), s[0], s[1]))
    elif prim.type == "sphere":
        spheres.append((torch.from_numpy(T[:3, 3].copy()), s[0]))
    else:
        axis = T[:3, 2] * s[1]
        caps.append((torch.from_numpy(T[:3, 3] - axis), torch.from_numpy(T[:3, 3] + axis), s[0]))


def gripper_spheres_tcp(spheres: RobotSpheres) -> tuple[Tensor, Tensor]:
    """Spheres of the 2F-85 ("base" group) and link7 in the TCP frame: centres (S, 3), radii (S,)."""
    chain = chain_arrays()
    T_tcp_gripper = np.linalg.inv(chain.T_gripper_tcp)
    T_tcp_link7 = T_tcp_gripper @ np.linalg.inv(chain.T_link7_gripper)
    centers, radii = [], []
    for link, T in ((GRIPPER_BODY, T_tcp_gripper), ("link7", T_tcp_link7)):
        mask = spheres.link_index == spheres.link_names.index(link)
        c = spheres.centers_link[mask].numpy()  # (S_k, 3) in the link frame
        centers.append(c @ T[:3, :3].T + T[:3, 3])
        radii.append(spheres.radii[mask].numpy())
    return torch.from_numpy(np.concatenate(centers)), torch.from_numpy(np.concatenate(radii))


def gripper_clearance(
    grasps: GraspSet, kind: ObjectKind, spheres: RobotSpheres, support_plane: bool = False
) -> Tensor:
    """Smallest signed distance (G,) from the gripper at each grasp to the rest of the object.

    The body part the fingers close on (`held_primitives`) is left out: the fingers straddle
    it, closer than the spheres' conservative bulge resolves. What is checked is whether the
    palm, the finger links and link7 hit the other parts (a toy's head and ears, the banana's
    ends). support_plane also checks the plane the object rests on (object z = 0); the motion
    layer checks the real scene anyway. `spheres` should be `robot_spheres("open")`.
    """
    c_tcp, r = gripper_spheres_tcp(spheres)  # (S, 3), (S,)
    T = grasps.T_obj_tcp  # (G, 4, 4)
    c_obj = torch.einsum("gij,sj->gsi", T[:, :3, :3], c_tcp) + T[:, None, :3, 3]  # (G, S, 3)
    prims = object_primitives(kind, support_plane=support_plane, skip=held_primitives(kind))
    d = point_distances(c_obj, prims) - r[:, None]  # (G, S, P)
    return d.amin(dim=(-1, -2))


def finger_support_clearance(grasps: GraspSet, sweep: FingerSweep | None = None) -> Tensor:
    """Height (G,) of the fingers' lowest point above the object's support plane (object z = 0)
    while the gripper closes at each grasp, metres (negative: through the plane).

    The postures counted run from fully open to the grasp's closing width, plus the first one
    past it (a plush toy squashes, so the fingers close a little beyond its width). The 2F-85's
    fingertips travel on an arc: closed they reach 1.3 cm deeper below the TCP than open, so a
    grasp whose open fingers clear the table can still drive the pads into it as they close
    (tray seed 4, raw: the left pad hit the table at 32 N closing on the pink plush, TCP 2.9 cm
    up at a 20 degree tilt). The same check covers the release: the fingers only rise as they open.
    """
    sw = sweep or finger_sweep()
    T_tcp_gripper = np.linalg.inv(chain_arrays().T_gripper_tcp)
    v_tcp = torch.from_numpy(sw.vertices @ T_tcp_gripper[:3, :3].T + T_tcp_gripper[:3, 3])  # (P, V, 3)
    T = grasps.T_obj_tcp
    z_obj = torch.einsum("gj,pvj->gpv", T[:, 2, :3], v_tcp).amin(-1) + T[:, 2, 3:4]  # (G, P)
    opening = torch.tensor(sw.opening)
    counted = (opening[None, :] >= grasps.width[:, None]).sum(-1) + 1  # postures open .. width, + 1
    upto = torch.arange(len(opening))[None, :] < counted[:, None]  # (G, P)
    return torch.where(upto, z_obj, torch.inf).amin(-1)


def filter_grasps(grasps: GraspSet, kind: ObjectKind, spheres: RobotSpheres, margin: float = 0.0) -> GraspSet:
    """The grasps whose gripper clearance is >= margin (twins of dropped grasps are unlinked)."""
    return grasps.subset(gripper_clearance(grasps, kind, spheres) >= margin)


def grasps_for(
    kind: ObjectKind, spheres: RobotSpheres | None = None, config: GraspConfig | None = None
) -> GraspSet:
    """`object_grasps`, filtered against the object itself when `spheres` is given."""
    cfg = config or GraspConfig()
    grasps = object_grasps(kind, cfg)
    return grasps if spheres is None else filter_grasps(grasps, kind, spheres, cfg.clearance_margin)
