"""Camera frames as mp4 video through PyAV: the encoder settings, encoding to bytes, decoding.

The LeRobot layout (`--format lerobot`) stores each camera of each episode as one mp4 file, as
LeRobot's own DROID port does (`examples/port_datasets/droid_rlds/port_droid.py`, dtype
"video"). LeRobot encodes with libsvtav1 (crf 30, gop 2); here the default is H.264 (libx264,
which PyAV's wheels ship): every reader's FFmpeg decodes it, and it is fast to encode.

Measured on 300 rendered frames of the station's exterior camera (180 x 320, `sort` scene, arm
moving; PyAV 18.1.1, 2 shared cores; `bench/bench_video.py` measures the same per episode):

    settings                         kB/frame  encode ms/frame  decode ms/frame  PSNR dB
    PNG in parquet (level 2)            17.9        3.06             -            lossless
    libx264 veryfast crf 20 gop 15 bf 0  1.23        0.76            0.31          34.3
    libx264 ultrafast crf 23 gop 2       4.51        0.87            0.65          34.3
    libx264 veryfast crf 23 gop 15       0.87        1.28            0.28          33.8
    libsvtav1 preset 8 crf 30 gop 2      2.22        5.85            0.45          34.1

The error floor (about 34 dB whatever the crf) is yuv420p's chroma subsampling at colour edges
(the largest single-pixel errors, 150+ levels, sit on object outlines); the mean absolute error
is about 2 levels of 255. yuv420p is what LeRobot writes and what every decoder takes.
gop 15 (a key frame every second at 15 Hz) bounds a random read to 14 frames decoded first; no
B-frames keep presentation order equal to decoding order.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from datafarm.errors import ConfigError, DataError

# How far decoded frames may lie from the rendered ones with the default settings (a test
# asserts both on rendered frames): mean absolute error in levels of 255, and PSNR in dB.
MAX_MEAN_ABS_ERROR = 3.0
MIN_PSNR_DB = 32.0


@dataclass(frozen=True)
class VideoConfig:
    """mp4 encoder settings. codec: an FFmpeg encoder PyAV ships (libx264, libsvtav1, ...).

    crf: constant rate factor (quality; lower is better and larger). preset: the encoder's speed
    preset (libx264: ultrafast..veryslow; libsvtav1: 0..13). gop: frames between key frames.
    b_frames: B-frames (libx264's "bf"); 0 keeps decoding order equal to presentation order.
    pix_fmt: the stored pixel format (yuv420p: what LeRobot writes and every decoder reads).
    """

    codec: str = "libx264"
    crf: int = 20
    preset: str = "veryfast"
    gop: int = 15
    b_frames: int = 0
    pix_fmt: str = "yuv420p"

    def __post_init__(self) -> None:
        if not 0 <= self.crf <= 63:
            raise ConfigError(f"VideoConfig.crf must be in [0, 63], got {self.crf}")
        if self.gop < 1 or self.b_frames < 0:
            raise ConfigError(f"VideoConfig: gop >= 1 and b_frames >= 0, got {self.gop}, {self.b_frames}")
        import av

        try:
            av.codec.Codec(self.codec, "w")
        except Exception:  # PyAV raises its own UnknownCodecError
            raise ConfigError(f"VideoConfig.codec: this PyAV build has no encoder {self.codec!r}") from None

    def options(self) -> dict[str, str]:
        """The encoder's private options."""
        opts = {"crf": str(self.crf), "preset": self.preset}
        if self.codec in ("libx264", "h264", "libx265", "hevc"):
            opts["bf"] = str(self.b_frames)
        return opts


def encode_mp4(frames: np.ndarray, fps: int, cfg: VideoConfig) -> bytes:
    """frames: (T, H, W, 3) uint8 RGB -> one mp4 file's bytes, frame k at pts k / fps."""
    import av

    _, H, W, C = frames.shape
    assert C == 3 and frames.dtype == np.uint8, (frames.shape, frames.dtype)
    sink = io.BytesIO()
    with av.open(sink, "w", format="mp4") as container:
        stream = container.add_stream(cfg.codec, rate=fps)
        assert isinstance(stream, av.VideoStream)
        stream.width, stream.height, stream.pix_fmt = W, H, cfg.pix_fmt
        stream.codec_context.gop_size = cfg.gop
        stream.options = dict[str, object](cfg.options())
        for img in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        container.mux(stream.encode())
    return sink.getvalue()


def decode_mp4(data: bytes | str, where: str = "video") -> np.ndarray:
    """An mp4 file (its bytes or its path) -> its frames (T, H, W, 3) uint8 RGB, in order.

    DataError naming `where` when the file cannot be decoded.
    """
    import av

    try:
        with av.open(io.BytesIO(data) if isinstance(data, bytes) else data, "r") as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    except (av.FFmpegError, OSError, IndexError) as exc:
        raise DataError(f"{where}: cannot be decoded as video ({exc})") from None
    if not frames:
        raise DataError(f"{where}: holds no video frames")
    return np.stack(frames)


def video_feature_info(cfg: VideoConfig, shape: tuple[int, int, int], fps: int) -> dict[str, Any]:
    """The `info` entry of a video feature in meta/info.json, as LeRobot v3.0 writes it
    (`get_video_info`: the stream's size, codec, pixel format, fps, channels, no audio)."""
    import av

    return {
        "video.height": shape[0],
        "video.width": shape[1],
        "video.codec": av.codec.Codec(cfg.codec, "w").canonical_name,
        "video.pix_fmt": cfg.pix_fmt,
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": shape[2],
        "has_audio": False,
    }


def frame_error(decoded: np.ndarray, rendered: np.ndarray) -> tuple[float, float]:
    """(mean absolute error in levels, PSNR in dB) of decoded against rendered frames (same shape)."""
    d = decoded.astype(np.float64) - rendered.astype(np.float64)
    mse = float(np.mean(d**2))
    psnr = float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)
    return float(np.mean(np.abs(d))), psnr


__all__ = [
    "MAX_MEAN_ABS_ERROR",
    "MIN_PSNR_DB",
    "VideoConfig",
    "decode_mp4",
    "encode_mp4",
    "frame_error",
    "video_feature_info",
]
