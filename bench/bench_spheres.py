"""Robot-sphere signed distances (FK included) vs MuJoCo collision checking, per configuration.

Figures: configurations/s of `robot_scene_distance` against 10 primitives at batch 4,096
(float64 and float32, "any" spheres); the same-run baseline of MuJoCo (mj_kinematics +
mj_geomDistance of every robot collision geom against the 10 obstacle geoms) in a Python loop;
the sphere count of each set and the time to load them (cache) or fit them afresh; the
conservativeness rate (obstacle trials the spheres call free that MuJoCo also calls free); the
table-free rates of top-down grasps per TCP height, "open" spheres against MuJoCo.

    .venv/bin/python bench/bench_spheres.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # for tests.planning.mujoco_check when run as a script

from tests.planning import mujoco_check as mc  # noqa: E402
from tests.planning.test_collision import grasp_free_rates  # noqa: E402

from datafarm.planning import make_primitives, robot_scene_distance, table_halfspace  # noqa: E402
from datafarm.robot.spheres import fit_spheres, robot_spheres  # noqa: E402


def _scene(rng: np.random.Generator) -> tuple[list[tuple[str, np.ndarray, np.ndarray]], object]:
    """10 primitives around the workspace: 3 boxes, 3 cylinders, 3 spheres and the table."""
    items = []
    for kind in ("box", "cylinder", "sphere"):
        for _ in range(3):
            p = rng.uniform([0.3, -0.4, 0.05], [0.8, 0.4, 0.5])
            items.append((kind, p, rng.uniform(0.03, 0.08, size=3)))
    eye = torch.eye(4, dtype=torch.float64)

    def pose(p: np.ndarray) -> torch.Tensor:
        T = eye.clone()
        T[:3, 3] = torch.from_numpy(p)
        return T

    prims = make_primitives(
        boxes=[(pose(p), torch.from_numpy(s)) for k, p, s in items if k == "box"],
        cylinders=[(pose(p), float(s[0]), float(s[1])) for k, p, s in items if k == "cylinder"],
        spheres=[(torch.from_numpy(p), float(s[0])) for k, p, s in items if k == "sphere"],
        halfspaces=[table_halfspace()],
    )
    return items, prims


def _mujoco_rate(items: list, q: np.ndarray) -> float:
    """Configurations/s of MuJoCo checking the robot against the same 10 obstacles."""
    spec = mc.robot_spec()
    types = {
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    }
    for k, p, s in items:
        spec.worldbody.add_geom(type=types[k], size=s.tolist(), pos=p.tolist())
    model = spec.compile()
    data = mujoco.MjData(model)
    collide = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    robot = [g for g in range(model.ngeom) if collide[g] and model.geom_bodyid[g] != 0]
    obstacles = [*range(model.ngeom - len(items), model.ngeom), model.geom(mc.TABLE_GEOM).id]
    arm = mc.arm_qpos_indices(model)
    start = time.perf_counter()
    for qi in q:
        data.qpos[arm] = qi
        mujoco.mj_kinematics(model, data)
        for a in robot:
            for b in obstacles:
                mujoco.mj_geomDistance(model, data, a, b, 0.0, None)
    return len(q) / (time.perf_counter() - start)


def _sphere_sets(quick: bool) -> dict[str, float]:
    """Sphere counts per set, the (cached) load time and, unless quick, the fresh fit time (s)."""
    out: dict[str, float] = {}
    for gripper in ("open", "closed", "any"):
        robot_spheres.cache_clear()
        start = time.perf_counter()
        out[f"spheres_{gripper}"] = float(robot_spheres(gripper).num_spheres)
        out[f"load_s_{gripper}"] = time.perf_counter() - start
        if not quick:
            start = time.perf_counter()
            fit_spheres(gripper)
            out[f"fit_s_{gripper}"] = time.perf_counter() - start
    return out


def run(quick: bool = False) -> dict[str, float]:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rng = np.random.default_rng(0)
    sets = _sphere_sets(quick)
    spheres = robot_spheres()
    items, prims = _scene(rng)
    batch, reps = (1024, 3) if quick else (4096, 10)
    q = torch.from_numpy(mc.random_q(rng, batch))
    robot_scene_distance(q, prims)  # warm-up
    start = time.perf_counter()
    for _ in range(reps):
        robot_scene_distance(q, prims)
    sphere_rate = batch * reps / (time.perf_counter() - start)
    q32, prims32 = q.float(), prims.to(dtype=torch.float32)
    robot_scene_distance(q32, prims32)
    start = time.perf_counter()
    for _ in range(reps):
        robot_scene_distance(q32, prims32)
    sphere_rate32 = batch * reps / (time.perf_counter() - start)
    mujoco_rate = _mujoco_rate(items, q[: (50 if quick else 300)].numpy())
    station = mc.make_station()
    trials = mc.obstacle_trials(station, rng, 300 if quick else 3000)
    free = mc.sphere_min_distances(trials) > 0
    mj_free = np.array([t[3] >= 0 for t in trials])
    grasp = grasp_free_rates(station, 8 if quick else 40, seed=7)
    figures = {
        **sets,
        "spheres": float(spheres.num_spheres),
        "sphere_configs_per_s": sphere_rate,
        "mujoco_configs_per_s": mujoco_rate,
        "speedup_vs_mujoco": sphere_rate / mujoco_rate,
        "sphere_configs_per_s_float32": sphere_rate32,
        "speedup_vs_mujoco_float32": sphere_rate32 / mujoco_rate,
        "obstacle_trials": float(len(trials)),
        "sphere_free_trials": float(free.sum()),
        "conservative_rate": float((free & mj_free).sum() / max(1, free.sum())),
        "mujoco_free_kept_rate": float((free & mj_free).sum() / max(1, mj_free.sum())),
        **{f"grasp_{k}": v for k, v in grasp.items()},
    }
    for k, v in figures.items():
        print(f"{k:>32s}: {v:,.4g}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
