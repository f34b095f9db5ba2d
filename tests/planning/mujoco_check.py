"""MuJoCo ground truth for the collision tests and the sphere benchmark.

Obstacles are placed near random points of the arm's collision geometry, and MuJoCo's own
narrow phase (`mj_geomDistance` between every robot collision geom and the obstacle) says
whether they touch. Shared by tests/planning/test_collision.py and bench/bench_spheres.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from datafarm.planning.geometry import Primitives, make_primitives
from datafarm.robot.limits import LIMITS
from datafarm.robot.model import TABLE_GEOM, arm_qpos_indices, robot_spec
from datafarm.robot.spheres import LINK_BODIES, gripper_postures

OBSTACLE_TYPES = ("box", "cylinder", "sphere")
_MJ_TYPE = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
}


@dataclass
class Station:
    """The robot model with one parked obstacle geom per type, and the ids the checks need."""

    model: mujoco.MjModel
    data: mujoco.MjData
    robot_geoms: np.ndarray  # collision geoms of the robot
    off_table: np.ndarray  # those not on link0 / link1 (the table-mounted links)
    obstacle: dict[str, int]
    table: int
    postures: np.ndarray  # (K, nq) gripper openings from open to closed
    arm: np.ndarray


def make_station(openings: int = 9) -> Station:
    spec = robot_spec()
    for name in OBSTACLE_TYPES:
        spec.worldbody.add_geom(
            name=f"obstacle_{name}", type=_MJ_TYPE[name], size=[0.05, 0.05, 0.05], pos=[5, 5, 5]
        )
    model = spec.compile()
    collide = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    robot = np.array([g for g in range(model.ngeom) if collide[g] and model.geom_bodyid[g] != 0])
    mounted = {model.body("link0").id, model.body("link1").id}
    off_table = np.array([g for g in robot if model.geom_bodyid[g] not in mounted])
    obstacle = {n: model.geom(f"obstacle_{n}").id for n in OBSTACLE_TYPES}
    # The compiler marks these geoms as sharing the world's frame and would then ignore the
    # geom_quat we write per trial; clear the flag so mj_kinematics reads pos and quat.
    model.geom_sameframe[list(obstacle.values())] = 0
    return Station(
        model,
        mujoco.MjData(model),
        robot,
        off_table,
        obstacle,
        model.geom(TABLE_GEOM).id,
        gripper_postures(model, openings),
        arm_qpos_indices(model),
    )


def set_robot(st: Station, q: np.ndarray, opening: int) -> None:
    st.data.qpos[:] = st.postures[opening]
    st.data.qpos[st.arm] = q
    mujoco.mj_kinematics(st.model, st.data)


def min_distance(st: Station, geoms: np.ndarray, other: int, distmax: float = 0.05) -> float:
    """Smallest MuJoCo signed distance between `geoms` and geom `other` (after set_robot)."""
    return min(mujoco.mj_geomDistance(st.model, st.data, int(g), other, distmax, None) for g in geoms)


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(LIMITS.q_min, LIMITS.q_max, size=(n, 7))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    return R.reshape(3, 3)


def _surface_point(st: Station, rng: np.random.Generator) -> np.ndarray:
    """A random vertex of a random robot collision geom, in the world frame."""
    g = int(rng.choice(st.robot_geoms))
    m = st.model
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid] + rng.integers(m.mesh_vertnum[mid])]
    else:
        v = m.geom_size[g] * rng.choice([-1.0, 1.0], size=3)
    return st.data.geom_xpos[g] + st.data.geom_xmat[g].reshape(3, 3) @ v


def place_obstacle(
    st: Station, kind: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Put the `kind` obstacle next to a random surface point of the robot (after set_robot).

    Its surface ends up about -1..+6 cm from that point along a random direction. Returns
    (R (3, 3), p (3,), size (3,) as MuJoCo reads it: box half-extents, cylinder (r, h), sphere (r)).
    """
    p = _surface_point(st, rng)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    R = _random_rotation(rng)
    size = rng.uniform(0.02, 0.08, size=3)
    local = np.abs(R.T @ u)
    extent = {
        "box": local @ size,
        "sphere": size[0],
        "cylinder": local[2] * size[1] + np.sqrt(max(0.0, 1 - local[2] ** 2)) * size[0],
    }[kind]
    center = p + u * (extent + rng.uniform(-0.01, 0.06))
    g = st.obstacle[kind]
    st.model.geom_size[g] = size
    st.model.geom_rbound[g] = {
        "box": np.linalg.norm(size),
        "sphere": size[0],
        "cylinder": np.hypot(size[0], size[1]),
    }[kind]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.reshape(-1))
    st.model.geom_pos[g], st.model.geom_quat[g] = center, quat
    mujoco.mj_kinematics(st.model, st.data)
    return R, center, size


def as_primitives(kind: str, R: np.ndarray, p: np.ndarray, size: np.ndarray) -> Primitives:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = torch.from_numpy(R), torch.from_numpy(p)
    if kind == "box":
        return make_primitives(boxes=[(T, torch.from_numpy(size))])
    if kind == "cylinder":
        return make_primitives(cylinders=[(T, float(size[0]), float(size[1]))])
    return make_primitives(spheres=[(torch.from_numpy(p), float(size[0]))])


def obstacle_trials(
    st: Station, rng: np.random.Generator, n: int
) -> list[tuple[np.ndarray, int, Primitives, float]]:
    """n random (q, gripper opening, obstacle as Primitives, MuJoCo's min distance) near-contact trials."""
    trials = []
    for q in random_q(rng, n):
        opening = int(rng.integers(len(st.postures)))
        set_robot(st, q, opening)
        kind = OBSTACLE_TYPES[int(rng.integers(len(OBSTACLE_TYPES)))]
        R, p, size = place_obstacle(st, kind, rng)
        trials.append(
            (q, opening, as_primitives(kind, R, p, size), min_distance(st, st.robot_geoms, st.obstacle[kind]))
        )
        st.model.geom_pos[st.obstacle[kind]] = [5.0, 5.0, 5.0]  # park it again
    return trials


def table_distance(st: Station, q: np.ndarray, opening: int) -> float:
    """MuJoCo's min distance between the robot (without link0/link1) and the table box."""
    set_robot(st, q, opening)
    return min_distance(st, st.off_table, st.table)


assert LINK_BODIES[0] == "link0"


def checked_link_pairs(st: Station) -> list[tuple[np.ndarray, int]]:
    """(geoms of link a, one geom of link b) over the link pairs `self_collision_pairs` checks."""
    from datafarm.robot.spheres import robot_spheres, self_collision_pairs

    s = robot_spheres()
    links = {tuple(sorted(p)) for p in s.link_index[self_collision_pairs(s)].tolist()}
    groups = _groups(st)
    out = []
    for a, b in sorted(links):
        geoms_a = st.robot_geoms[groups == a]
        out += [(geoms_a, int(g)) for g in st.robot_geoms[groups == b]]
    return out


def _groups(st: Station) -> np.ndarray:
    from datafarm.robot.spheres import _body_group

    return _body_group(st.model)[st.model.geom_bodyid[st.robot_geoms]]


def stack_primitives(items: list[Primitives]) -> Primitives:
    """Primitives of the same counts stacked along a new leading batch dimension."""
    from dataclasses import fields

    return Primitives(
        **{f.name: torch.stack([getattr(p, f.name) for p in items]) for f in fields(Primitives)}
    )


def sphere_min_distances(trials: list[tuple[np.ndarray, int, Primitives, float]]) -> np.ndarray:
    """The robot spheres' smallest signed distance to each trial's obstacle, batched by type: (n,)."""
    from datafarm.planning.collision import robot_scene_distance

    out = np.zeros(len(trials))
    for counts in {t[2].counts for t in trials}:
        idx = [i for i, t in enumerate(trials) if t[2].counts == counts]
        q = torch.from_numpy(np.stack([trials[i][0] for i in idx]))
        prims = stack_primitives([trials[i][2] for i in idx])
        out[idx] = robot_scene_distance(q, prims).amin(dim=(-1, -2)).numpy()
    return out
