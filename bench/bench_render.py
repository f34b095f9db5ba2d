"""Render and physics benchmark of the simulated DROID station.

Figures (all measured in this run, on this machine, on the `sort` scene: 5 objects, the most
geoms; arm moving between frames; three cameras at 180 x 320 RGB):
- ms per three-camera frame of ours (`CameraRenderer`, as the recorder calls it) and of a bare
  `mujoco.Renderer` (update_scene + render per camera) on the same model, for the station as
  built (simplified visual meshes) and for the station with the meshes as shipped ("before":
  today's pipeline until the meshes were simplified); the ratios ours / bare and before / ours.
  The variants are measured in interleaved rounds and each figure is the median round, so load
  from other jobs hits them alike;
- where a bare frame goes: scene update, `mjr_render` (the draw calls), readback
  (`mjr_readPixels`, which waits for llvmpipe to rasterise, + the vertical flip);
- PNG encoding ms per camera image and kB per image at the level the dataset writer uses and at
  level 6 (the writer's level until it was lowered), on the rendered frames;
- the same frame with MuJoCo's default visual settings (4096 shadow map, 4x multisampling,
  lights casting shadows): the old baseline of the fast settings;
- physics steps per second of the impedance-controlled arm holding a moving target, for each
  task's scene and for the empty station.

    .venv/bin/python -m bench --only bench_render [--quick]
"""

from __future__ import annotations

import io
import sys
import time
from collections.abc import Callable

import mujoco
import numpy as np
from PIL import Image

import datafarm  # noqa: F401  (sets MUJOCO_GL before the renderer is made)
from datafarm.export.lerobot import PNG_COMPRESS_LEVEL, encode_png
from datafarm.robot import HOME
from datafarm.sim.control import Controller
from datafarm.sim.render import CameraRenderer
from datafarm.sim.station import CAMERAS, Station, station_spec
from datafarm.tasks.scenes import TASKS, sample_scene

Frame = Callable[[mujoco.MjData], object]


def _default_visual_model(station: Station) -> mujoco.MjModel:
    """The same scene with MuJoCo's default quality settings and shadow-casting lights."""
    spec = station_spec(station.objects, simplified_visuals=False)
    defaults = mujoco.MjSpec()
    spec.visual.quality.shadowsize = defaults.visual.quality.shadowsize
    spec.visual.quality.offsamples = defaults.visual.quality.offsamples
    for light in spec.lights:
        light.castshadow = True
    return spec.compile()


def _bare(renderer: mujoco.Renderer) -> Frame:
    def frame(data: mujoco.MjData) -> list[np.ndarray]:
        out = []
        for name in CAMERAS:
            renderer.update_scene(data, camera=name)
            out.append(renderer.render())
        return out

    return frame


def _timed_rounds(
    model: mujoco.MjModel, data: mujoco.MjData, frames: dict[str, Frame], rounds: int, per_round: int
) -> dict[str, float]:
    """Median over `rounds` of the wall ms per frame of each variant, variants interleaved."""
    q0 = data.qpos[:7].copy()
    times: dict[str, list[float]] = {k: [] for k in frames}
    for r in range(rounds + 1):  # round 0 warms up
        for name, frame in frames.items():
            start = time.perf_counter()
            for i in range(per_round):
                data.qpos[:7] = q0 + 0.2 * np.sin(0.1 * (r * per_round + i))
                mujoco.mj_forward(model, data)
                frame(data)
            if r:
                times[name].append(1000.0 * (time.perf_counter() - start) / per_round)
    data.qpos[:7] = q0
    return {k: float(np.median(v)) for k, v in times.items()}


def render_ms(station: Station, rounds: int, per_round: int) -> dict[str, float]:
    """ms per 3-camera frame: ours and bare, simplified and shipped meshes (physics is shared:
    the two models step alike, so one data per model is set from the same qpos)."""
    shipped = station_spec(station.objects, simplified_visuals=False).compile()
    out: dict[str, float] = {}
    for label, model in (("", station.model), ("_shipped_meshes", shipped)):
        data = mujoco.MjData(model)
        data.qpos[:] = station.data.qpos  # the station's reset state: arm at HOME, objects placed
        mujoco.mj_forward(model, data)
        with CameraRenderer(model) as ours:
            bare = mujoco.Renderer(model, ours.height, ours.width)
            try:
                ms = _timed_rounds(model, data, {"ours": ours.render, "bare": _bare(bare)}, rounds, per_round)
            finally:
                bare.close()
        out[f"ours_ms_per_frame_3cams{label}"] = ms["ours"]
        out[f"bare_ms_per_frame_3cams{label}"] = ms["bare"]
    return out


def bare_breakdown(model: mujoco.MjModel, data: mujoco.MjData, frames: int) -> dict[str, float]:
    """ms per 3-camera frame in scene update, mjr_render and readback, bare renderer. OpenGL
    runs asynchronously: llvmpipe rasterises when readPixels waits for the frame, so the
    "readback" figure holds most of the rasterising."""
    renderer = mujoco.Renderer(model, 180, 320)
    buf = np.empty((180, 320, 3), dtype=np.uint8)
    spent = np.zeros(3)
    try:
        ctx, rect, scene = renderer._mjr_context, renderer._rect, renderer.scene
        for i in range(frames + 3):
            for name in CAMERAS:
                t0 = time.perf_counter()
                renderer.update_scene(data, camera=name)
                t1 = time.perf_counter()
                mujoco.mjr_render(rect, scene, ctx)
                t2 = time.perf_counter()
                mujoco.mjr_readPixels(buf, None, rect, ctx)
                buf[:] = np.flipud(buf)
                if i >= 3:
                    spent += np.diff([t0, t1, t2, time.perf_counter()])
    finally:
        renderer.close()
    ms = 1000.0 * spent / frames
    return {"bare_update_ms": ms[0], "bare_mjr_render_ms": ms[1], "bare_readback_ms": ms[2]}


def png_figures(station: Station, frames: int) -> dict[str, float]:
    """Encoding ms and kB per image at the writer's level and at level 6, on rendered frames."""
    images = []
    q0 = station.data.qpos[:7].copy()
    with CameraRenderer(station.model) as renderer:
        for i in range(frames):
            station.data.qpos[:7] = q0 + 0.3 * np.sin(0.05 * i)
            mujoco.mj_forward(station.model, station.data)
            images += list(renderer.render(station.data).values())
    station.data.qpos[:7] = q0

    def level6(img: np.ndarray) -> bytes:
        sink = io.BytesIO()
        Image.fromarray(img).save(sink, format="PNG", compress_level=6)
        return sink.getvalue()

    out: dict[str, float] = {}
    for label, encode in (("writer", encode_png), ("level6", level6)):
        start = time.perf_counter()
        sizes = [len(encode(img)) for img in images]
        out[f"png_ms_per_image_{label}"] = 1000.0 * (time.perf_counter() - start) / len(images)
        out[f"png_kB_per_image_{label}"] = float(np.mean(sizes)) / 1000.0
    out["png_writer_level"] = float(PNG_COMPRESS_LEVEL)
    return out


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
    rounds, per_round = (5, 4) if quick else (9, 12)
    sim_seconds = 0.5 if quick else 2.0
    station = Station(sample_scene("sort", 0).objects)
    out = render_ms(station, rounds, per_round)
    out["ours_over_bare"] = out["ours_ms_per_frame_3cams"] / out["bare_ms_per_frame_3cams"]
    out["before_over_ours"] = out["ours_ms_per_frame_3cams_shipped_meshes"] / out["ours_ms_per_frame_3cams"]
    out |= bare_breakdown(station.model, station.data, 3 * per_round)
    out |= png_figures(station, 10 if quick else 40)
    out["png_level6_over_writer_ms"] = out["png_ms_per_image_level6"] / out["png_ms_per_image_writer"]
    baseline_model = _default_visual_model(station)
    baseline = ms_per_frame(baseline_model, mujoco.MjData(baseline_model), 5 if quick else 20)
    out["render_ms_per_frame_3cams_default_visual"] = baseline
    out["default_visual_over_ours"] = baseline / out["ours_ms_per_frame_3cams"]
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
