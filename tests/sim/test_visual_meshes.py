"""Simplified visual meshes: the clustering itself, the physics left alone, the pictures kept."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from datafarm.errors import InputError
from datafarm.sim.render import CameraRenderer
from datafarm.sim.station import CAMERAS, station_spec
from datafarm.sim.visual_meshes import VISUAL_GROUP, cluster_mesh
from datafarm.tasks.scenes import sample_scene


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit square in the z = 0 plane as n x n vertices, 2 (n-1)^2 faces facing +z."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    vert = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]  # lower-left corners
    i = i.ravel()
    face = np.concatenate([np.stack([i, i + n, i + n + 1], 1), np.stack([i, i + n + 1, i + 1], 1)])
    return vert, face


def _normals(vert: np.ndarray, face: np.ndarray) -> np.ndarray:
    return np.cross(vert[face[:, 1]] - vert[face[:, 0]], vert[face[:, 2]] - vert[face[:, 0]])


def test_cluster_mesh_keeps_original_vertices_and_orientation():
    vert, face = _grid(41)
    v, f = cluster_mesh(vert, face, 0.1)
    assert 4 <= len(v) < len(vert) // 4 and 0 < len(f) < len(face) // 4
    assert cKDTree(vert).query(v)[0].max() == 0.0  # every kept vertex is an input vertex
    n = _normals(v, f)
    assert np.all(n[:, 2] > 0.0)  # no face flipped, none degenerate
    assert len({tuple(sorted(t)) for t in f.tolist()}) == len(f)  # no face repeated


def test_cluster_mesh_fine_cell_is_the_identity():
    vert, face = _grid(6)
    v, f = cluster_mesh(vert, face, 1e-3)
    assert np.array_equal(v[f], vert[face])


def test_cluster_mesh_rejects_bad_input():
    vert, face = _grid(3)
    with pytest.raises(InputError, match="cell"):
        cluster_mesh(vert, face, 0.0)
    with pytest.raises(InputError, match="vert"):
        cluster_mesh(vert[:, :2], face, 0.1)


@pytest.fixture(scope="module")
def models() -> tuple[mujoco.MjModel, mujoco.MjModel]:
    objects = sample_scene("sort", 0).objects
    simple = station_spec(objects).compile()
    shipped = station_spec(objects, simplified_visuals=False).compile()
    return simple, shipped


def test_simplified_station_steps_bit_for_bit_like_the_shipped_one(models):
    runs = []
    for m in models:
        d = mujoco.MjData(m)
        rng = np.random.default_rng(0)
        for _ in range(300):
            d.ctrl[:] = m.actuator_ctrlrange[:, 0] + rng.random(m.nu) * np.ptp(m.actuator_ctrlrange, axis=1)
            mujoco.mj_step(m, d)
        runs.append((d.qpos.copy(), d.qvel.copy(), d.ncon))
    (q1, v1, n1), (q2, v2, n2) = runs
    assert np.array_equal(q1, q2) and np.array_equal(v1, v2) and n1 == n2
    assert models[0].nmeshvert < models[1].nmeshvert / 4


def _visual_world_vertices(m: mujoco.MjModel, d: mujoco.MjData) -> dict[str, np.ndarray]:
    """Geom name (or body:index) -> its mesh's vertices in the world, for the visual mesh geoms."""
    out = {}
    for g in range(m.ngeom):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH or m.geom_group[g] != VISUAL_GROUP:
            continue
        k = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[k] : m.mesh_vertadr[k] + m.mesh_vertnum[k]]  # (n, 3)
        out[f"{g - m.body_geomadr[m.geom_bodyid[g]]}@{m.body(m.geom_bodyid[g]).name}"] = (
            v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        )
    return out


def test_simplified_vertices_sit_on_the_shipped_meshes(models):
    worlds = []
    for m in models:
        d = mujoco.MjData(m)
        d.qpos[:7] = [0.3, -0.4, 0.2, -2.1, 0.1, 1.9, 0.6]
        mujoco.mj_forward(m, d)
        worlds.append(_visual_world_vertices(m, d))
    simple, shipped = worlds
    assert simple.keys() == shipped.keys()
    for name, v in simple.items():
        assert cKDTree(shipped[name]).query(v)[0].max() < 1e-6, name  # mesh_vert is float32


def test_simplified_images_are_close_to_the_shipped_ones(models):
    images = []
    for m in models:
        d = mujoco.MjData(m)
        d.qpos[:7] = [0.3, 0.2, 0.1, -2.0, 0.2, 2.2, 0.5]
        mujoco.mj_forward(m, d)
        with CameraRenderer(m) as r:
            images.append(r.render(d))
    for cam in CAMERAS:
        diff = np.abs(images[0][cam].astype(int) - images[1][cam].astype(int))  # (H, W, 3)
        assert diff.mean() < 2.0, cam
        assert (diff.max(axis=2) > 30).mean() < 0.02, cam
