"""The paper's 7 binary subgoals per task, scored from the simulation state of a whole rollout.

A rollout is summarised by a `RolloutTrace`: per recorded frame, every task object's pose, the
height of its lowest point, its speed, which objects touch which (from MuJoCo contacts),
whether it touches the table and whether the gripper holds it (both finger pads touch it).
`datafarm.sim.recorder` builds the trace while a plan executes; `score(task, trace)` is a pure
function of it. Success = every subgoal met; progress = the fraction met.

Relations, all evaluated per frame (`RubricConfig` holds the thresholds):

* **resting on / in S** (plate, tray, bowl): the object touches S, its centre of mass lies
  inside S's flat inside region (`InsideRegion.contains_xy`, in S's frame), the gripper does
  not hold it and it moves slower than `rest_speed`. Touching means direct contact: a toy lying
  on another toy on the plate does not rest on the plate.
* **resting on the table**: touches the table, not held, slower than `rest_speed`.
* **lifted**: at some frame the gripper holds the object and the object's lowest point is
  more than `lift_height` (2 cm) above its lowest point in the first frame. The first frame is
  the settled initial scene, so for the tray task's banana "lifted" means "off the tray".
* **released**: not held.

"Ends up" means: in the last frame of the trace. The subgoal names are the paper's (appendix,
"Task Evaluation Subgoals"). Toys and food are told apart by their catalog kind (`PlushToy` vs
`Banana`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from datafarm.errors import ConfigError, InputError
from datafarm.tasks.objects import Banana, PlushToy, RoundContainer, Tray, get_kind

# The objects of each task by role (instance names are the catalog kinds, see tasks.scenes).
BLUE_TOY, BROWN_TOY, PINK_TOY, BANANA = "blue_elephant", "brown_plush", "pink_plush", "banana"
PLATE, TRAY, TOY_BOWL, FOOD_BOWL = "plate", "wooden_tray", "blue_bowl", "green_bowl"

SUBGOALS: dict[str, tuple[str, ...]] = {
    "plate": (
        "blue_toy_on_plate",
        "brown_toy_on_plate",
        "pink_toy_on_plate",
        "blue_toy_lifted",
        "brown_toy_lifted",
        "pink_toy_lifted",
        "items_spaced",
    ),
    "tray": (
        "banana_off_tray",
        "pink_toy_on_tray",
        "brown_toy_on_tray",
        "banana_lifted",
        "pink_toy_lifted",
        "brown_toy_lifted",
        "tray_cleared_first",
    ),
    "sort": (
        "blue_toy_in_bowl",
        "pink_toy_in_bowl",
        "banana_in_bowl",
        "blue_toy_lifted",
        "pink_toy_lifted",
        "banana_lifted",
        "sort_clean",
    ),
}


@dataclass(frozen=True)
class RubricConfig:
    """Thresholds of the relations. lift_height: m above the initial lowest point;
    rest_speed: m/s, below which an object counts as at rest."""

    lift_height: float = 0.02
    rest_speed: float = 0.05

    def __post_init__(self) -> None:
        if not self.lift_height > 0.0:
            raise ConfigError(f"RubricConfig.lift_height must be > 0 m, got {self.lift_height}")
        if not self.rest_speed > 0.0:
            raise ConfigError(f"RubricConfig.rest_speed must be > 0 m/s, got {self.rest_speed}")


def _frozen(value: np.ndarray, dtype: type, name: str, shape: tuple[int, ...]) -> np.ndarray:
    arr: np.ndarray = np.array(value, dtype=dtype)
    if arr.shape != shape:
        raise InputError(f"RolloutTrace.{name} must have shape {shape}, got {arr.shape}")
    if arr.dtype != np.bool_ and not np.all(np.isfinite(arr)):
        raise InputError(f"RolloutTrace.{name} has non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class RolloutTrace:
    """The task objects' state over a rollout, T frames x n objects (arrays read-only).

    names, kinds: (n,) instance names and catalog kinds.
    time: (T,) s. poses: (T, n, 7) object frame [x, y, z, qw, qx, qy, qz] in the world frame.
    com: (T, n, 3) centre of mass, world. lowest_z: (T, n) lowest point of the object's geoms, m.
    speed: (T, n) linear speed of the object frame, m/s.
    touching: (T, n, n) bool, symmetric, contact between objects i and j (diagonal False).
    on_table: (T, n) bool, contact with the table top. held: (T, n) bool, both finger pads
    touch the object.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    time: np.ndarray
    poses: np.ndarray
    com: np.ndarray
    lowest_z: np.ndarray
    speed: np.ndarray
    touching: np.ndarray
    on_table: np.ndarray
    held: np.ndarray
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n, T = len(self.names), int(np.shape(self.time)[0]) if np.ndim(self.time) == 1 else -1
        if T < 1:
            raise InputError(
                f"RolloutTrace.time must be a non-empty (T,) array, got shape {np.shape(self.time)}"
            )
        if len(self.kinds) != n or len(set(self.names)) != n:
            raise InputError(f"RolloutTrace: {n} names (must be distinct) but {len(self.kinds)} kinds")
        for kind in self.kinds:
            get_kind(kind)
        shapes = {
            "time": (float, (T,)), "poses": (float, (T, n, 7)), "com": (float, (T, n, 3)),
            "lowest_z": (float, (T, n)), "speed": (float, (T, n)), "touching": (bool, (T, n, n)),
            "on_table": (bool, (T, n)), "held": (bool, (T, n)),
        }  # fmt: skip
        for name, (dtype, shape) in shapes.items():
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype, name, shape))
        object.__setattr__(self, "_index", {name: i for i, name in enumerate(self.names)})

    @property
    def num_frames(self) -> int:
        return int(self.time.shape[0])

    def index(self, name: str) -> int:
        """Column of object `name`; InputError naming the objects present if it is missing."""
        if name not in self._index:
            raise InputError(f"rollout trace has no object {name!r}; objects: {list(self.names)}")
        return self._index[name]


@dataclass(frozen=True)
class RubricResult:
    """Subgoals of one rollout, name -> met, in the paper's order."""

    task: str
    subgoals: dict[str, bool]

    @property
    def success(self) -> bool:
        return all(self.subgoals.values())

    @property
    def progress(self) -> float:
        return sum(self.subgoals.values()) / len(self.subgoals)

    def failed(self) -> tuple[str, ...]:
        """Names of the unmet subgoals."""
        return tuple(name for name, ok in self.subgoals.items() if not ok)


# ---------------------------------------------------------------------------------------------
# Relations, per frame: (T,) bool arrays


def _quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) w-x-y-z."""
    w, x, y, z = np.moveaxis(np.asarray(quat, dtype=float), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def com_in_frame_of(trace: RolloutTrace, obj: str, other: str) -> np.ndarray:
    """Centre of mass of `obj` in the frame of `other`, per frame: (T, 3)."""
    i, j = trace.index(obj), trace.index(other)
    R_world_other = _quat_to_matrix(trace.poses[:, j, 3:])  # (T, 3, 3)
    d_world = trace.com[:, i] - trace.poses[:, j, :3]  # (T, 3)
    return np.einsum("tji,tj->ti", R_world_other, d_world)


def at_rest(trace: RolloutTrace, obj: str, cfg: RubricConfig) -> np.ndarray:
    """Not held and slower than cfg.rest_speed: (T,) bool."""
    i = trace.index(obj)
    return ~trace.held[:, i] & (trace.speed[:, i] < cfg.rest_speed)


def resting_in(trace: RolloutTrace, obj: str, support: str, cfg: RubricConfig) -> np.ndarray:
    """`obj` rests on / in the container `support` (plate, bowl, tray): (T,) bool."""
    kind = get_kind(trace.kinds[trace.index(support)])
    if not isinstance(kind, RoundContainer | Tray):
        raise InputError(f"{support!r} ({kind.name}) is not a container: nothing rests in it")
    inside = kind.inside.contains_xy(com_in_frame_of(trace, obj, support)[:, :2])
    touches = trace.touching[:, trace.index(obj), trace.index(support)]
    return touches & inside & at_rest(trace, obj, cfg)


def resting_on_table(trace: RolloutTrace, obj: str, cfg: RubricConfig) -> np.ndarray:
    """`obj` touches the table top and is at rest: (T,) bool."""
    return trace.on_table[:, trace.index(obj)] & at_rest(trace, obj, cfg)


def off_container(trace: RolloutTrace, obj: str, container: str, cfg: RubricConfig) -> np.ndarray:
    """`obj` released on the table with its centre outside `container`'s outer footprint: (T,) bool."""
    kind = get_kind(trace.kinds[trace.index(container)])
    hx, hy = kind.footprint_half_extents
    p = com_in_frame_of(trace, obj, container)  # (T, 3)
    if isinstance(kind, RoundContainer):
        over = np.linalg.norm(p[:, :2], axis=-1) <= kind.radius
    else:
        over = (np.abs(p[:, 0]) <= hx) & (np.abs(p[:, 1]) <= hy)
    return resting_on_table(trace, obj, cfg) & ~over


def was_lifted(trace: RolloutTrace, obj: str, cfg: RubricConfig) -> bool:
    """Held with its lowest point > cfg.lift_height above the first frame's, at some frame."""
    i = trace.index(obj)
    rise = trace.lowest_z[:, i] - trace.lowest_z[0, i]  # (T,)
    return bool(np.any(trace.held[:, i] & (rise > cfg.lift_height)))


def _is_toy(trace: RolloutTrace, name: str) -> bool:
    return isinstance(get_kind(trace.kinds[trace.index(name)]), PlushToy)


def _is_food(trace: RolloutTrace, name: str) -> bool:
    return isinstance(get_kind(trace.kinds[trace.index(name)]), Banana)


def _final(x: np.ndarray) -> bool:
    return bool(x[-1])


# ---------------------------------------------------------------------------------------------
# The three rubrics


def _plate(trace: RolloutTrace, cfg: RubricConfig) -> dict[str, bool]:
    toys = {"blue": BLUE_TOY, "brown": BROWN_TOY, "pink": PINK_TOY}
    on = {c: _final(resting_in(trace, toy, PLATE, cfg)) for c, toy in toys.items()}
    placed = [trace.index(toy) for c, toy in toys.items() if on[c]]
    touch = trace.touching[-1][np.ix_(placed, placed)]  # (P, P)
    out = {f"{c}_toy_on_plate": on[c] for c in toys}
    out |= {f"{c}_toy_lifted": was_lifted(trace, toy, cfg) for c, toy in toys.items()}
    out["items_spaced"] = len(placed) >= 2 and not bool(touch.any())
    return out


def _tray(trace: RolloutTrace, cfg: RubricConfig) -> dict[str, bool]:
    toys = {"pink": PINK_TOY, "brown": BROWN_TOY}
    banana_off = off_container(trace, BANANA, TRAY, cfg)  # (T,)
    toy_on = np.stack([resting_in(trace, toy, TRAY, cfg) for toy in toys.values()])  # (2, T)
    any_on = toy_on.any(axis=0)  # (T,)
    first = int(np.argmax(any_on))
    out = {"banana_off_tray": _final(banana_off)}
    out |= {f"{c}_toy_on_tray": _final(row) for c, row in zip(toys, toy_on, strict=True)}
    out["banana_lifted"] = was_lifted(trace, BANANA, cfg)
    out |= {f"{c}_toy_lifted": was_lifted(trace, toy, cfg) for c, toy in toys.items()}
    out["tray_cleared_first"] = bool(any_on.any()) and bool(banana_off[first])
    return out


def _sort(trace: RolloutTrace, cfg: RubricConfig) -> dict[str, bool]:
    items = (BLUE_TOY, PINK_TOY, BANANA)
    in_bowl = {(o, b): _final(resting_in(trace, o, b, cfg)) for o in items for b in (TOY_BOWL, FOOD_BOWL)}
    placed = [o for o in items if in_bowl[(o, TOY_BOWL)] or in_bowl[(o, FOOD_BOWL)]]
    mixed = [
        any(in_bowl[(o, b)] and _is_toy(trace, o) for o in items)
        and any(in_bowl[(o, b)] and _is_food(trace, o) for o in items)
        for b in (TOY_BOWL, FOOD_BOWL)
    ]
    return {
        "blue_toy_in_bowl": in_bowl[(BLUE_TOY, TOY_BOWL)],
        "pink_toy_in_bowl": in_bowl[(PINK_TOY, TOY_BOWL)],
        "banana_in_bowl": in_bowl[(BANANA, FOOD_BOWL)],
        "blue_toy_lifted": was_lifted(trace, BLUE_TOY, cfg),
        "pink_toy_lifted": was_lifted(trace, PINK_TOY, cfg),
        "banana_lifted": was_lifted(trace, BANANA, cfg),
        "sort_clean": len(placed) >= 2 and not any(mixed),
    }


_RUBRICS: dict[str, Callable[[RolloutTrace, RubricConfig], dict[str, bool]]] = {
    "plate": _plate,
    "tray": _tray,
    "sort": _sort,
}


def score(task: str, trace: RolloutTrace, config: RubricConfig | None = None) -> RubricResult:
    """The 7 subgoals of `task` ("plate", "tray", "sort") for a rollout's trace.

    Raises InputError on an unknown task or a trace missing one of the task's objects.
    """
    if task not in _RUBRICS:
        raise InputError(f"unknown task {task!r}; choose one of {sorted(_RUBRICS)}")
    subgoals = _RUBRICS[task](trace, config or RubricConfig())
    assert tuple(subgoals) == SUBGOALS[task], (task, tuple(subgoals))
    return RubricResult(task, subgoals)
