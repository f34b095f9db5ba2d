"""Benchmark of `datafarm evaluate`'s environment: 15 Hz frames per second with rendering.

Figures (measured in this run, on the `tray` scene, a policy that sways every joint so the arm
moves and the contacts change):
- frames per second of `evaluate.env.rollout` (DROID's loop, the rubric's trace, the exterior
  camera every 2nd frame for the video and at every request, the wrist camera at every request,
  both resized to 224 x 224, the rubric scored at the end), and the physics steps per second
  that makes;
- the baseline: bare `mujoco` on the same model, `mj_step` for the same physics steps and a
  bare `mujoco.Renderer` rendering the same camera images; the ratio env / bare;
- what that projects for 20 trials of the task's horizon (1800 frames) on 2 cores (2 workers),
  against the issue's 5 minutes.

    .venv/bin/python -m bench --only bench_evaluate [--quick]
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np

import datafarm  # noqa: F401  (sets MUJOCO_GL before the renderer is made)
from datafarm.evaluate.env import TASK_HORIZON, EnvConfig, rollout
from datafarm.evaluate.images import resize_with_pad
from datafarm.robot import HOME
from datafarm.sim.render import _use_requested_gl_backend
from datafarm.sim.station import EXTERIOR_1, IMAGE_HEIGHT, IMAGE_WIDTH, WRIST, Station
from datafarm.tasks.scenes import sample_scene

TASK, SEED = "tray", 0


def _sway(obs: dict[str, Any]) -> dict[str, Any]:
    """A chunk (10, 8) of joint velocities swaying with the frame, gripper open."""
    k = obs["datafarm/frame"] + np.arange(10)[:, None]  # (10, 1)
    v = 0.15 * np.sin(2 * np.pi * k / 90.0 + np.arange(7)[None, :])  # (10, 7)
    return {"actions": np.concatenate([v, np.zeros((10, 1))], axis=1)}


def env_seconds(frames: int) -> float:
    start = time.perf_counter()
    rollout(TASK, SEED, _sway, EnvConfig(max_frames=frames, video=True, video_every=2))
    return time.perf_counter() - start


def bare_seconds(frames: int) -> float:
    """The same physics steps and camera images with bare mujoco."""
    station = Station(sample_scene(TASK, SEED).objects)
    model, data = station.model, station.data
    _use_requested_gl_backend()
    renderer = mujoco.Renderer(model, height=IMAGE_HEIGHT, width=IMAGE_WIDTH)
    dt = model.opt.timestep
    start = time.perf_counter()
    for k in range(frames):
        query = k % 8 == 0
        if query or k % 2 == 0:
            renderer.update_scene(data, camera=EXTERIOR_1)
            ext = renderer.render()
        if query:
            renderer.update_scene(data, camera=WRIST)
            resize_with_pad(renderer.render())
            resize_with_pad(ext)
        # The arm placed kinematically each frame, at rest: its torque motors get no command, so
        # with qvel kept, gravity's speed would build up frame after frame until MuJoCo
        # reported the simulation unstable (and reset it) about 290 frames in.
        data.qpos[:7] = HOME + 0.1 * np.sin(2 * np.pi * k / 90.0 + np.arange(7))
        data.qvel[:7] = 0.0
        for _ in range(round((k + 1) / (15 * dt)) - round(k / (15 * dt))):
            mujoco.mj_step(model, data)
    renderer.close()
    return time.perf_counter() - start


def run(quick: bool = False) -> dict[str, float]:
    frames = 120 if quick else 900
    env_s, bare_s = env_seconds(frames), bare_seconds(frames)
    steps = frames / (15 * 0.002)
    horizon = TASK_HORIZON[TASK]
    figures = {
        "frames": float(frames),
        "env_frames_per_s": frames / env_s,
        "env_physics_steps_per_s": steps / env_s,
        "bare_frames_per_s": frames / bare_s,
        "env_over_bare": env_s / bare_s,
        "projected_20_trials_2_workers_s": 20 * horizon / (frames / env_s) / 2,
    }
    fps, sps = figures["env_frames_per_s"], figures["env_physics_steps_per_s"]
    print(f"env: {fps:.1f} frames/s ({sps:.0f} physics steps/s)")
    print(f"bare mujoco, same steps and images: {figures['bare_frames_per_s']:.1f} frames/s")
    print(f"env / bare time: {figures['env_over_bare']:.2f}")
    print(
        f"20 trials x {horizon} frames on 2 workers: {figures['projected_20_trials_2_workers_s']:.0f} s "
        "projected (issue: <= 300 s)"
    )
    return figures


if __name__ == "__main__":
    run()
