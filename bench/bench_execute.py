"""Benchmark: executing a timed plan in MuJoCo, physics only vs physics + 15 Hz rendering.

The plan is a pick of one toy of a `plate` scene and a move over the plate (approach, grasp,
close, lift, transit; about 7 simulated seconds; `--quick`: approach and grasp only). After an
untimed warm-up it is executed three times in the same run: recording without images (physics
at 500 Hz, joint-impedance control, failure checks, the 15 Hz state and the rubric trace), with
the three 180 x 320 cameras, and without images again (the faster of the two baselines counts:
the machine is shared). Figures are wall seconds per simulated second, split into physics
(everything but capturing frames), capture without rendering, and rendering, plus the ratio of
the rendered run's wall time to the baseline's and the render time per camera frame. The
feed-forward's cost is the physics time of the `--quick` plan with the inertial feed-forward
against Polymetis's law without it, each the faster of two runs. (The whole plan fails without
the feed-forward: the palm presses the toy with 124 N at the close.)

    .venv/bin/python bench/bench_execute.py
    .venv/bin/python bench/bench_execute.py --quick
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from datafarm.robot import HOME, ik
from datafarm.sim.execute import (
    ExecutionConfig,
    ExecutionResult,
    GripperStep,
    TimedPlan,
    execute,
    min_jerk_segment,
)
from datafarm.sim.objects import PlushToy, get_kind
from datafarm.sim.recorder import RecorderConfig
from datafarm.sim.station import PAD_LENGTH, Station, pad_tip_depth
from datafarm.tasks.scenes import sample_scene

TOY = "pink_plush"


def _nearest_ik(T: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    q, valid = ik(torch.as_tensor(T, dtype=torch.float64), num=12)
    q, valid = q.numpy(), valid.numpy()
    return q[int(np.argmin(np.linalg.norm(q - q_ref, axis=1) + np.where(valid, 0.0, np.inf)))]


def pick_plan(station: Station, quick: bool) -> TimedPlan:
    """Top-down pick of TOY, lift 12 cm and move over the plate."""
    kind = get_kind(TOY)
    assert isinstance(kind, PlushToy)
    T_obj = station.T_world_object(TOY)
    y = T_obj[:3, 1] * np.array([1.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, [0.0, 0.0, -1.0]), y, [0.0, 0.0, -1.0]], axis=1)
    T[:3, 3] = T_obj[:3, 3] + [
        0.0,
        0.0,
        max(0.003, kind.grasp_z - PAD_LENGTH / 2) + pad_tip_depth(kind.grasp_width),
    ]
    T_up = T.copy()
    T_up[2, 3] += 0.12
    q_up = _nearest_ik(T_up, HOME)
    q_grasp = _nearest_ik(T, q_up)
    steps = [min_jerk_segment(HOME, q_up, 2.0, "approach"), min_jerk_segment(q_up, q_grasp, 1.0, "approach")]
    if not quick:
        T_plate = T_up.copy()
        T_plate[:2, 3] = station.T_world_object("plate")[:2, 3]
        q_plate = _nearest_ik(T_plate, q_up)
        steps += [
            GripperStep(1.0, 0.8, "close", holding=TOY),
            min_jerk_segment(q_grasp, q_up, 1.2, "lift", holding=TOY),
            min_jerk_segment(q_up, q_plate, 2.0, "transit", holding=TOY),
        ]
    return TimedPlan(tuple(steps))


def _split(r: ExecutionResult) -> dict[str, float]:
    s = r.sim_seconds
    return {
        "physics_s_per_sim_s": r.physics_seconds / s,
        "capture_no_render_s_per_sim_s": (r.capture_seconds - r.render_seconds) / s,
        "render_s_per_sim_s": r.render_seconds / s,
        "wall_s_per_sim_s": r.wall_seconds / s,
    }


def run(quick: bool = False) -> dict[str, float]:
    """Measure and print the figures; returns them."""
    torch.set_num_threads(1)
    station = Station(sample_scene("plate", 3).objects)
    plan = pick_plan(station, quick)
    no_images = RecorderConfig(images=False)
    execute(station, pick_plan(station, quick=True), recorder=no_images)  # warm-up, not timed
    # The baseline runs before and after the rendered run (the machine is shared); the faster counts.
    base = execute(station, plan, recorder=no_images)
    full = execute(station, plan, recorder=RecorderConfig(images=True))
    base = min(base, execute(station, plan, recorder=no_images), key=lambda r: r.wall_seconds)
    assert base.ok and full.ok, (base.failure, full.failure)
    short = pick_plan(station, quick=True)
    runs = {"ff": ExecutionConfig(), "plain": ExecutionConfig(inertia_feedforward=False)}
    physics = {
        k: min(execute(station, short, config=c, recorder=no_images).physics_seconds for _ in range(2))
        for k, c in runs.items()
    }
    frames = full.recording.num_frames
    out = {f"no_images_{k}": v for k, v in _split(base).items()}
    out |= {f"images_{k}": v for k, v in _split(full).items()}
    out |= {
        "sim_seconds": full.sim_seconds,
        "frames": float(frames),
        "render_ms_per_camera_frame": 1e3 * full.render_seconds / (3 * frames),
        "images_vs_no_images_wall_ratio": full.wall_seconds / base.wall_seconds,
        "feedforward_vs_polymetis_physics_ratio": physics["ff"] / physics["plain"],
        "realtime_factor_no_images": base.sim_seconds / base.wall_seconds,
        "realtime_factor_images": full.sim_seconds / full.wall_seconds,
    }
    for key, value in out.items():
        print(f"{key:>40}: {value:,.4f}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="approach and grasp only")
    run(quick=parser.parse_args().quick)
