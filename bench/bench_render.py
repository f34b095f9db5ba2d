"""Render and physics benchmark of the simulated DROID station.

Figures (all measured in this run, on this machine):
- ms per frame of the three cameras (exterior 1, exterior 2, wrist) at 180 x 320 RGB, one
  reused mujoco.Renderer, with the station's fast visual settings (no shadow map, no
  multisampling) on the `sort` scene (5 objects, the most geoms), arm moving between frames;
- the same with MuJoCo's default visual settings (4096 shadow map, 4x multisampling, lights
  casting shadows) built in the same run: the baseline, and the ratio baseline / fast;
- physics steps per second of the impedance-controlled arm holding a moving target, for each
  task's scene and for the empty station.

    .venv/bin/python bench/bench_render.py [--quick]
"""

from __future__ import annotations

import sys
import time

import mujoco
import numpy as np

import datafarm  # noqa: F401  (sets MUJOCO_GL before the renderer is made)
from datafarm.robot import HOME
from datafarm.sim.control import Controller
from datafarm.sim.render import CameraRenderer
from datafarm.sim.station import Station, station_spec
from datafarm.tasks.scenes import TASKS, sample_scene


def _default_visual_model(station: Station) -> mujoco.MjModel:
    """The same scene with MuJoCo's default quality settings and shadow-casting lights."""
    spec = station_spec(station.objects)
    defaults = mujoco.MjSpec()
    spec.visual.quality.shadowsize = defaults.visual.quality.shadowsize
    spec.visual.quality.offsamples = defaults.visual.quality.offsamples
    for light in spec.lights:
        light.castshadow = True
    return spec.compile()


def ms_per_frame(model: mujoco.MjModel, data: mujoco.MjData, frames: int) -> float:
    """Wall ms per 3-camera frame over `frames` frames (after 3 warm-up frames), arm moving."""
    q0 = data.qpos[:7].copy()
    with CameraRenderer(model) as renderer:
        for _ in range(3):
            renderer.render(data)
        start = time.perf_counter()
        for i in range(frames):
            data.qpos[:7] = q0 + 0.2 * np.sin(0.1 * i)
            mujoco.mj_forward(model, data)
            renderer.render(data)
        return 1000.0 * (time.perf_counter() - start) / frames


def steps_per_second(station: Station, seconds: float) -> float:
    """Physics steps/s of the controlled arm tracking a slow sinusoid about HOME."""
    station.reset()
    ctl = Controller(station)
    dt = station.model.opt.timestep
    n = ctl.steps_for(seconds)
    start = time.perf_counter()
    for i in range(n):
        ctl.step(HOME + 0.2 * np.sin(np.pi * i * dt), np.full(7, 0.2 * np.pi * np.cos(np.pi * i * dt)))
    return n / (time.perf_counter() - start)


def run(quick: bool = False) -> dict[str, float]:
    frames = 20 if quick else 100
    sim_seconds = 0.5 if quick else 2.0
    station = Station(sample_scene("sort", 0).objects)
    fast = ms_per_frame(station.model, station.data, frames)
    baseline_model = _default_visual_model(station)
    baseline = ms_per_frame(baseline_model, mujoco.MjData(baseline_model), frames)
    out = {
        "render_ms_per_frame_3cams": fast,
        "render_ms_per_frame_3cams_default_visual": baseline,
        "render_speedup_vs_default_visual": baseline / fast,
    }
    for task in TASKS:
        out[f"physics_steps_per_s_{task}"] = steps_per_second(
            Station(sample_scene(task, 0).objects), sim_seconds
        )
    out["physics_steps_per_s_empty"] = steps_per_second(Station(), sim_seconds)
    out["physics_realtime_factor_sort"] = out["physics_steps_per_s_sort"] * station.model.opt.timestep
    for key, value in out.items():
        print(f"{key:45s} {value:10.2f}")
    return out


if __name__ == "__main__":
    run(quick="--quick" in sys.argv[1:])
