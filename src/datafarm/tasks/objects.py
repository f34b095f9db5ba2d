"""The task objects: plate, two bowls, a wooden tray, three plush toys and a banana, and their placements.

Every object is a rigid compound of MuJoCo primitives (box, sphere, capsule, cylinder), the
same primitives the planner's signed-distance code understands, so `primitives()` is the one
description of an object's shape for the simulator *and* the planner.

Object frame: origin at the centre of the object's footprint on its support plane, z up; an
object at rest on the table has its frame at z = TABLE_TOP_Z. The "grasp axis" of toys and
the banana is the object's y axis (the gripper's closing axis lies along it for a top-down
grasp); containers are grasped at their rim with the closing axis across the wall.

Sizes and masses are those of everyday objects, scaled so that a Robotiq 2F-85 (85 mm
stroke) can pinch them: toys 9-11 cm long and 6 cm wide, a 25 cm plate, 18 cm bowls and a
34 x 24 cm tray.

A scene places objects by `ObjectPlacement` (catalog kind, instance name, world pose). These
definitions sit below both the planner and the simulator (`datafarm.sim.objects.add_object`
turns a kind into MuJoCo bodies), so the planner does not import the simulator.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import mujoco
import numpy as np

from datafarm.errors import InputError
from datafarm.robot.model import TABLE_TOP_Z

PrimitiveType = Literal["box", "sphere", "capsule", "cylinder"]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # w, x, y, z
RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class Primitive:
    """One geom in the object frame, with MuJoCo's size convention.

    box: half extents (3,); sphere: (radius,); capsule and cylinder: (radius, half length of
    the axis), the axis being the geom's local z.
    """

    type: PrimitiveType
    size: tuple[float, ...]
    pos: Vec3 = (0.0, 0.0, 0.0)
    quat: Quat = (1.0, 0.0, 0.0, 0.0)

    def volume(self) -> float:
        """Volume in m^3 (used to split an object's mass over its geoms)."""
        s = self.size
        if self.type == "box":
            return 8.0 * s[0] * s[1] * s[2]
        if self.type == "sphere":
            return 4.0 / 3.0 * math.pi * s[0] ** 3
        if self.type == "capsule":
            return math.pi * s[0] ** 2 * 2.0 * s[1] + 4.0 / 3.0 * math.pi * s[0] ** 3
        return math.pi * s[0] ** 2 * 2.0 * s[1]

    def support(self, direction: np.ndarray) -> float:
        """Largest extent of the primitive along the unit vector `direction` (3,), object frame."""
        e = np.asarray(direction, dtype=float)
        R = _quat_to_mat(self.quat)
        c = float(np.asarray(self.pos) @ e)
        e_local = R.T @ e  # (3,)
        if self.type == "box":
            return c + float(np.abs(e_local) @ np.asarray(self.size))
        r = self.size[0]
        if self.type == "sphere":
            return c + r
        h = self.size[1]
        if self.type == "capsule":
            return c + h * abs(e_local[2]) + r
        # Cylinder: the axis end along e plus the rim disc's extent perpendicular to the axis.
        return c + h * abs(e_local[2]) + r * math.sqrt(max(0.0, 1.0 - e_local[2] ** 2))


@dataclass(frozen=True)
class InsideRegion:
    """The flat inside of a container, in the object frame.

    A disc of `radius` (plate, bowls) or a rectangle of `half_extents` (tray), from the top of
    the container's floor (`floor_z`) up to the rim (`top_z`). Something is "in" or "on" the
    container when its footprint centre lies inside and it rests above `floor_z`.
    """

    shape: Literal["disc", "rect"]
    floor_z: float
    top_z: float
    radius: float = 0.0
    half_extents: tuple[float, float] = (0.0, 0.0)

    def contains_xy(self, p_obj_xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 2) in the object frame lie inside, shrunk by `margin`; bool (...)."""
        p = np.asarray(p_obj_xy, dtype=float)
        if self.shape == "disc":
            return np.linalg.norm(p, axis=-1) <= self.radius - margin
        hx, hy = self.half_extents
        return (np.abs(p[..., 0]) <= hx - margin) & (np.abs(p[..., 1]) <= hy - margin)


def _quat_to_mat(quat: Quat) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float))
    return R.reshape(3, 3)


def _axis_quat(axis: np.ndarray) -> Quat:
    """Quaternion turning local z onto the unit vector `axis` (3,)."""
    q = np.zeros(4)
    mujoco.mju_quatZ2Vec(q, np.asarray(axis, dtype=float))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _yaw_quat(yaw: float) -> Quat:
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def capsule_between(p0: Vec3, p1: Vec3, radius: float) -> Primitive:
    """A capsule of `radius` whose axis runs from p0 to p1 (object frame)."""
    a, b = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    half = float(np.linalg.norm(b - a)) / 2.0
    assert half > 0.0, "capsule endpoints coincide"
    mid = (a + b) / 2.0
    return Primitive(
        "capsule", (radius, half), (float(mid[0]), float(mid[1]), float(mid[2])), _axis_quat(b - a)
    )


@dataclass(frozen=True)
class ObjectKind(abc.ABC):
    """Common interface of every object kind (subclasses add their geometry parameters)."""

    name: str
    rgba: RGBA
    mass: float
    friction: Vec3

    def __post_init__(self) -> None:
        if not self.mass > 0.0:
            raise InputError(f"object kind {self.name!r}: mass must be > 0, got {self.mass}")
        if not all(0.0 <= c <= 1.0 for c in self.rgba):
            raise InputError(f"object kind {self.name!r}: rgba must lie in [0, 1], got {self.rgba}")

    @abc.abstractmethod
    def primitives(self) -> tuple[Primitive, ...]:
        """The object's geoms in its own frame."""

    @property
    def soft(self) -> bool:
        """Whether contacts use the soft (plush) parameters."""
        return False

    @cached_property
    def height(self) -> float:
        """Top of the object above its support plane, metres."""
        return float(max(p.support(np.array([0.0, 0.0, 1.0])) for p in self.primitives()))

    @cached_property
    def footprint_radius(self) -> float:
        """Radius of a vertical cylinder about the frame's z axis holding the whole object, metres.

        Evaluated over 72 horizontal directions (the footprints are unions of convex pieces, so
        this is exact to cos(2.5 deg)).
        """
        a = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
        dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)  # (72, 3)
        return float(max(p.support(d) for p in self.primitives() for d in dirs) / math.cos(math.pi / 72))

    @cached_property
    def footprint_half_extents(self) -> tuple[float, float]:
        """Half extents (x, y) of an axis-aligned rectangle about the origin holding the footprint."""
        axes = np.eye(3)
        hx = max(max(p.support(axes[0]), p.support(-axes[0])) for p in self.primitives())
        hy = max(max(p.support(axes[1]), p.support(-axes[1])) for p in self.primitives())
        return (float(hx), float(hy))


@dataclass(frozen=True)
class PlushToy(ObjectKind):
    """A small plush toy: a horizontal body capsule along x, a head sphere and decorations.

    The grasp is across the body (object y): `grasp_width` = 2 * body_radius, at height
    `grasp_z` (the body axis).
    """

    style: Literal["elephant", "bear", "bunny"] = "bear"
    body_radius: float = 0.03
    body_half_length: float = 0.018
    head_radius: float = 0.026

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.01 <= self.body_radius <= 0.04:
            raise InputError(f"plush {self.name!r}: body_radius must be in [0.01, 0.04] m (gripper stroke)")

    @property
    def soft(self) -> bool:
        return True

    @property
    def grasp_width(self) -> float:
        return 2.0 * self.body_radius

    @property
    def grasp_z(self) -> float:
        return self.body_radius

    def primitives(self) -> tuple[Primitive, ...]:
        r, h, rh = self.body_radius, self.body_half_length, self.head_radius
        body = capsule_between((-h, 0.0, r), (h, 0.0, r), r)
        # The head sits on the front of the body, clear of the pads when grasped at the middle.
        head_c = (h + 0.85 * rh, 0.0, 2.0 * r + 0.2 * rh)
        head = Primitive("sphere", (rh,), head_c)
        # A flat seat under the body: a capsule alone rests on a line and, with the head above
        # its axis, rolls over like an inverted pendulum within seconds. Plush toys sit flat.
        seat = Primitive("box", (h + 0.5 * r, 0.6 * r, 0.12 * r), (0.0, 0.0, 0.12 * r))
        return (body, head, *self._decorations(head_c), seat)

    def _decorations(self, head_c: Vec3) -> tuple[Primitive, ...]:
        rh = self.head_radius
        hx, _, hz = head_c
        if self.style == "elephant":
            trunk = capsule_between(
                (hx + 0.8 * rh, 0.0, hz - 0.1 * rh), (hx + 1.2 * rh, 0.0, hz - 1.2 * rh), 0.008
            )
            ears = tuple(
                Primitive("box", (0.004, 0.016, 0.02), (hx - 0.1 * rh, s * 0.9 * rh, hz), _yaw_quat(s * 0.5))
                for s in (-1.0, 1.0)
            )
            return (trunk, *ears)
        if self.style == "bunny":
            return tuple(
                capsule_between(
                    (hx - 0.2 * rh, s * 0.4 * rh, hz + 0.7 * rh),
                    (hx - 0.5 * rh, s * 0.5 * rh, hz + 1.9 * rh),
                    0.007,
                )
                for s in (-1.0, 1.0)
            )
        return tuple(
            Primitive("sphere", (0.010,), (hx - 0.1 * rh, s * 0.75 * rh, hz + 0.7 * rh)) for s in (-1.0, 1.0)
        )


@dataclass(frozen=True)
class Banana(ObjectKind):
    """A banana: a chain of capsules along a parabolic arc in the x-y plane, lying on the table.

    `length` is the chord from tip to tip; the middle bulges towards -y by `bend` from the tips
    and sits on the frame's z axis. The grasp is across the middle (object y), `grasp_width` =
    2 * radius at `grasp_z` = radius, plus a short stem at the +x tip.
    """

    length: float = 0.18
    radius: float = 0.018
    bend: float = 0.03
    segments: int = 4

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.segments < 2 or not 0.0 <= self.bend < self.length / 2:
            raise InputError(f"banana {self.name!r}: need segments >= 2 and 0 <= bend < length / 2")

    @property
    def grasp_width(self) -> float:
        return 2.0 * self.radius

    @property
    def grasp_z(self) -> float:
        return self.radius

    def arc_points(self) -> np.ndarray:
        """Joints of the capsule chain, (segments + 1, 3); the arc's middle lies on the frame's z axis."""
        t = np.linspace(-1.0, 1.0, self.segments + 1)
        x = t * self.length / 2.0
        y = self.bend * t**2  # a parabola: apex (the grasp point) at the origin, tips at y = bend
        return np.stack([x, y, np.full_like(x, self.radius)], axis=1)

    def primitives(self) -> tuple[Primitive, ...]:
        pts = self.arc_points()
        caps = [capsule_between(tuple(pts[i]), tuple(pts[i + 1]), self.radius) for i in range(self.segments)]
        stem = capsule_between(tuple(pts[-1]), tuple(pts[-1] + np.array([0.015, 0.006, 0.002])), 0.006)
        return (*caps, stem)


def _ring(radius: float, thickness: float, z0: float, z1: float, n: int) -> tuple[Primitive, ...]:
    """A vertical wall of `n` boxes around a circle of `radius` (wall centre line), from z0 to z1."""
    # Segments a little longer than the chord so neighbours overlap and the wall has no gaps.
    half_len = radius * math.tan(math.pi / n) + thickness / 2.0
    out = []
    for i in range(n):
        a = 2.0 * math.pi * i / n
        pos = (radius * math.cos(a), radius * math.sin(a), (z0 + z1) / 2.0)
        out.append(Primitive("box", (thickness / 2.0, half_len, (z1 - z0) / 2.0), pos, _yaw_quat(a)))
    return tuple(out)


@dataclass(frozen=True)
class RoundContainer(ObjectKind):
    """A plate or a bowl: a floor disc and a vertical rim wall of boxes standing on it; flat inside.

    The rim is the grasp: closing axis radial across the wall (`wall_thickness`), fingers
    reaching down from the top of the wall (`wall_height`).
    """

    radius: float = 0.09  # outer radius of the rim wall
    wall_height: float = 0.065  # top of the rim above the support plane
    wall_thickness: float = 0.006
    floor_thickness: float = 0.008
    wall_segments: int = 24

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.floor_thickness < self.wall_height or not 2 * self.wall_thickness < self.radius:
            raise InputError(
                f"container {self.name!r}: floor must be below the rim and the wall thinner than r"
            )

    @property
    def wall_radius(self) -> float:
        """Radius of the wall's centre line, metres."""
        return self.radius - self.wall_thickness / 2.0

    @property
    def inside(self) -> InsideRegion:
        return InsideRegion(
            "disc", self.floor_thickness, self.wall_height, radius=self.radius - self.wall_thickness
        )

    def primitives(self) -> tuple[Primitive, ...]:
        floor = Primitive(
            "cylinder",
            (self.radius - 0.5 * self.wall_thickness, self.floor_thickness / 2.0),
            (0.0, 0.0, self.floor_thickness / 2.0),
        )
        # The wall starts half-way up the floor disc, so only the disc touches the table: a real
        # bowl stands on its base, and 24 wall boxes on the table would add ~100 contacts.
        wall = _ring(
            self.wall_radius,
            self.wall_thickness,
            self.floor_thickness / 2.0,
            self.wall_height,
            self.wall_segments,
        )
        return (floor, *wall)


@dataclass(frozen=True)
class Tray(ObjectKind):
    """A wooden tray: a rectangular base and four low walls; grasped at the middle of a wall."""

    half_extents: tuple[float, float] = (0.17, 0.12)  # outer, x and y
    wall_height: float = 0.045
    wall_thickness: float = 0.012
    floor_thickness: float = 0.010

    def __post_init__(self) -> None:
        super().__post_init__()
        if min(self.half_extents) <= 2 * self.wall_thickness or self.floor_thickness >= self.wall_height:
            raise InputError(f"tray {self.name!r}: walls too thick or floor above the rim")

    @property
    def inside(self) -> InsideRegion:
        hx, hy = self.half_extents
        t = self.wall_thickness
        return InsideRegion("rect", self.floor_thickness, self.wall_height, half_extents=(hx - t, hy - t))

    def primitives(self) -> tuple[Primitive, ...]:
        hx, hy = self.half_extents
        t, h, f = self.wall_thickness, self.wall_height, self.floor_thickness
        base = Primitive("box", (hx, hy, f / 2.0), (0.0, 0.0, f / 2.0))
        zc, hz = (f + h) / 2.0, (h - f) / 2.0
        walls = (
            Primitive("box", (t / 2.0, hy, hz), (hx - t / 2.0, 0.0, zc)),
            Primitive("box", (t / 2.0, hy, hz), (-hx + t / 2.0, 0.0, zc)),
            Primitive("box", (hx - t, t / 2.0, hz), (0.0, hy - t / 2.0, zc)),
            Primitive("box", (hx - t, t / 2.0, hz), (0.0, -hy + t / 2.0, zc)),
        )
        return (base, *walls)


Container = RoundContainer | Tray

# The catalog: one kind per object the three tasks need. Colours follow the task text.
CATALOG: dict[str, ObjectKind] = {
    kind.name: kind
    for kind in (
        PlushToy(
            "blue_elephant",
            rgba=(0.35, 0.55, 0.85, 1.0),
            mass=0.08,
            friction=(1.0, 0.01, 0.001),
            style="elephant",
            body_radius=0.03,
            body_half_length=0.02,
            head_radius=0.027,
        ),
        PlushToy(
            "brown_plush",
            rgba=(0.50, 0.32, 0.18, 1.0),
            mass=0.09,
            friction=(1.0, 0.01, 0.001),
            style="bear",
            body_radius=0.031,
            body_half_length=0.016,
            head_radius=0.027,
        ),
        PlushToy(
            "pink_plush",
            rgba=(0.95, 0.55, 0.70, 1.0),
            mass=0.07,
            friction=(1.0, 0.01, 0.001),
            style="bunny",
            body_radius=0.029,
            body_half_length=0.017,
            head_radius=0.025,
        ),
        Banana("banana", rgba=(0.95, 0.82, 0.20, 1.0), mass=0.12, friction=(0.8, 0.01, 0.001), length=0.16),
        RoundContainer(
            "plate",
            rgba=(0.93, 0.93, 0.90, 1.0),
            mass=0.25,
            friction=(0.6, 0.005, 0.0001),
            radius=0.125,
            wall_height=0.035,
            wall_thickness=0.008,
            floor_thickness=0.006,
            wall_segments=28,
        ),
        RoundContainer(
            "blue_bowl",
            rgba=(0.15, 0.30, 0.80, 1.0),
            mass=0.15,
            friction=(0.7, 0.005, 0.0001),
            radius=0.09,
            wall_height=0.065,
            wall_thickness=0.006,
            floor_thickness=0.008,
        ),
        # The food bowl is a wide fruit bowl: a banana (about 0.2 m tip to tip) lies flat in it.
        RoundContainer(
            "green_bowl",
            rgba=(0.20, 0.65, 0.25, 1.0),
            mass=0.2,
            friction=(0.7, 0.005, 0.0001),
            radius=0.125,
            wall_height=0.065,
            wall_thickness=0.006,
            floor_thickness=0.008,
        ),
        Tray("wooden_tray", rgba=(0.70, 0.52, 0.32, 1.0), mass=0.3, friction=(0.7, 0.005, 0.0001)),
    )
}


def get_kind(name: str) -> ObjectKind:
    """The catalog entry `name`; raises InputError naming the unknown kind."""
    if name not in CATALOG:
        raise InputError(f"unknown object kind {name!r}; known: {sorted(CATALOG)}")
    return CATALOG[name]


@dataclass(frozen=True)
class ObjectPlacement:
    """One task object in a scene: its catalog `kind`, instance `name` and world pose.

    pos: (3,) metres of the object frame (footprint centre on its support plane);
    quat: (4,) w-x-y-z. `name` defaults to the kind's name.
    """

    kind: str
    pos: Vec3
    quat: Quat = (1.0, 0.0, 0.0, 0.0)
    name: str = field(default="")

    def __post_init__(self) -> None:
        get_kind(self.kind)  # raises InputError on an unknown kind
        if not self.name:
            object.__setattr__(self, "name", self.kind)
        if len(self.pos) != 3 or len(self.quat) != 4 or not np.all(np.isfinite([*self.pos, *self.quat])):
            raise InputError(
                f"object {self.name!r}: pos must be 3 finite numbers and quat 4, got {self.pos}, {self.quat}"
            )
        if abs(float(np.linalg.norm(self.quat)) - 1.0) > 1e-6:
            raise InputError(f"object {self.name!r}: quat {self.quat} is not unit length")

    @staticmethod
    def on_table(kind: str, x: float, y: float, yaw: float = 0.0, name: str = "") -> ObjectPlacement:
        """`kind` resting on the table top at (x, y) with heading `yaw` (rad)."""
        quat = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))
        return ObjectPlacement(kind, (x, y, TABLE_TOP_Z), quat, name)
