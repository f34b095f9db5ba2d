"""Offscreen rendering of the station's three cameras at DROID's 180 x 320 RGB.

One `mujoco.Renderer` (one OpenGL context and offscreen buffer) is created per
`CameraRenderer` and reused for every camera and frame; creating a renderer costs far more
than a frame. MUJOCO_GL is chosen by `datafarm/__init__.py` (EGL unless the user set one).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import mujoco
import numpy as np
from PIL import Image

from datafarm.errors import InputError
from datafarm.sim.station import CAMERAS, IMAGE_HEIGHT, IMAGE_WIDTH


def _use_requested_gl_backend() -> None:
    """Make mujoco.Renderer use the OpenGL backend that MUJOCO_GL names (egl or osmesa).

    MuJoCo picks its backend once, when `mujoco` is first imported. A program that imports
    `mujoco` before `datafarm` (which sets MUJOCO_GL=egl) would otherwise be stuck with GLFW,
    which needs a display. We only switch the renderer module's context class; nothing else.
    """
    from mujoco.rendering.classic import gl_context

    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        return
    if getattr(gl_context, "GLContext", None) is not GLContext:
        gl_context.GLContext = GLContext


class CameraRenderer:
    """Renders named cameras of `model` to uint8 RGB arrays (height, width, 3).

    Use as a context manager (or call `close()`) to free the OpenGL context.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: Sequence[str] = CAMERAS,
        height: int = IMAGE_HEIGHT,
        width: int = IMAGE_WIDTH,
    ) -> None:
        for name in cameras:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
                raise InputError(f"camera {name!r} is not in the model")
        self.cameras = tuple(cameras)
        self.height, self.width = height, width
        _use_requested_gl_backend()
        self._renderer = mujoco.Renderer(model, height=height, width=width)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One image per camera, name -> (H, W, 3) uint8, for the state in `data` (kinematics current)."""
        images = {}
        for name in self.cameras:
            self._renderer.update_scene(data, camera=name)
            images[name] = self._renderer.render()  # a fresh array each call
        return images

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> CameraRenderer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def tile(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images (H, W, 3) side by side with a `gap`-pixel white border between them: (H, n*W + (n-1)*gap, 3)."""
    if not images:
        raise InputError("tile: no images given")
    h = images[0].shape[0]
    for i, img in enumerate(images):
        if img.ndim != 3 or img.shape[0] != h or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(f"tile: image {i} has shape {img.shape} / {img.dtype}, want ({h}, W, 3) uint8")
    spacer = np.full((h, gap, 3), 255, dtype=np.uint8)
    parts: list[np.ndarray] = []
    for i, img in enumerate(images):
        parts += [spacer, img] if i else [img]
    return np.concatenate(parts, axis=1)


def save_png(image: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write an (H, W, 3) uint8 image to `path` atomically (temporary name, then rename)."""
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot write {out}: cannot create folder {out.parent}: {exc}") from exc
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        Image.fromarray(image).save(tmp, format="PNG")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def station_views(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The three DROID cameras of a station, tiled left to right: exterior 1, exterior 2, wrist."""
    with CameraRenderer(model) as renderer:
        images = renderer.render(data)
    return tile([images[name] for name in CAMERAS])
