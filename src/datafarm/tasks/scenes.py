"""The three target tasks and their seeded initial-scene distributions.

- `plate`: "Place the toys on the plate with no collisions"; three plush toys and a plate.
- `tray`: "Pack the toys onto the wooden tray"; a banana ON the tray, pink and brown plush.
- `sort`: "Sort the fruits into the green bowl and toys into the blue bowl"; blue elephant and
  pink plush, a banana, a blue (toy) bowl and a green (food) bowl.

A scene is a pure function of (task, seed): every object's footprint centre is drawn uniformly
in the workspace (x in [0.35, 0.75] m, y in [-0.35, 0.35] m, base frame) with a uniform yaw,
the whole footprint must lie on the reachable part of the table, and footprints keep a
clearance of 3 cm so the fingers fit between objects. Objects are placed largest first by
rejection sampling. The tray task's banana is drawn inside the tray.

Seed split: seeds 0 .. EVAL_SEED_START - 1 are generation seeds (demonstrations), seeds
>= EVAL_SEED_START are evaluation seeds, never used for generation. Scenes of different tasks
with the same seed are independent (the task is part of the random stream's key).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datafarm.errors import DatafarmError, InputError
from datafarm.robot.model import TABLE_TOP_Z
from datafarm.tasks.objects import ObjectKind, ObjectPlacement, RoundContainer, Tray, get_kind

TASKS: tuple[str, ...] = ("plate", "tray", "sort")
INSTRUCTIONS: dict[str, str] = {
    "plate": "Place the toys on the plate with no collisions",
    "tray": "Pack the toys onto the wooden tray",
    "sort": "Sort the fruits into the green bowl and toys into the blue bowl",
}
# Object kinds of each task; the instance name of each object is its kind's name.
TASK_OBJECTS: dict[str, tuple[str, ...]] = {
    "plate": ("plate", "blue_elephant", "brown_plush", "pink_plush"),
    "tray": ("wooden_tray", "banana", "pink_plush", "brown_plush"),
    "sort": ("blue_bowl", "green_bowl", "banana", "blue_elephant", "pink_plush"),
}
EVAL_SEED_START = 1_000_000


@dataclass(frozen=True)
class WorkspaceConfig:
    """Where objects may be placed, metres in the robot base frame."""

    x_range: tuple[float, float] = (0.35, 0.75)  # footprint centres
    y_range: tuple[float, float] = (-0.35, 0.35)
    table_x: tuple[float, float] = (0.22, 0.85)  # whole footprints (reachable part of the table)
    table_y: tuple[float, float] = (-0.48, 0.48)
    clearance: float = 0.03  # between footprints
    tries_per_object: int = 200
    restarts: int = 100

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range", "table_x", "table_y"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise InputError(
                    f"WorkspaceConfig.{name} must be (low, high) with low < high, got {(lo, hi)}"
                )
        if self.clearance < 0.0 or self.tries_per_object < 1 or self.restarts < 1:
            raise InputError("WorkspaceConfig: clearance must be >= 0 and tries/restarts >= 1")


@dataclass(frozen=True)
class SceneSpec:
    """One initial scene: the task, its seed and instruction, and where every object is.

    `supports` maps each object name to what it initially rests on: "table" or another
    object's name (the banana of the tray task rests on "wooden_tray").
    """

    task: str
    seed: int
    instruction: str
    objects: tuple[ObjectPlacement, ...]
    supports: tuple[tuple[str, str], ...]

    def placement(self, name: str) -> ObjectPlacement:
        """The placement of object `name`; InputError if the scene has none."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise InputError(f"scene {self.task}/{self.seed} has no object {name!r}")

    def support_of(self, name: str) -> str:
        """What object `name` initially rests on: "table" or another object's name."""
        return dict(self.supports)[self.placement(name).name]


def is_evaluation_seed(seed: int) -> bool:
    """Whether `seed` belongs to the evaluation split (never used for generation)."""
    return _check_seed(seed) >= EVAL_SEED_START


def generation_seeds(n: int, start: int = 0) -> range:
    """`n` consecutive generation seeds from `start`; InputError if they run into evaluation seeds."""
    if n < 0 or start < 0 or start + n > EVAL_SEED_START:
        raise InputError(f"generation seeds must lie in [0, {EVAL_SEED_START}), got start={start}, n={n}")
    return range(start, start + n)


def evaluation_seeds(n: int, start: int = 0) -> range:
    """`n` consecutive evaluation seeds, the `start`-th onwards."""
    if n < 0 or start < 0:
        raise InputError(f"need n >= 0 and start >= 0, got n={n}, start={start}")
    return range(EVAL_SEED_START + start, EVAL_SEED_START + start + n)


def sample_scene(task: str, seed: int, config: WorkspaceConfig | None = None) -> SceneSpec:
    """The initial scene of `task` for `seed` (same arguments -> same scene)."""
    if task not in TASKS:
        raise InputError(f"unknown task {task!r}; choose one of {list(TASKS)}")
    cfg = config or WorkspaceConfig()
    rng = np.random.default_rng(np.random.SeedSequence([TASKS.index(task), _check_seed(seed)]))
    kinds = [get_kind(name) for name in TASK_OBJECTS[task]]
    for _ in range(cfg.restarts):
        scene = _try_scene(task, kinds, rng, cfg)
        if scene is not None:
            placements, supports = scene
            return SceneSpec(task, seed, INSTRUCTIONS[task], placements, supports)
    raise DatafarmError(f"could not place the objects of task {task!r} (seed {seed}) without overlap")


def _try_scene(
    task: str, kinds: list[ObjectKind], rng: np.random.Generator, cfg: WorkspaceConfig
) -> tuple[tuple[ObjectPlacement, ...], tuple[tuple[str, str], ...]] | None:
    """One attempt: objects on the table largest first, the tray task's banana in the tray."""
    on_tray = task == "tray"
    table_kinds = [k for k in kinds if not (on_tray and k.name == "banana")]
    table_kinds.sort(key=lambda k: -k.footprint_radius)
    placed: list[tuple[ObjectPlacement, np.ndarray]] = []  # placement, footprint polygon (V, 2)
    for kind in table_kinds:
        got = _place_on_table(kind, [poly for _, poly in placed], rng, cfg)
        if got is None:
            return None
        placed.append(got)
    supports = [(p.name, "table") for p, _ in placed]
    if on_tray:
        tray = next(p for p, _ in placed if p.kind == "wooden_tray")
        banana = _place_in_tray(get_kind("banana"), tray, rng, cfg)
        if banana is None:
            return None
        placed.append((banana, np.zeros((0, 2))))
        supports.append((banana.name, tray.name))
    order = {name: i for i, name in enumerate(TASK_OBJECTS[task])}
    placed.sort(key=lambda item: order[item[0].name])
    supports.sort(key=lambda item: order[item[0]])
    return tuple(p for p, _ in placed), tuple(supports)


def _place_on_table(
    kind: ObjectKind, others: list[np.ndarray], rng: np.random.Generator, cfg: WorkspaceConfig
) -> tuple[ObjectPlacement, np.ndarray] | None:
    for _ in range(cfg.tries_per_object):
        x, y = rng.uniform(*cfg.x_range), rng.uniform(*cfg.y_range)
        yaw = rng.uniform(-math.pi, math.pi)
        poly = footprint_polygon(kind, np.array([x, y]), yaw, inflate=cfg.clearance / 2.0)
        inside = (
            np.all(poly[:, 0] >= cfg.table_x[0])
            and np.all(poly[:, 0] <= cfg.table_x[1])
            and np.all(poly[:, 1] >= cfg.table_y[0])
            and np.all(poly[:, 1] <= cfg.table_y[1])
        )
        if inside and not any(convex_overlap(poly, other) for other in others):
            return ObjectPlacement.on_table(kind.name, float(x), float(y), float(yaw)), poly
    return None


def _place_in_tray(
    kind: ObjectKind, tray: ObjectPlacement, rng: np.random.Generator, cfg: WorkspaceConfig
) -> ObjectPlacement | None:
    """`kind` resting on the tray floor, its footprint inside the tray's walls."""
    tray_kind = get_kind(tray.kind)
    assert isinstance(tray_kind, Tray)
    region = tray_kind.inside
    hx, hy = region.half_extents
    tray_yaw = 2.0 * math.atan2(tray.quat[3], tray.quat[0])
    for _ in range(cfg.tries_per_object):
        p_tray = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])
        yaw_rel = rng.uniform(-math.pi, math.pi)
        poly = footprint_polygon(kind, p_tray, yaw_rel)  # in the tray frame
        if np.all(np.abs(poly[:, 0]) <= hx - 0.005) and np.all(np.abs(poly[:, 1]) <= hy - 0.005):
            c, s = math.cos(tray_yaw), math.sin(tray_yaw)
            x = tray.pos[0] + c * p_tray[0] - s * p_tray[1]
            y = tray.pos[1] + s * p_tray[0] + c * p_tray[1]
            yaw = math.remainder(tray_yaw + yaw_rel, 2.0 * math.pi)
            quat = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))
            return ObjectPlacement(kind.name, (float(x), float(y), TABLE_TOP_Z + region.floor_z), quat)
    return None


def footprint_polygon(
    kind: ObjectKind, center_xy: np.ndarray, yaw: float, inflate: float = 0.0
) -> np.ndarray:
    """Convex footprint of `kind` at (center_xy (2,), yaw), grown by `inflate` m: vertices (V, 2), CCW.

    Round containers get a circumscribed 24-gon, everything else its oriented footprint rectangle.
    """
    if isinstance(kind, RoundContainer):
        r = (kind.footprint_radius + inflate) / math.cos(math.pi / 24)
        a = yaw + np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
        local = r * np.stack([np.cos(a), np.sin(a)], axis=1)  # already rotated
        return local + center_xy
    hx, hy = kind.footprint_half_extents
    hx, hy = hx + inflate, hy + inflate
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    return local @ R.T + center_xy


def convex_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex polygons (V, 2) overlap, by the separating-axis theorem."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly  # (V, 2)
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T  # (Va, V), (Vb, V)
        separated = (pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))
        if np.any(separated):
            return False
    return True


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)
