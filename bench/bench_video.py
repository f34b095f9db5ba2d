"""Video against PNG-in-parquet: bytes and encode seconds per episode of the dataset writer.

One episode of the station's three cameras (180 x 320 RGB, `sort` scene, the arm moving; 80 s
= 1,200 frames, 150 with --quick) is rendered once, then written as both formats in the same
run, each timed as the writer does its expensive half (`prepare_episode`: PNG encoding, or mp4
encoding through PyAV, and the statistics) and its commit (`add_prepared`):
- the "openpi" format (LeRobot v2.1, PNG frames inside the parquet file): the baseline;
- the "lerobot" format (LeRobot v3.0, one mp4 per camera, `VideoConfig()` defaults);
- figures: MB per episode on disk, encode seconds per episode, their ratios (video / PNG), and
  the decoded frames' mean absolute error and PSNR against the rendered ones.

    .venv/bin/python -m bench --only bench_video [--quick]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

import datafarm  # noqa: F401  (sets MUJOCO_GL before the renderer is made)
from datafarm.export.formats import spec_for
from datafarm.export.lerobot import IMAGE_KEYS, LeRobotWriter, prepare_episode
from datafarm.export.video import decode_mp4, frame_error
from datafarm.reference.episode import Episode
from datafarm.robot import HOME
from datafarm.sim.recorder import IMAGE_FEATURES
from datafarm.sim.render import CameraRenderer
from datafarm.sim.station import Station
from datafarm.tasks.scenes import sample_scene


def render_episode(frames: int) -> tuple[Episode, dict[str, np.ndarray]]:
    """An episode of `frames` frames whose arm sweeps smoothly, and its three cameras' images."""
    station = Station(sample_scene("sort", 0).objects)
    t = np.arange(frames) / 15.0
    q = HOME + 0.3 * np.sin(0.4 * t[:, None] + np.arange(7))  # (T, 7)
    images: dict[str, list[np.ndarray]] = {k: [] for k in IMAGE_KEYS}
    with CameraRenderer(station.model) as renderer:
        for qk in q:
            station.data.qpos[:7] = qk
            mujoco.mj_forward(station.model, station.data)
            for cam, img in renderer.render(station.data).items():
                images[IMAGE_FEATURES[cam]].append(img)
    vel = np.clip(np.diff(q, axis=0, append=q[-1:]) / 0.2, -1.0, 1.0)
    g = (np.sin(0.3 * t) > 0).astype(float)
    ep = Episode(q, g, t, "put the toys in the bowls", "bench:ep000000", np.zeros((frames, 6)),
                 np.concatenate([vel, g[:, None]], axis=1))  # fmt: skip
    return ep, {k: np.stack(v) for k, v in images.items()}


def _size_mb(root: Path) -> float:
    return (
        sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and p.suffix in (".parquet", ".mp4"))
        / 1e6
    )


def write_timed(fmt: str, ep: Episode, images: dict[str, np.ndarray], root: Path) -> dict[str, float]:
    """Encode seconds (prepare + commit) and MB on disk of one episode in format `fmt`."""
    spec = spec_for(fmt, IMAGE_KEYS, source_prefix="bench")
    writer = LeRobotWriter(root, spec)
    start = time.perf_counter()
    prepared = prepare_episode(ep, images, spec)
    encoded = time.perf_counter()
    writer.add_prepared([prepared])
    done = time.perf_counter()
    return {
        "encode_s": encoded - start,
        "commit_s": done - encoded,
        "total_s": done - start,
        "mb": _size_mb(root),
    }


def run(quick: bool = False) -> dict[str, float]:
    frames = 150 if quick else 1200
    ep, images = render_episode(frames)
    with tempfile.TemporaryDirectory() as tmp:
        png = write_timed("openpi", ep, images, Path(tmp) / "png")
        video = write_timed("lerobot", ep, images, Path(tmp) / "video")
        wrist = Path(tmp) / "video/videos/observation.images.wrist_left/chunk-000/file-000.mp4"
        start = time.perf_counter()
        back = decode_mp4(str(wrist))
        decode_ms = 1e3 * (time.perf_counter() - start) / frames
    mae, psnr = frame_error(back, images["wrist_image_left"])
    figures = {
        "frames_per_episode": float(frames),
        "png_mb_per_episode": png["mb"],
        "video_mb_per_episode": video["mb"],
        "size_ratio_video_over_png": video["mb"] / png["mb"],
        "png_write_s_per_episode": png["total_s"],
        "video_write_s_per_episode": video["total_s"],
        "write_time_ratio_video_over_png": video["total_s"] / png["total_s"],
        "video_decode_ms_per_frame_one_camera": decode_ms,
        "video_mean_abs_error_levels": mae,
        "video_psnr_db": psnr,
    }
    print(f"one episode, {frames} frames x 3 cameras (180 x 320)")
    for name, fig in (("PNG in parquet", png), ("mp4 video     ", video)):
        print(f"  {name}: {fig['mb']:7.2f} MB  {fig['total_s']:6.2f} s (encode {fig['encode_s']:.2f} s)")
    print(f"  video / PNG   : size {figures['size_ratio_video_over_png']:.3f}  "
          f"write time {figures['write_time_ratio_video_over_png']:.3f}")  # fmt: skip
    print(f"  decode {decode_ms:.2f} ms/frame (1 camera); vs rendered: MAE {mae:.2f}, PSNR {psnr:.1f} dB")
    return figures
