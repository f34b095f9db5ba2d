"""Benchmark: executing a timed plan in MuJoCo, physics only vs physics + 15 Hz rendering.

The plan is a pick of one toy of a `plate` scene and a move over the plate (approach, grasp,
close, lift, transit; about 7 simulated seconds; `--quick`: approach and grasp only). After an
untimed warm-up it is executed three times in the same run: recording without images (physics
at 500 Hz, joint-impedance control, failure checks, the 15 Hz state and the rubric trace), with
the three 180 x 320 cameras, and without images again (the faster of the two baselines counts:
the machine is shared). Figures are wall seconds per simulated second, split into physics
(everything but capturing frames), capture without rendering, and rendering, plus the ratio of
the rendered run's wall time to the baseline's and the render time per camera frame.

Every frame's command is chosen by lead compensation (`datafarm.sim.tracking`: the arm's
inertia, the law's gains, a 14 x 14 matrix exponential and a least-squares solve); its cost per
frame is timed over 300 calls on the station and printed against the physics time per frame of
the baseline run. The controller's step response (the share of a 0.05 rad command that each
joint covers in one 15 Hz period from rest at HOME, Polymetis' gains) and the pick's frame
tracking error are printed beside them (figures, not timings).

    .venv/bin/python bench/bench_execute.py
    .venv/bin/python bench/bench_execute.py --quick
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from datafarm.robot import HOME, ik
from datafarm.sim.droid import DroidRobot
from datafarm.sim.execute import (
    ExecutionResult,
    execute,
    min_jerk_segment,
)
from datafarm.sim.recorder import RecorderConfig
from datafarm.sim.station import PAD_LENGTH, Station, pad_tip_depth
from datafarm.sim.tracking import lead_target, period_response
from datafarm.tasks.objects import PlushToy, get_kind
from datafarm.tasks.scenes import sample_scene
from datafarm.trajectory.plan import GripperStep, TimedPlan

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
    # The grasp or its twin about the approach axis, whichever keeps the arm nearer HOME (DROID's
    # interface moves joint 7 at about 1.7 rad/s at most).
    options = []
    for T_grasp in (T, T @ np.diag([-1.0, -1.0, 1.0, 1.0])):
        T_up = T_grasp.copy()
        T_up[2, 3] += 0.12
        q_up = _nearest_ik(T_up, HOME)
        options.append((float(np.abs(q_up - HOME).max()), q_up, _nearest_ik(T_grasp, q_up), T_up))
    _, q_up, q_grasp, T_up = min(options, key=lambda o: o[0])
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
    lead_s = _lead_seconds(station)
    frames = full.recording.num_frames
    out = {f"no_images_{k}": v for k, v in _split(base).items()}
    out |= {f"images_{k}": v for k, v in _split(full).items()}
    out |= {
        "sim_seconds": full.sim_seconds,
        "frames": float(frames),
        "render_ms_per_camera_frame": 1e3 * full.render_seconds / (3 * frames),
        "images_vs_no_images_wall_ratio": full.wall_seconds / base.wall_seconds,
        "lead_ms_per_frame": 1e3 * lead_s,
        "lead_vs_physics_per_frame_ratio": lead_s / (base.physics_seconds / base.recording.num_frames),
        "frame_tracking_max_rad": float(base.tracking.frame_max.max()),
        "frame_tracking_median_rad": float(np.median(base.tracking.frame_median)),
        "realtime_factor_no_images": base.sim_seconds / base.wall_seconds,
        "realtime_factor_images": full.sim_seconds / full.wall_seconds,
    }
    out |= {f"step_share_joint{j + 1}": v for j, v in enumerate(step_shares())}
    for key, value in out.items():
        print(f"{key:>40}: {value:,.4f}")
    return out


def _lead_seconds(station: Station, calls: int = 300) -> float:
    """Mean wall seconds of one frame's command choice (gains, inertia, response, solve)."""
    robot = DroidRobot(station)
    ctl = robot.controller
    q, qd = station.arm_q(), station.arm_qd()
    t0 = time.perf_counter()
    for _ in range(calls):
        Kp, Kd = ctl.joint_gains()
        response = period_response(ctl.arm_inertia(), Kp, Kd, 1 / 15)
        lead_target(q, qd, q + 0.01, qd, response, 1 / 15, 0.1)
    return (time.perf_counter() - t0) / calls


def step_shares(period_steps: int = 34) -> list[float]:
    """Share of a 0.05 rad joint command covered in one 15 Hz period from rest at HOME, per joint."""
    out = []
    for j in range(7):
        station = Station()
        robot = DroidRobot(station)
        action = np.zeros(8)
        action[j] = 0.25
        robot.command(action)
        robot.step(period_steps)
        out.append(float((station.arm_q()[j] - HOME[j]) / 0.05))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="approach and grasp only")
    run(quick=parser.parse_args().quick)
