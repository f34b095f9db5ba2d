"""An mp4 of a trial's exterior camera, written with PyAV (H.264, yuv420p)."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from datafarm.errors import InputError, OutputError
from datafarm.rates import F_HZ


def write_mp4(frames: np.ndarray, path: Path, fps: float = F_HZ) -> Path:
    """Write frames (T, H, W, 3) uint8 (H, W even) to `path` via a temporary name and a rename."""
    import av

    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or frames.shape[0] == 0:
        raise InputError(f"write_mp4: expected (T, H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}")
    _, H, W, _ = frames.shape
    if H % 2 or W % 2:
        raise InputError(f"write_mp4: H.264 in yuv420p needs an even size, got {H} x {W}")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(tmp), mode="w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
            stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
            stream.options = {"preset": "veryfast", "crf": "23"}
            for img in frames:
                container.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
            container.mux(stream.encode(None))
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc})") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path
