"""Task scenes: instructions, seeded sampling, non-overlap, workspace bounds, seed split."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datafarm.errors import InputError
from datafarm.tasks.objects import get_kind
from datafarm.tasks.scenes import (
    EVAL_SEED_START,
    INSTRUCTIONS,
    TASK_OBJECTS,
    TASKS,
    WorkspaceConfig,
    convex_overlap,
    evaluation_seeds,
    footprint_polygon,
    generation_seeds,
    is_evaluation_seed,
    sample_scene,
)


def _yaw(quat: tuple[float, float, float, float]) -> float:
    return 2.0 * math.atan2(quat[3], quat[0])


def test_instructions_are_the_papers() -> None:
    assert INSTRUCTIONS == {
        "plate": "Place the toys on the plate with no collisions",
        "tray": "Pack the toys onto the wooden tray",
        "sort": "Sort the fruits into the green bowl and toys into the blue bowl",
    }
    assert sample_scene("sort", 3).instruction == INSTRUCTIONS["sort"]


@pytest.mark.parametrize("task", TASKS)
def test_same_seed_same_scene_and_seeds_differ(task: str) -> None:
    assert sample_scene(task, 11) == sample_scene(task, 11)
    a, b = sample_scene(task, 11), sample_scene(task, 12)
    assert [o.pos for o in a.objects] != [o.pos for o in b.objects]
    assert sorted(o.kind for o in a.objects) == sorted(TASK_OBJECTS[task])


def test_tasks_use_independent_streams() -> None:
    plate = sample_scene("plate", 4).placement("brown_plush").pos
    tray = sample_scene("tray", 4).placement("brown_plush").pos
    assert plate != tray


@pytest.mark.parametrize("task", TASKS)
def test_scenes_inside_workspace_and_not_overlapping(task: str) -> None:
    cfg = WorkspaceConfig()
    centres = []
    for seed in range(60):
        spec = sample_scene(task, seed)
        on_table = [o for o in spec.objects if spec.support_of(o.name) == "table"]
        polys = [footprint_polygon(get_kind(o.kind), np.array(o.pos[:2]), _yaw(o.quat)) for o in on_table]
        for obj, poly in zip(on_table, polys, strict=True):
            assert cfg.x_range[0] <= obj.pos[0] <= cfg.x_range[1]
            assert cfg.y_range[0] <= obj.pos[1] <= cfg.y_range[1]
            assert poly[:, 0].min() >= cfg.table_x[0] - 1e-9 and poly[:, 0].max() <= cfg.table_x[1] + 1e-9
            assert obj.pos[2] == 0.0
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                gap = _min_vertex_gap(polys[i], polys[j])
                assert not convex_overlap(polys[i], polys[j]), (
                    f"seed {seed}: {on_table[i].name} / {on_table[j].name}"
                )
                assert gap > 0.0
        centres.append([o.pos[:2] for o in spec.objects])
    spread = np.asarray(centres).reshape(-1, 2)
    assert spread[:, 0].std() > 0.05 and spread[:, 1].std() > 0.1  # really randomised


def _min_vertex_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest vertex-to-vertex distance of two polygons (a cheap sanity check on spacing)."""
    return float(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1).min())


def test_clearance_between_footprints() -> None:
    """With the default 3 cm clearance, footprints grown by 1.5 cm each still do not overlap."""
    for seed in range(30):
        spec = sample_scene("sort", seed)
        polys = [
            footprint_polygon(get_kind(o.kind), np.array(o.pos[:2]), _yaw(o.quat), inflate=0.0149)
            for o in spec.objects
        ]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                assert not convex_overlap(polys[i], polys[j])


def test_tray_scene_banana_on_tray() -> None:
    tray_kind = get_kind("wooden_tray")
    region = tray_kind.inside  # type: ignore[attr-defined]
    for seed in range(40):
        spec = sample_scene("tray", seed)
        assert spec.support_of("banana") == "wooden_tray"
        assert spec.support_of("pink_plush") == "table" and spec.support_of("brown_plush") == "table"
        tray, banana = spec.placement("wooden_tray"), spec.placement("banana")
        yaw = _yaw(tray.quat)
        c, s = math.cos(yaw), math.sin(yaw)
        d = np.array(banana.pos[:2]) - np.array(tray.pos[:2])
        p_tray = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        poly = footprint_polygon(get_kind("banana"), p_tray, _yaw(banana.quat) - yaw)
        assert region.contains_xy(poly).all(), f"seed {seed}: banana sticks out of the tray"
        assert banana.pos[2] == pytest.approx(region.floor_z)


def test_convex_overlap_cases() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert convex_overlap(square, square + np.array([0.5, 0.5]))
    assert not convex_overlap(square, square + np.array([1.01, 0.0]))
    diamond = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]) * 0.7 + [1.4, 1.4]
    assert not convex_overlap(square, diamond)  # x and y projections overlap; separated diagonally
    assert convex_overlap(square, diamond - [0.1, 0.1])


def test_footprint_polygon_covers_object() -> None:
    """Every primitive's extent in 16 directions lies inside the footprint polygon."""
    for name in TASK_OBJECTS["sort"] + ("plate", "wooden_tray", "brown_plush"):
        kind = get_kind(name)
        poly = footprint_polygon(kind, np.zeros(2), 0.0)
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        offsets = np.einsum("vi,vi->v", normals, poly)
        for prim in kind.primitives():
            for n, off in zip(normals, offsets, strict=True):
                assert prim.support(np.array([n[0], n[1], 0.0])) <= off + 1e-9


def test_seed_split() -> None:
    gen, ev = set(generation_seeds(500)), set(evaluation_seeds(500))
    assert not gen & ev
    assert all(not is_evaluation_seed(s) for s in gen) and all(is_evaluation_seed(s) for s in ev)
    assert min(ev) == EVAL_SEED_START
    with pytest.raises(InputError, match="generation seeds"):
        generation_seeds(10, start=EVAL_SEED_START - 5)


def test_bad_input() -> None:
    with pytest.raises(InputError, match="unknown task 'stack'"):
        sample_scene("stack", 0)
    with pytest.raises(InputError, match="seed"):
        sample_scene("plate", -1)
    with pytest.raises(InputError, match="seed"):
        sample_scene("plate", 1.5)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="x_range"):
        WorkspaceConfig(x_range=(0.7, 0.3))
    with pytest.raises(InputError, match="no object"):
        sample_scene("plate", 0).placement("banana")
