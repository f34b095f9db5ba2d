"""Symbolic layer: predicates, operators, goals from the task definition, skeleton search."""

from __future__ import annotations

import itertools

import pytest

from datafarm.errors import InputError
from datafarm.planning.symbolic import (
    TABLE,
    Action,
    SearchConfig,
    apply_action,
    atoms,
    goal_for_task,
    plan_skeletons,
    problem_from_scene,
    validate_skeleton,
)
from datafarm.tasks.objects import get_kind
from datafarm.tasks.scenes import sample_scene

TOYS_PLATE = ("blue_elephant", "brown_plush", "pink_plush")


def _problem(task: str, seed: int = 0):
    return problem_from_scene(sample_scene(task, seed))


def test_initial_atoms_of_tray_task() -> None:
    p = _problem("tray")
    a = atoms(p, p.initial)
    assert ("On", "banana", "wooden_tray") in a and ("HandEmpty",) in a
    assert ("Clear", "wooden_tray") not in a  # the banana obstructs the tray
    assert ("Clear", TABLE) in a
    assert p.obstructs == frozenset({("banana", "wooden_tray")})


def test_tray_is_obstructed_until_the_banana_leaves() -> None:
    p = _problem("tray")
    holding = apply_action(p, p.initial, Action("pick", "pink_plush"))
    with pytest.raises(InputError, match="not applicable"):
        apply_action(p, holding, Action("place", "pink_plush", "wooden_tray"))
    s = apply_action(p, p.initial, Action("pick", "banana"))
    assert ("Clear", "wooden_tray") in atoms(p, s)  # lifting the banana clears the tray
    s = apply_action(p, s, Action("place", "banana", TABLE))
    s = apply_action(p, s, Action("pick", "pink_plush"))
    s = apply_action(p, s, Action("place", "pink_plush", "wooden_tray"))
    assert ("On", "pink_plush", "wooden_tray") in atoms(p, s)


def test_tray_skeletons_move_the_obstruction_first() -> None:
    p = _problem("tray")
    skels = plan_skeletons(p)
    assert len(skels) == 2  # banana first, then the two toy orders
    for skel in skels:
        assert skel[:2] == (Action("pick", "banana"), Action("place", "banana", TABLE))
        assert p.goal.satisfied(validate_skeleton(p, skel))
    toy_orders = {tuple(a.obj for a in skel if a.name == "place")[1:] for skel in skels}
    assert toy_orders == {("pink_plush", "brown_plush"), ("brown_plush", "pink_plush")}


def test_plate_skeletons_are_all_orderings() -> None:
    p = _problem("plate")
    skels = plan_skeletons(p)
    orders = [tuple(a.obj for a in s if a.name == "place") for s in skels]
    assert sorted(orders) == sorted(itertools.permutations(TOYS_PLATE))
    for skel in skels:
        assert len(skel) == 6 and all(a.region == "plate" for a in skel if a.name == "place")
        assert p.goal.satisfied(validate_skeleton(p, skel))


def test_sort_skeletons_use_the_right_bowls() -> None:
    p = _problem("sort")
    skels = plan_skeletons(p)
    assert len(skels) == 6
    expected = {"blue_elephant": "blue_bowl", "pink_plush": "blue_bowl", "banana": "green_bowl"}
    for skel in skels:
        assert {a.obj: a.region for a in skel if a.name == "place"} == expected


def test_skeletons_come_shortest_first_with_detours_allowed() -> None:
    p = _problem("sort", seed=3)
    skels = plan_skeletons(p, SearchConfig(max_moves_per_object=2, max_length=10, max_skeletons=40))
    lengths = [len(s) for s in skels]
    assert lengths == sorted(lengths) and lengths[0] == 6 and lengths[-1] == 8
    assert len(set(skels)) == len(skels)
    for skel in skels:
        assert p.goal.satisfied(validate_skeleton(p, skel))


def test_goals_by_object_class() -> None:
    kinds = {n: get_kind(n) for n in ("wooden_tray", "banana", "pink_plush")}
    goal = goal_for_task("tray", kinds)
    assert goal.on == (("banana", TABLE), ("pink_plush", "wooden_tray"))
    with pytest.raises(InputError, match="unknown task"):
        goal_for_task("fold", kinds)
    with pytest.raises(InputError, match="exactly one 'plate'"):
        goal_for_task("plate", kinds)


def test_action_validation() -> None:
    with pytest.raises(InputError):
        Action("place", "banana")
    with pytest.raises(InputError):
        Action("pick", "banana", TABLE)
    assert str(Action("place", "banana", TABLE)) == "place(banana, table)"
