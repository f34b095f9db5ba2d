"""Exact signed distances of the scene primitives, on hand-computed cases, and their gradients."""

from __future__ import annotations

import math

import pytest
import torch

from datafarm.errors import InputError
from datafarm.planning.geometry import (
    Kind,
    make_primitives,
    point_distances,
    sphere_distances,
    table_halfspace,
)


def _pose(yaw: float, p: tuple[float, float, float]) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]])
    T[:3, 3] = torch.tensor(p)
    return T


SCENE = make_primitives(
    boxes=[(_pose(math.pi / 2, (1.0, 0.0, 0.0)), torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))],
    cylinders=[(_pose(0.0, (0.0, 1.0, 0.0)), 0.1, 0.2)],
    spheres=[(torch.tensor([0.0, 0.0, 1.0]), 0.5)],
    capsules=[(torch.tensor([0.0, -1.0, 0.0]), torch.tensor([0.0, -1.0, 0.4], dtype=torch.float64), 0.05)],
    halfspaces=[table_halfspace(0.0)],
)


@pytest.mark.parametrize(
    ("point", "column", "expected"),
    [
        # box turned 90 deg about z: its local x (0.1) runs along world y, local y (0.2) along world x
        ((1.5, 0.0, 0.0), 0, 0.3),
        ((1.0, 0.4, 0.0), 0, 0.3),
        ((1.0, 0.0, 0.0), 0, -0.1),  # centre: depth to the nearest face
        ((1.5, 0.4, 0.6), 0, math.sqrt(0.3**2 + 0.3**2 + 0.3**2)),  # nearest to a corner
        ((0.3, 1.0, 0.0), 1, 0.2),  # cylinder: radial
        ((0.0, 1.0, 0.5), 1, 0.3),  # axial
        ((0.4, 1.0, 0.6), 1, math.hypot(0.3, 0.4)),  # rim
        ((0.0, 1.0, 0.15), 1, -0.05),  # inside, nearer the cap than the side
        ((0.0, 0.0, 0.0), 2, 0.5),
        ((0.0, 0.0, 1.25), 2, -0.25),
        ((0.3, -1.0, 0.2), 3, 0.25),  # capsule: beside the segment
        ((0.0, -1.0, 0.7), 3, 0.25),  # beyond the end cap
        ((0.0, 0.0, 0.3), 4, 0.3),  # table
        ((0.0, 0.0, -0.2), 4, -0.2),
    ],
)
def test_exact_values(point: tuple[float, float, float], column: int, expected: float) -> None:
    d = point_distances(torch.tensor([point], dtype=torch.float64), SCENE)
    assert d.shape == (1, 5)
    assert d[0, column].item() == pytest.approx(expected, abs=1e-12)


def test_kinds_and_sphere_distances() -> None:
    assert SCENE.kinds.tolist() == [Kind.BOX, Kind.CYLINDER, Kind.SPHERE, Kind.CAPSULE, Kind.HALFSPACE]
    centers = torch.tensor([[[0.0, 0.0, 0.3], [1.5, 0.0, 0.0]]], dtype=torch.float64).expand(4, 2, 3)
    d = sphere_distances(centers, torch.tensor([0.1, 0.2], dtype=torch.float64), SCENE)
    assert d.shape == (4, 2, 5)
    assert d[0, 0, 4].item() == pytest.approx(0.2) and d[0, 1, 0].item() == pytest.approx(0.1)


def test_batched_scenes_broadcast() -> None:
    """One scene per batch entry: a sphere whose centre moves with the batch index."""
    n = 3
    z = torch.arange(n, dtype=torch.float64)
    scenes = make_primitives(spheres=[(torch.zeros(3), 0.5)])
    scenes = type(scenes)(
        **{
            **scenes.__dict__,
            "sphere_center": torch.stack([torch.zeros(n), torch.zeros(n), z], -1)[:, None],
            "sphere_radius": torch.full((n, 1), 0.5, dtype=torch.float64),
        }
    )
    d = point_distances(torch.zeros(n, 1, 3, dtype=torch.float64), scenes)
    assert torch.allclose(d[:, 0, 0], z - 0.5)


def test_gradcheck_every_type() -> None:
    gen = torch.Generator().manual_seed(0)
    points = (torch.rand(12, 3, generator=gen, dtype=torch.float64) * 2.4 - 1.2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: point_distances(p, SCENE), (points,))


def test_gradient_is_the_outward_normal() -> None:
    p = torch.tensor([[1.0, 0.5, 0.1]], dtype=torch.float64, requires_grad=True)  # beside the box's +y face
    point_distances(p, SCENE)[0, 0].backward()
    assert p.grad is not None
    assert torch.allclose(p.grad, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))


def test_gradient_finite_at_a_sphere_centre() -> None:
    p = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64, requires_grad=True)
    point_distances(p, SCENE)[0, 2].backward()
    assert p.grad is not None and torch.isfinite(p.grad).all()


def test_bad_input_names_the_entry() -> None:
    with pytest.raises(InputError, match="sphere_radius: entry 1"):
        make_primitives(spheres=[(torch.zeros(3), 0.1), (torch.zeros(3), -0.1)])
    T = torch.eye(4, dtype=torch.float64)
    T[0, 0] = 2.0
    with pytest.raises(InputError, match="box_pose: pose 0"):
        make_primitives(boxes=[(T, torch.ones(3))])
    with pytest.raises(InputError, match="plane_normal"):
        make_primitives(halfspaces=[(torch.tensor([0.0, 0.0, 2.0]), 0.0)])
    with pytest.raises(InputError, match="points"):
        point_distances(torch.zeros(3, 2), SCENE)
