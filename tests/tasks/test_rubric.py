"""The subgoal rubrics on hand-built simulation states.

States are built in a real station: objects are put where a test wants them (on the table, on
the plate, in a bowl, on the tray), MuJoCo settles them for a moment with the arm parked at
HOME, and the recorder captures the frame (contacts, poses, speeds) exactly as it does during
execution. Holding and lifting need the gripper, so those frames are edited in the trace itself
(the real grasp is tested in tests/sim/test_execute.py).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from datafarm.errors import InputError
from datafarm.robot import HOME
from datafarm.sim.control import Controller
from datafarm.sim.recorder import Recorder, RecorderConfig
from datafarm.sim.station import Station
from datafarm.tasks.objects import ObjectPlacement, get_kind
from datafarm.tasks.rubric import SUBGOALS, RolloutTrace, RubricConfig, resting_in, score
from datafarm.tasks.scenes import TASK_OBJECTS

# Initial layouts, (x, y, yaw) on the table; in the tray task the banana starts in the tray.
LAYOUT: dict[str, dict[str, tuple[float, float, float]]] = {
    "plate": {
        "plate": (0.50, -0.15, 0.0),
        "blue_elephant": (0.45, 0.20, 0.3),
        "brown_plush": (0.62, 0.22, -0.4),
        "pink_plush": (0.72, -0.05, 1.0),
    },
    "tray": {
        "wooden_tray": (0.50, -0.10, 0.2),
        "pink_plush": (0.45, 0.25, 0.0),
        "brown_plush": (0.68, 0.22, 0.5),
    },
    "sort": {
        "blue_bowl": (0.45, -0.22, 0.0),
        "green_bowl": (0.50, 0.22, 0.0),
        "banana": (0.70, 0.02, 0.3),
        "blue_elephant": (0.38, 0.02, 0.0),
        "pink_plush": (0.70, -0.25, 1.2),
    },
}
NO_IMAGES = RecorderConfig(images=False)
SETTLE_S = 0.4
# Where to put an object: ("table", x, y, yaw) or (container, dx, dy, yaw) in the container's
# frame, optionally followed by (pitch, drop): tilted by `pitch` about its y axis and let go
# `drop` m above the surface.
Where = tuple[str, float, float, float] | tuple[str, float, float, float, float, float]
# The banana (22 cm tip to tip) is longer than a bowl is wide inside (17 cm): it goes in tilted,
# dropped from above the bowl centre, and comes to rest leaning on the wall.
BANANA_IN_BOWL = (-0.02, -0.015, 0.0, 0.5, 0.08)


def _placements(task: str) -> list[ObjectPlacement]:
    out = []
    for name in TASK_OBJECTS[task]:
        if task == "tray" and name == "banana":
            x, y, yaw = LAYOUT["tray"]["wooden_tray"]
            floor = get_kind("wooden_tray").inside.floor_z  # type: ignore[attr-defined]
            quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            out.append(ObjectPlacement("banana", (x, y, floor), quat))
        else:
            out.append(ObjectPlacement.on_table(name, *LAYOUT[task][name]))
    return out


@pytest.fixture(scope="module")
def stations() -> dict[str, Station]:
    return {task: Station(_placements(task)) for task in LAYOUT}


def _qpos_adr(station: Station, name: str) -> int:
    return int(station.model.joint(f"{name}/free").qposadr[0])


def _put(station: Station, name: str, where: Where, dz: float) -> None:
    """Move `name` to `where`, `dz` (or where's drop) above the support's surface, at rest."""
    support, x, y, yaw = where[:4]
    pitch, dz = (where[4], where[5]) if len(where) == 6 else (0.0, dz)
    z, heading = 0.0, yaw
    if support != "table":
        p = station.data.qpos[_qpos_adr(station, support) : _qpos_adr(station, support) + 7]
        s_yaw = 2.0 * math.atan2(p[6], p[3])
        c, s = math.cos(s_yaw), math.sin(s_yaw)
        x, y = p[0] + c * x - s * y, p[1] + s * x + c * y
        z = p[2] + get_kind(support).inside.floor_z  # type: ignore[attr-defined]
        heading = s_yaw + yaw
    a = _qpos_adr(station, name)
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.array([0.0, pitch, heading]), "XYZ")  # yaw, then pitch about the new y
    station.data.qpos[a : a + 7] = [x, y, z + dz, *quat]
    dof = int(station.model.joint(f"{name}/free").dofadr[0])
    station.data.qvel[dof : dof + 6] = 0.0


def trace_of(station: Station, frames: list[dict[str, Where]], settle: float = SETTLE_S) -> RolloutTrace:
    """One recorded frame per entry of `frames`, starting from the initial scene; each entry moves
    some objects (the others stay where they are), then the scene settles for `settle` s.

    settle = 0: the frame is the placed state itself (objects sunk 0.5 mm into their supports so
    that they touch); used where settling would push touching objects apart.
    """
    station.reset()
    ctl = Controller(station)
    with Recorder(station, config=NO_IMAGES) as rec:
        for k, frame in enumerate(frames):
            for name, where in frame.items():
                _put(station, name, where, 0.001 if settle > 0.0 else -0.0005)
            if settle > 0.0:
                ctl.hold(HOME, settle)
            rec.capture(k / 15.0)
            rec.record_action(np.zeros(8))  # holding still, gripper open
        return rec.finish().trace


def with_lift(trace: RolloutTrace, name: str, rise: float, held: bool = True) -> RolloutTrace:
    """`trace` edited so that `name` is held (or not) and raised by `rise` m in its middle frames."""
    assert trace.num_frames >= 3, "need a first and a last frame around the lift"
    i = trace.index(name)
    mid = slice(1, trace.num_frames - 1)
    hold, low = trace.held.copy(), trace.lowest_z.copy()
    hold[mid, i] = held
    low[mid, i] += rise
    return dataclasses.replace(trace, held=hold, lowest_z=low)


def lifted_all(trace: RolloutTrace, names: tuple[str, ...]) -> RolloutTrace:
    for name in names:
        trace = with_lift(trace, name, 0.05)
    return trace


# ---------------------------------------------------------------------------------------------
# plate


def test_plate_subgoal_names_are_the_papers(stations: dict[str, Station]) -> None:
    tr = trace_of(stations["plate"], [{}])
    result = score("plate", tr)
    assert tuple(result.subgoals) == SUBGOALS["plate"]
    assert len(result.subgoals) == 7 and not any(result.subgoals.values())
    assert result.progress == 0.0 and not result.success


def test_toy_on_plate_vs_next_to_it(stations: dict[str, Station]) -> None:
    st = stations["plate"]
    on = score("plate", trace_of(st, [{}, {"blue_elephant": ("plate", 0.0, 0.0, 0.0)}])).subgoals
    assert on["blue_toy_on_plate"] and not on["brown_toy_on_plate"]
    # Beside the plate, 15 cm from its centre (plate radius 12.5 cm), on the table.
    px, py, _ = LAYOUT["plate"]["plate"]
    beside = {"blue_elephant": ("table", px + 0.19, py, 0.0)}
    assert not score("plate", trace_of(st, [{}, beside])).subgoals["blue_toy_on_plate"]


def test_toy_on_plate_must_be_at_rest_and_released(stations: dict[str, Station]) -> None:
    tr = trace_of(stations["plate"], [{}, {"pink_plush": ("plate", 0.03, 0.0, 0.0)}])
    assert score("plate", tr).subgoals["pink_toy_on_plate"]
    i = tr.index("pink_plush")
    fast = tr.speed.copy()
    fast[-1, i] = 0.3
    assert not score("plate", dataclasses.replace(tr, speed=fast)).subgoals["pink_toy_on_plate"]
    held = tr.held.copy()
    held[-1, i] = True
    assert not score("plate", dataclasses.replace(tr, held=held)).subgoals["pink_toy_on_plate"]


def test_items_spaced(stations: dict[str, Station]) -> None:
    st = stations["plate"]
    apart = {"blue_elephant": ("plate", 0.0, 0.06, 0.0), "pink_plush": ("plate", 0.0, -0.06, 0.0)}
    r_apart = score("plate", trace_of(st, [{}, apart])).subgoals
    assert r_apart["blue_toy_on_plate"] and r_apart["pink_toy_on_plate"] and r_apart["items_spaced"]
    # The two toys side by side, body to body (bodies are 6 cm wide): they touch.
    touching = {"blue_elephant": ("plate", 0.0, 0.029, 0.0), "pink_plush": ("plate", 0.0, -0.029, 0.0)}
    tr = trace_of(st, [{}, touching], settle=0.0)
    r_touch = score("plate", tr).subgoals
    assert r_touch["blue_toy_on_plate"] and r_touch["pink_toy_on_plate"]
    assert tr.touching[-1, tr.index("blue_elephant"), tr.index("pink_plush")]
    assert not r_touch["items_spaced"]
    # A single toy on the plate is not enough.
    one = score("plate", trace_of(st, [{}, {"brown_plush": ("plate", 0.0, 0.0, 0.0)}])).subgoals
    assert one["brown_toy_on_plate"] and not one["items_spaced"]


def test_lifted_needs_a_held_rise_over_2cm(stations: dict[str, Station]) -> None:
    tr = trace_of(stations["plate"], [{}, {}, {}])
    assert score("plate", with_lift(tr, "brown_plush", 0.03)).subgoals["brown_toy_lifted"]
    assert not score("plate", with_lift(tr, "brown_plush", 0.015)).subgoals["brown_toy_lifted"]
    # Knocked up into the air without the gripper holding it: not "lifted".
    assert not score("plate", with_lift(tr, "brown_plush", 0.05, held=False)).subgoals["brown_toy_lifted"]
    # The threshold is configurable.
    loose = RubricConfig(lift_height=0.01)
    assert score("plate", with_lift(tr, "brown_plush", 0.015), loose).subgoals["brown_toy_lifted"]


def test_plate_success_and_progress(stations: dict[str, Station]) -> None:
    placed = {
        "blue_elephant": ("plate", 0.06, 0.04, 0.0),
        "brown_plush": ("plate", -0.06, 0.05, 0.0),
        "pink_plush": ("plate", 0.0, -0.07, 0.0),
    }
    tr = trace_of(stations["plate"], [{}, {}, placed])
    toys = ("blue_elephant", "brown_plush", "pink_plush")
    full = score("plate", lifted_all(tr, toys))
    assert full.success and full.progress == 1.0, full.failed()
    partial = score("plate", tr)  # placed but never lifted: 4 of 7
    assert partial.progress == pytest.approx(4 / 7) and not partial.success
    assert set(partial.failed()) == {"blue_toy_lifted", "brown_toy_lifted", "pink_toy_lifted"}


# ---------------------------------------------------------------------------------------------
# tray

BANANA_OFF = {"banana": ("table", 0.40, -0.35, 0.0)}


def test_banana_off_tray(stations: dict[str, Station]) -> None:
    st = stations["tray"]
    start = trace_of(st, [{}])
    assert start.touching[0, start.index("banana"), start.index("wooden_tray")], "banana starts in the tray"
    assert not score("tray", start).subgoals["banana_off_tray"]
    off = trace_of(st, [{}, BANANA_OFF])
    assert score("tray", off).subgoals["banana_off_tray"]
    # Still in the gripper at the end: not released.
    held = off.held.copy()
    held[-1, off.index("banana")] = True
    assert not score("tray", dataclasses.replace(off, held=held)).subgoals["banana_off_tray"]
    # Put back into the tray at the end.
    back = trace_of(st, [{}, BANANA_OFF, {"banana": ("wooden_tray", 0.0, 0.03, 0.0)}])
    assert not score("tray", back).subgoals["banana_off_tray"]


def test_toy_on_tray_vs_beside_it(stations: dict[str, Station]) -> None:
    st = stations["tray"]
    on = score(
        "tray", trace_of(st, [{}, BANANA_OFF, {"pink_plush": ("wooden_tray", 0.0, 0.0, 0.0)}])
    ).subgoals
    assert on["pink_toy_on_tray"] and not on["brown_toy_on_tray"]
    x, y, _ = LAYOUT["tray"]["wooden_tray"]
    beside = {"pink_plush": ("table", x, y + 0.20, 0.0)}  # the tray is 24 cm wide
    assert not score("tray", trace_of(st, [{}, BANANA_OFF, beside])).subgoals["pink_toy_on_tray"]


def test_tray_cleared_first_depends_on_order(stations: dict[str, Station]) -> None:
    st = stations["tray"]
    pink_on = {"pink_plush": ("wooden_tray", 0.08, 0.0, 0.0)}
    brown_on = {"brown_plush": ("wooden_tray", -0.08, 0.0, 0.0)}
    good = trace_of(st, [{}, BANANA_OFF, pink_on, brown_on])
    r_good = score("tray", good).subgoals
    assert r_good["tray_cleared_first"] and r_good["banana_off_tray"]
    assert r_good["pink_toy_on_tray"] and r_good["brown_toy_on_tray"]
    # The first toy goes onto the tray while the banana is still on it; the final state is the same.
    bad = trace_of(st, [{}, pink_on, BANANA_OFF, brown_on])
    r_bad = score("tray", bad).subgoals
    assert r_bad["banana_off_tray"] and r_bad["pink_toy_on_tray"] and r_bad["brown_toy_on_tray"]
    assert not r_bad["tray_cleared_first"]
    # Banana cleared but no toy ever placed.
    assert not score("tray", trace_of(st, [{}, BANANA_OFF])).subgoals["tray_cleared_first"]


def test_tray_success(stations: dict[str, Station]) -> None:
    st = stations["tray"]
    tr = trace_of(
        st,
        [
            {},
            BANANA_OFF,
            {"pink_plush": ("wooden_tray", 0.08, 0.0, 0.0)},
            {"brown_plush": ("wooden_tray", -0.08, 0.0, 0.0)},
        ],
    )
    full = score("tray", lifted_all(tr, ("banana", "pink_plush", "brown_plush")))
    assert full.success, full.failed()
    assert not score("tray", lifted_all(tr, ("pink_plush", "brown_plush"))).subgoals["banana_lifted"]


# ---------------------------------------------------------------------------------------------
# sort


def test_items_in_their_bowls(stations: dict[str, Station]) -> None:
    st = stations["sort"]
    right = {
        "blue_elephant": ("blue_bowl", 0.0, 0.035, 0.0),
        "pink_plush": ("blue_bowl", 0.0, -0.035, 0.0),
        "banana": ("green_bowl", *BANANA_IN_BOWL),
    }
    tr = trace_of(st, [{}, {}, right], settle=1.0)
    r = score("sort", tr).subgoals
    assert r["blue_toy_in_bowl"] and r["pink_toy_in_bowl"] and r["banana_in_bowl"] and r["sort_clean"]
    full = score("sort", lifted_all(tr, ("blue_elephant", "pink_plush", "banana")))
    assert full.success, full.failed()
    # Each in the wrong bowl.
    wrong = {"blue_elephant": ("green_bowl", 0.0, 0.0, 0.0), "banana": ("blue_bowl", *BANANA_IN_BOWL)}
    r_wrong = score("sort", trace_of(st, [{}, wrong], settle=1.0)).subgoals
    assert not r_wrong["blue_toy_in_bowl"] and not r_wrong["banana_in_bowl"]


def test_sort_clean(stations: dict[str, Station]) -> None:
    st = stations["sort"]
    # A toy and the banana together in the toy bowl: not clean, although the toy is right.
    beside_toy = ("blue_bowl", -0.02, -0.03, 0.0, 0.5, 0.08)
    mixed = [{}, {"blue_elephant": ("blue_bowl", 0.0, 0.045, 0.0)}, {"banana": beside_toy}]
    tr = trace_of(st, mixed, settle=1.0)
    r_mixed = score("sort", tr).subgoals
    assert r_mixed["blue_toy_in_bowl"] and not r_mixed["sort_clean"]
    assert resting_in(tr, "banana", "blue_bowl", RubricConfig())[-1]
    # Only one object placed: not enough.
    one = score("sort", trace_of(st, [{}, {"pink_plush": ("blue_bowl", 0.0, 0.0, 0.0)}])).subgoals
    assert one["pink_toy_in_bowl"] and not one["sort_clean"]
    # Two objects, each alone in a bowl (even the wrong ones): clean.
    swapped = {"pink_plush": ("green_bowl", 0.0, 0.0, 0.0), "banana": ("blue_bowl", *BANANA_IN_BOWL)}
    r_swapped = score("sort", trace_of(st, [{}, swapped], settle=1.0)).subgoals
    assert r_swapped["sort_clean"] and not r_swapped["pink_toy_in_bowl"]


# ---------------------------------------------------------------------------------------------
# inputs


def test_bad_inputs(stations: dict[str, Station]) -> None:
    tr = trace_of(stations["plate"], [{}])
    with pytest.raises(InputError, match="unknown task"):
        score("fold", tr)
    with pytest.raises(InputError, match="no object 'wooden_tray'"):
        score("tray", tr)
    with pytest.raises(InputError, match="held"):
        dataclasses.replace(tr, held=np.zeros((2, 4), dtype=bool))
