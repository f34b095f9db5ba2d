"""Simplified visual meshes of the robot for the station's cameras.

On the CPU rasteriser (Mesa llvmpipe behind EGL) a frame's cost is mostly vertex work: the
Panda and 2F-85 visual meshes hold 406k vertices in 192k faces, and hiding them (MuJoCo's geom
group 2) cut the three-camera frame from 35 to 12 ms (`bench/bench_render.py` measures both).
llvmpipe spreads only rasterisation over its threads, not vertex processing, so one thread
(LP_NUM_THREADS=1) renders as fast as two here: the vertex count is the lever.

`cluster_mesh` is vertex clustering (Rossignac and Borrel, "Multi-resolution 3D approximations
for rendering complex scenes", 1993): vertices are snapped to a grid of `cell` metres, each
cell keeps one of its own vertices (the one nearest the cell's mean), and faces that collapse
are dropped. Kept vertices are original vertices, so the simplified surface sits on the
original one to within a cell. Only the visual geoms (group 2) are retargeted to the
simplified meshes; the collision geoms keep the meshes they had, so the physics is unchanged.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from datafarm.errors import InputError
from datafarm.robot.model import mj_model

VISUAL_GROUP = 2  # menagerie's visual geoms: group 2, contype 0, conaffinity 0
# Grid cell of the simplified robot meshes, metres. At 180 x 320 a pixel spans about 5 mm on the
# arm from the exterior cameras (0.75 m, 68 deg) and about 1 mm on the fingers from the wrist
# camera; see `bench/bench_render.py` for the image difference each setting costs.
VISUAL_CELL_M = 0.006
# The 2F-85's finger linkage fills the bottom of the wrist camera's image from a few cm away:
# those meshes get a finer cell.
WRIST_VIEW_MESHES = frozenset({"driver", "coupler", "follower", "spring_link", "pad", "silicone_pad"})
WRIST_VIEW_CELL_M = 0.001
MIN_FACES = 200  # meshes smaller than this are kept as they are
SUFFIX = "_vis"


def cluster_mesh(vert: np.ndarray, face: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: vert (n, 3), face (k, 3) int -> (vert (n', 3), face (k', 3)).

    Every output vertex is one of the input vertices; faces keep their orientation; faces
    that lose a corner, and repeats of a face, are dropped.
    """
    if vert.ndim != 2 or vert.shape[1] != 3 or face.ndim != 2 or face.shape[1] != 3:
        raise InputError(f"cluster_mesh: want vert (n, 3) and face (k, 3), got {vert.shape}, {face.shape}")
    if not cell > 0.0:
        raise InputError(f"cluster_mesh: cell must be > 0, got {cell}")
    keys = np.floor(vert / cell).astype(np.int64)  # (n, 3)
    _, cluster = np.unique(keys, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)  # (n,)
    count = np.bincount(cluster).astype(float)
    mean = np.stack([np.bincount(cluster, vert[:, i]) for i in range(3)], axis=1) / count[:, None]
    dist = np.linalg.norm(vert - mean[cluster], axis=1)
    order = np.lexsort((dist, cluster))  # by cluster, nearest to the mean first
    first = np.ones(len(order), dtype=bool)
    first[1:] = cluster[order[1:]] != cluster[order[:-1]]
    rep = np.empty(count.size, dtype=np.int64)
    rep[cluster[order[first]]] = order[first]  # cluster -> its kept vertex
    f = rep[cluster[face]]  # (k, 3)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(keep)]
    used, f_new = np.unique(f, return_inverse=True)
    return vert[used], f_new.reshape(-1, 3).astype(np.int32)


def _file_frame(model: mujoco.MjModel, mesh: int) -> np.ndarray:
    """Compiled vertices of `mesh` (n, 3) back in the frame of its file (scaled): MuJoCo moved
    them to the mesh's inertial frame, v_c = R(mesh_quat)^T (v_file - mesh_pos)."""
    adr, n = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.mesh_quat[mesh])
    return model.mesh_vert[adr : adr + n] @ R.reshape(3, 3).T + model.mesh_pos[mesh]


@functools.lru_cache(maxsize=4)
def simplified_meshes(cell: float = VISUAL_CELL_M) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Robot mesh name -> simplified (vert (n, 3) in its file's frame, face (k, 3)), for every
    mesh of a visual geom with at least MIN_FACES faces. Computed once per process."""
    m = mj_model()
    is_visual = (m.geom_type == mujoco.mjtGeom.mjGEOM_MESH) & (m.geom_group == VISUAL_GROUP)  # (ngeom,)
    visual = {int(i) for i in m.geom_dataid[is_visual]}
    out = {}
    for i in sorted(visual):
        if m.mesh_facenum[i] < MIN_FACES:
            continue
        fa, k = m.mesh_faceadr[i], m.mesh_facenum[i]
        name = m.mesh(i).name
        c = min(cell, WRIST_VIEW_CELL_M) if name in WRIST_VIEW_MESHES else cell
        vert, face = cluster_mesh(_file_frame(m, i), m.mesh_face[fa : fa + k], c)
        if len(vert) >= 4 and len(face) >= 4:  # MuJoCo needs 4 vertices; else keep the original
            out[name] = (vert, face)
    return out


@functools.lru_cache(maxsize=1)
def _shipped_inertials() -> dict[str, tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """Robot body name -> compiled (mass, ipos (3,), iquat (4,), inertia (3,)) as shipped."""
    m = mj_model()
    return {
        m.body(b).name: (float(m.body_mass[b]), m.body_ipos[b].copy(), m.body_iquat[b].copy(),
                         m.body_inertia[b].copy())
        for b in range(1, m.nbody)
    }  # fmt: skip


def _pin_inertial(body: mujoco.MjsBody) -> None:
    """Give `body` the inertial MuJoCo computed from its shipped geoms (visual ones included:
    base_mount and the silicone pads declare none), so that new visual meshes leave it alone."""
    if body.explicitinertial:
        return
    mass, ipos, iquat, inertia = _shipped_inertials()[body.name]
    body.explicitinertial = True
    body.mass, body.ipos, body.iquat, body.inertia = mass, ipos, iquat, inertia


def use_simplified_meshes(spec: mujoco.MjSpec, cell: float = VISUAL_CELL_M) -> None:
    """Point the robot's visual geoms in `spec` at simplified copies of their meshes (added as
    `<name>_vis`); collision geoms keep their meshes, and a mesh no geom uses any more is removed."""
    meshes = simplified_meshes(cell)
    added: set[str] = set()
    for geom in spec.geoms:
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH or geom.group != VISUAL_GROUP:
            continue
        name = geom.meshname
        if name not in meshes:
            continue
        if name not in added:
            vert, face = meshes[name]
            spec.add_mesh(
                name=name + SUFFIX,
                uservert=vert.reshape(-1).tolist(),
                userface=face.reshape(-1).tolist(),
                inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL,
            )
            added.add(name)
        _pin_inertial(spec.body(geom.parent.name))
        geom.meshname = name + SUFFIX
    in_use = {g.meshname for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH}
    for mesh in list(spec.meshes):
        if mesh.name in added and mesh.name not in in_use:
            spec.delete(mesh)  # only the visual geoms used it: not parsed, not uploaded to OpenGL
