"""Kinematics benchmark: batched torch FK and IK against same-run Python-loop baselines.

Figures (all measured in this run, on this machine's CPU with torch's default thread count):
- FK poses/s at batch 4,096 (float64 and float32) vs MuJoCo's mj_kinematics in a Python loop.
- IK poses/s with 12 candidates each vs the registry package `frankik` (analytic He & Liu)
  in a Python loop over 32 q7 samples per pose (ik_full, limit filter, greedy distinct pick).
- Share of poses that get >= 12 valid candidates: random top-down tabletop grasps (TCP 0.02-0.25 m
  above the table, x in [0.3, 0.75], y in [-0.35, 0.35], random yaw) and the poses of random
  in-limit configurations; the same shares for the frankik baseline.

    .venv/bin/python bench/bench_kinematics.py [--quick]
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable

import frankik
import mujoco
import numpy as np
import torch

from datafarm.robot import LIMITS, TCP_SITE, fk, ik, mj_model
from datafarm.robot.kinematics import chain_arrays
from datafarm.robot.model import arm_qpos_indices

NUM = 12  # candidates per pose
FRANKIK_Q7 = 32  # q7 samples per pose in the baseline
DISTINCT_TOL = 0.1  # rad, the same distinctness test as datafarm's ik
FLANGE_OFFSET = 0.107  # frankik's ik_full takes the flange frame: link7 moved 0.107 m along its z


def random_configs(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform in-limit configurations (n, 7)."""
    return rng.uniform(LIMITS.q_min, LIMITS.q_max, size=(n, 7))


def top_down_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    """Top-down tabletop grasp poses T_base_tcp (n, 4, 4): TCP z axis down, random yaw."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 0] = np.stack([c, s, np.zeros(n)], -1)
    T[:, :3, 1] = np.stack([s, -c, np.zeros(n)], -1)
    T[:, :3, 2] = [0.0, 0.0, -1.0]
    T[:, 0, 3], T[:, 1, 3] = rng.uniform(0.3, 0.75, n), rng.uniform(-0.35, 0.35, n)
    T[:, 2, 3] = rng.uniform(0.02, 0.25, n)
    return T


def best_time(fn: Callable[[], object], reps: int) -> float:
    """Smallest wall time (s) of `reps` calls after one warm-up call (the machine is shared)."""
    fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def mujoco_fk_loop(model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """Baseline: TCP poses (n, 4, 4) with mj_kinematics, one configuration per call."""
    data, qadr, site = mujoco.MjData(model), arm_qpos_indices(model), model.site(TCP_SITE).id
    T = np.tile(np.eye(4), (len(q), 1, 1))
    for i, q_i in enumerate(q):
        data.qpos[qadr] = q_i
        mujoco.mj_kinematics(model, data)
        T[i, :3, :3] = data.site_xmat[site].reshape(3, 3)
        T[i, :3, 3] = data.site_xpos[site]
    return T


def timed_per_threads(fn: Callable[[], object], reps: int) -> dict[str, float]:
    """Best wall time (s) of `fn` with torch's default thread count ("") and with one thread ("_1thread").

    One thread is steadier when other jobs share the machine's cores.
    """
    threads = torch.get_num_threads()
    times = {"": best_time(fn, reps)}
    torch.set_num_threads(1)
    try:
        times["_1thread"] = best_time(fn, reps)
    finally:
        torch.set_num_threads(threads)
    return times


def bench_fk(rng: np.random.Generator, quick: bool) -> dict[str, float]:
    q = random_configs(rng, 4096)
    q64, q32 = torch.from_numpy(q), torch.from_numpy(q).float()
    reps = 3 if quick else 10
    model, n_loop = mj_model(), 1024 if quick else 4096
    mj_rate = n_loop / best_time(lambda: mujoco_fk_loop(model, q[:n_loop]), 1 if quick else 3)
    figures = {"fk_mujoco_loop_poses_per_s": mj_rate}
    for dtype, q_t in (("f64", q64), ("f32", q32)):
        for suffix, t in timed_per_threads(lambda q_t=q_t: fk(q_t), reps).items():
            figures[f"fk_poses_per_s_{dtype}{suffix}"] = 4096 / t
            figures[f"fk_ratio_{dtype}{suffix}_vs_mujoco"] = 4096 / t / mj_rate
    return figures


def frankik_candidates(T_flange: np.ndarray, num: int = NUM) -> np.ndarray:
    """Baseline IK for one flange pose (4, 4): ik_full over 32 q7 samples, then a greedy distinct pick.

    Returns up to `num` in-limit solutions (k, 7), each differing from the earlier ones by more
    than DISTINCT_TOL in some joint.
    """
    picked: list[np.ndarray] = []
    for q7 in np.linspace(LIMITS.q_min[6], LIMITS.q_max[6], FRANKIK_Q7):
        for q in frankik.ik_full(T_flange, None, float(q7)):
            if len(picked) >= num or not np.all(np.isfinite(q)):
                continue
            if np.any(q < LIMITS.q_min) or np.any(q > LIMITS.q_max):
                continue
            if all(np.abs(q - p).max() > DISTINCT_TOL for p in picked):
                picked.append(q)
    return np.array(picked).reshape(-1, 7)


def flange_poses(T_base_tcp: np.ndarray) -> np.ndarray:
    """frankik's target frame for our TCP poses: T_base_tcp @ inv(T_flange_tcp), (n, 4, 4)."""
    chain = chain_arrays()
    T_flange_link7 = np.eye(4)
    T_flange_link7[2, 3] = -FLANGE_OFFSET
    T_flange_tcp = T_flange_link7 @ chain.T_link7_gripper @ chain.T_gripper_tcp
    return T_base_tcp @ np.linalg.inv(T_flange_tcp)


def share_at_least(valid: torch.Tensor, k: int = NUM) -> tuple[float, float]:
    """(share of poses with >= k valid, share with >= k among those with >= 1)."""
    counts = valid.sum(-1)
    reachable = counts > 0
    return float((counts >= k).float().mean()), float((counts[reachable] >= k).float().mean())


def bench_ik(rng: np.random.Generator, quick: bool) -> dict[str, float]:
    n, n_base = (1024, 100) if quick else (4096, 400)
    T_conf = torch.from_numpy(fk(torch.from_numpy(random_configs(rng, n))).numpy())
    T_table = torch.from_numpy(top_down_poses(rng, n))
    flange = flange_poses(T_conf[:n_base].numpy())
    start = time.perf_counter()
    base_counts = np.array([len(frankik_candidates(T)) for T in flange])
    base_rate = n_base / (time.perf_counter() - start)
    base_table = np.array([len(frankik_candidates(T)) for T in flange_poses(T_table[:n_base].numpy())])
    figures = {"ik_frankik_loop_poses_per_s": base_rate}
    reps = 1 if quick else 3
    for dtype, T in (("f64", T_conf), ("f32", T_conf.float())):
        for suffix, t in timed_per_threads(lambda T=T: ik(T, NUM), reps).items():
            figures[f"ik_poses_per_s_{dtype}{suffix}"] = n / t
            figures[f"ik_ratio_{dtype}{suffix}_vs_frankik"] = n / t / base_rate
    valid_table = ik(T_table, NUM)[1]
    share_table, share_table_reachable = share_at_least(valid_table)
    return figures | {
        "ik_share_ge12_random_configs": share_at_least(ik(T_conf, NUM)[1])[0],
        "ik_share_ge12_tabletop": share_table,
        "ik_share_ge12_tabletop_reachable": share_table_reachable,
        "ik_share_reachable_tabletop": float(valid_table.any(-1).float().mean()),
        "frankik_share_ge12_random_configs": float((base_counts >= NUM).mean()),
        "frankik_share_ge12_tabletop": float((base_table >= NUM).mean()),
    }


def run(quick: bool = False) -> dict[str, float]:
    """Run the benchmark; prints and returns its figures."""
    rng = np.random.default_rng(0)
    figures = {"torch_threads": float(torch.get_num_threads())}
    figures |= bench_fk(rng, quick)
    figures |= bench_ik(rng, quick)
    for name, value in figures.items():
        print(f"{name:40s} {value:14.4f}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv[1:])
