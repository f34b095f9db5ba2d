"""The symbolic layer of the TAMP planner: objects, regions, predicates, operators, skeleton search.

A *skeleton* is a sequence of symbolic actions, `pick(obj)` and `place(obj, region)`, whose
continuous parameters (grasps, placements, configurations, motions) are left open; the
continuous layer fills them in and moves on to the next skeleton when one fails (TiPToP's
cuTAMP works the same way, see the paper's "Preliminaries").

Vocabulary (names are the scene's object names, `datafarm.tasks.scenes`):

- objects: every scene object. Movable objects are the plush toys and the banana; the
  containers (plate, bowls, tray) never move and double as regions.
- regions: each container's flat inside, plus the table (`TABLE`).
- predicates: `On(obj, region)`, `Holding(obj)`, `HandEmpty`, `Clear(region)`.
  `Clear(region)` is derived: a region is clear unless an object that *obstructs* it rests on
  it. An object obstructs the region it starts on when the goal sends it somewhere else (the
  banana on the tray in the `tray` task); so "the tray is obstructed while the banana is on it".
  The table is always clear.
- operators:
  `pick(o)`: pre HandEmpty, On(o, r), o movable; eff Holding(o), not HandEmpty, not On(o, r).
  `place(o, r)`: pre Holding(o), Clear(r); eff On(o, r), HandEmpty, not Holding(o).

Goals come from the task definition (DESIGN.md, "Tasks"), by object class, not by name:
plate: every plush toy on the plate; tray: the banana on the table, every plush toy on the
tray; sort: plush toys in the blue bowl, fruit (the banana) in the green bowl. The hand must
be empty at the end.

The search (`skeletons`) is A* over action sequences (not over states: different goal
orderings reach the same state, and the continuous layer needs each ordering as its own
skeleton). The heuristic counts the picks and places still needed for unmet goal atoms, which
is admissible, so skeletons come out in order of length; ties keep a fixed order (the scene's
object order), so the output is deterministic.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from datafarm.errors import ConfigError, InputError
from datafarm.tasks.objects import Banana, ObjectKind, PlushToy, RoundContainer, Tray, get_kind
from datafarm.tasks.scenes import TASKS, SceneSpec

TABLE = "table"

Atom = tuple[str, ...]  # e.g. ("On", "banana", "wooden_tray"), ("Holding", "banana"), ("HandEmpty",)


@dataclass(frozen=True, order=True)
class Action:
    """One symbolic action: `pick(obj)` or `place(obj, region)` (region is None for a pick)."""

    name: Literal["pick", "place"]
    obj: str
    region: str | None = None

    def __post_init__(self) -> None:
        if self.name not in ("pick", "place"):
            raise InputError(f"Action.name must be 'pick' or 'place', got {self.name!r}")
        if (self.region is None) != (self.name == "pick"):
            raise InputError(f"Action {self.name}({self.obj}): a place needs a region, a pick has none")

    def __str__(self) -> str:
        return f"pick({self.obj})" if self.name == "pick" else f"place({self.obj}, {self.region})"


Skeleton = tuple[Action, ...]


@dataclass(frozen=True)
class State:
    """A symbolic state: what rests on what, and what the gripper holds (None: HandEmpty)."""

    on: frozenset[tuple[str, str]]  # (obj, region) pairs
    holding: str | None = None

    def region_of(self, obj: str) -> str | None:
        """The region `obj` rests on, or None when it is held."""
        return next((r for o, r in self.on if o == obj), None)


@dataclass(frozen=True)
class TaskGoal:
    """A conjunction of On(obj, region) atoms (and HandEmpty)."""

    on: tuple[tuple[str, str], ...]

    def __post_init__(self) -> None:
        objs = [o for o, _ in self.on]
        if len(set(objs)) != len(objs):
            raise InputError(f"TaskGoal: an object appears in more than one On atom: {self.on}")

    def region_for(self, obj: str) -> str | None:
        """The goal region of `obj`, or None when the goal says nothing about it."""
        return dict(self.on).get(obj)

    def satisfied(self, state: State) -> bool:
        return state.holding is None and all(atom in state.on for atom in self.on)


@dataclass(frozen=True)
class Problem:
    """A symbolic planning problem built from a scene (`problem_from_scene`).

    objects: every object name in scene order; kinds: object name -> catalog kind name;
    movable: the objects that may be picked; regions: container names + TABLE;
    poses: object name -> T_world_obj (4, 4) of the initial scene (for the continuous layer);
    obstructs: (obj, region) pairs, see the module docstring.
    """

    task: str
    objects: tuple[str, ...]
    kinds: Mapping[str, str]
    movable: tuple[str, ...]
    regions: tuple[str, ...]
    initial: State
    goal: TaskGoal
    obstructs: frozenset[tuple[str, str]]
    poses: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        known = set(self.objects)
        for obj, region in (*self.initial.on, *self.goal.on):
            if obj not in known:
                raise InputError(f"Problem {self.task}: unknown object {obj!r} in an On atom")
            if region not in self.regions:
                raise InputError(f"Problem {self.task}: unknown region {region!r} in On({obj}, {region})")
        for obj, _ in self.goal.on:
            if obj not in self.movable:
                raise InputError(f"Problem {self.task}: the goal moves {obj!r}, which is not movable")

    def kind(self, obj: str) -> ObjectKind:
        """The catalog kind of object `obj`."""
        return get_kind(self.kinds[obj])


def is_container(kind: ObjectKind) -> bool:
    return isinstance(kind, (RoundContainer, Tray))


def goal_for_task(task: str, kinds: Mapping[str, ObjectKind]) -> TaskGoal:
    """The goal of `task` for objects `kinds` (name -> kind), from the task definition."""
    toys = [n for n, k in kinds.items() if isinstance(k, PlushToy)]
    fruit = [n for n, k in kinds.items() if isinstance(k, Banana)]
    if task == "plate":
        return TaskGoal(tuple((t, _only(kinds, "plate", task)) for t in toys))
    if task == "tray":
        tray = _only(kinds, "wooden_tray", task)
        return TaskGoal(tuple((f, TABLE) for f in fruit) + tuple((t, tray) for t in toys))
    if task == "sort":
        blue, green = _only(kinds, "blue_bowl", task), _only(kinds, "green_bowl", task)
        return TaskGoal(tuple((t, blue) for t in toys) + tuple((f, green) for f in fruit))
    raise InputError(f"unknown task {task!r}; choose one of {list(TASKS)}")


def _only(kinds: Mapping[str, ObjectKind], kind_name: str, task: str) -> str:
    """The one object of catalog kind `kind_name`; InputError if there is none or several."""
    names = [n for n, k in kinds.items() if k.name == kind_name]
    if len(names) != 1:
        raise InputError(f"task {task!r} needs exactly one {kind_name!r}, the scene has {len(names)}")
    return names[0]


def pose_matrix(pos: tuple[float, ...], quat: tuple[float, ...]) -> np.ndarray:
    """T (4, 4) from a position (3,) and a w-x-y-z quaternion (4,)."""
    w, x, y, z = quat
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, pos
    return T


def problem_from_scene(scene: SceneSpec) -> Problem:
    """The symbolic problem of `scene`: objects, regions, initial On atoms, goal, obstructions."""
    kinds = {p.name: get_kind(p.kind) for p in scene.objects}
    containers = tuple(n for n, k in kinds.items() if is_container(k))
    movable = tuple(n for n, k in kinds.items() if not is_container(k))
    supports = dict(scene.supports)
    on = frozenset((n, supports[n] if supports[n] in containers else TABLE) for n in movable)
    goal = goal_for_task(scene.task, kinds)
    obstructs = frozenset((o, r) for o, r in on if r != TABLE and goal.region_for(o) not in (None, r))
    return Problem(
        task=scene.task,
        objects=tuple(kinds),
        kinds={n: k.name for n, k in kinds.items()},
        movable=movable,
        regions=(*containers, TABLE),
        initial=State(on),
        goal=goal,
        obstructs=obstructs,
        poses={p.name: pose_matrix(p.pos, p.quat) for p in scene.objects},
    )


# --- predicates and operators -------------------------------------------------------------


def is_clear(problem: Problem, state: State, region: str) -> bool:
    """Clear(region): no object that obstructs `region` rests on it (the table is always clear)."""
    return region == TABLE or not any((o, region) in problem.obstructs for o, r in state.on if r == region)


def atoms(problem: Problem, state: State) -> frozenset[Atom]:
    """Every true atom of `state`: On, Holding / HandEmpty, and the derived Clear."""
    out: set[Atom] = {("On", o, r) for o, r in state.on}
    out.add(("HandEmpty",) if state.holding is None else ("Holding", state.holding))
    out.update(("Clear", r) for r in problem.regions if is_clear(problem, state, r))
    return frozenset(out)


def preconditions_hold(problem: Problem, state: State, action: Action) -> bool:
    """Whether `action` is applicable in `state`."""
    if action.name == "pick":
        return (
            state.holding is None
            and action.obj in problem.movable
            and state.region_of(action.obj) is not None
        )
    assert action.region is not None
    return (
        state.holding == action.obj
        and action.region in problem.regions
        and is_clear(problem, state, action.region)
    )


def apply_action(problem: Problem, state: State, action: Action) -> State:
    """The successor of `state` under `action`; InputError if its preconditions do not hold."""
    if not preconditions_hold(problem, state, action):
        raise InputError(f"{action} is not applicable in state {sorted(atoms(problem, state))}")
    if action.name == "pick":
        return State(frozenset(a for a in state.on if a[0] != action.obj), action.obj)
    assert action.region is not None
    return State(state.on | {(action.obj, action.region)}, None)


def applicable_actions(problem: Problem, state: State) -> list[Action]:
    """All applicable actions, in a fixed order (scene object order, then region order)."""
    if state.holding is None:
        acts = [Action("pick", o) for o in problem.movable]
    else:
        acts = [Action("place", state.holding, r) for r in problem.regions]
    return [a for a in acts if preconditions_hold(problem, state, a)]


def remaining_cost(problem: Problem, state: State) -> int:
    """Admissible lower bound on the actions left: 2 per unmet goal atom (1 if already held).

    Holding an object the goal does not mention costs one more place (the hand must be empty).
    """
    cost = 0
    for obj, region in problem.goal.on:
        if (obj, region) not in state.on:
            cost += 1 if state.holding == obj else 2
    if state.holding is not None and problem.goal.region_for(state.holding) is None:
        cost += 1
    return cost


def validate_skeleton(problem: Problem, skeleton: Skeleton) -> State:
    """Apply `skeleton` from the initial state; the final state, InputError if a step fails."""
    state = problem.initial
    for i, action in enumerate(skeleton):
        if not preconditions_hold(problem, state, action):
            raise InputError(f"skeleton step {i}: {action} is not applicable")
        state = apply_action(problem, state, action)
    return state


# --- skeleton search ----------------------------------------------------------------------


@dataclass(frozen=True)
class SearchConfig:
    """Limits of the skeleton search.

    max_length: longest skeleton (actions); max_skeletons: how many to return;
    max_moves_per_object: how often one object may be picked (1 forbids pointless detours;
    raise it to allow parking an object and moving it again); max_expansions: node budget.
    """

    max_length: int = 12
    max_skeletons: int = 24
    max_moves_per_object: int = 1
    max_expansions: int = 200_000

    def __post_init__(self) -> None:
        for name in ("max_length", "max_skeletons", "max_moves_per_object", "max_expansions"):
            if getattr(self, name) < 1:
                raise ConfigError(f"SearchConfig.{name} must be >= 1, got {getattr(self, name)}")


def skeletons(problem: Problem, config: SearchConfig | None = None) -> Iterator[Skeleton]:
    """Goal-reaching skeletons of `problem`, shortest first (A* over action sequences).

    Yields at most `config.max_skeletons`; stops early when the node budget is spent.
    """
    cfg = config or SearchConfig()
    tie = itertools.count()
    # Queue entries: (f = g + h, tie-break, node); f orders by length, the counter keeps ties FIFO.
    queue: list[tuple[int, int, _Node]] = [
        (remaining_cost(problem, problem.initial), next(tie), _Node(problem.initial))
    ]
    found = expanded = 0
    while queue and found < cfg.max_skeletons and expanded < cfg.max_expansions:
        node = heapq.heappop(queue)[2]
        if problem.goal.satisfied(node.state):
            found += 1
            yield node.skeleton
            continue
        expanded += 1
        for action in _successors(problem, node, cfg):
            child = _child(problem, node, action)
            f = len(child.skeleton) + remaining_cost(problem, child.state)
            if f <= cfg.max_length:
                heapq.heappush(queue, (f, next(tie), child))


@dataclass(frozen=True)
class _Node:
    """A search node: the state after `skeleton`, picks per object so far, and where the held
    object was picked from (placing it straight back is a no-op and is pruned)."""

    state: State
    skeleton: Skeleton = ()
    moves: tuple[tuple[str, int], ...] = ()
    picked_from: str | None = None


def _child(problem: Problem, node: _Node, action: Action) -> _Node:
    counts = dict(node.moves)
    picked_from = None
    if action.name == "pick":
        counts[action.obj] = counts.get(action.obj, 0) + 1
        picked_from = node.state.region_of(action.obj)
    state = apply_action(problem, node.state, action)
    return _Node(state, (*node.skeleton, action), tuple(sorted(counts.items())), picked_from)


def _successors(problem: Problem, node: _Node, cfg: SearchConfig) -> list[Action]:
    """Applicable actions, minus picks of objects out of moves and places back where it came from."""
    moves = dict(node.moves)
    return [
        a
        for a in applicable_actions(problem, node.state)
        if (a.name == "place" and a.region != node.picked_from)
        or (a.name == "pick" and moves.get(a.obj, 0) < cfg.max_moves_per_object)
    ]


def plan_skeletons(problem: Problem, config: SearchConfig | None = None) -> list[Skeleton]:
    """`skeletons` as a list (shortest first)."""
    return list(skeletons(problem, config))


def place_actions(skeleton: Skeleton) -> list[tuple[int, Action]]:
    """The place actions of `skeleton` with their step index."""
    return [(i, a) for i, a in enumerate(skeleton) if a.name == "place"]


def format_skeleton(skeleton: Skeleton) -> str:
    """A skeleton as one line, e.g. 'pick(banana) -> place(banana, table)'."""
    return " -> ".join(str(a) for a in skeleton)
