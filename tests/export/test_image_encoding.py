"""The PNG frames and image statistics of the dataset writer against plain references."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from datafarm.export.lerobot import _image_stats, encode_png


def _frames(seed: int, t: int = 7) -> np.ndarray:
    rng = np.random.default_rng(seed)
    smooth = np.linspace(0, 255, 320)[None, :, None] * np.ones((t, 180, 1, 3))  # rendered-like ramps
    noise = rng.integers(0, 40, size=(t, 180, 320, 3))
    return np.clip(smooth + noise, 0, 255).astype(np.uint8)  # (T, H, W, 3)


def test_png_frames_decode_to_the_same_pixels():
    for img in _frames(0, 3):
        back = np.asarray(Image.open(io.BytesIO(encode_png(img))))
        assert back.dtype == np.uint8 and np.array_equal(back, img)


def test_image_stats_match_float64_numpy():
    images = _frames(1, 150)
    stats = _image_stats(images)
    idx = np.round(np.linspace(0, len(images) - 1, 100)).astype(int)  # lerobot's sample: 100 of 150
    x = images[idx].astype(np.float64) / 255.0
    for key, ref in (("min", x.min((0, 1, 2))), ("max", x.max((0, 1, 2))), ("mean", x.mean((0, 1, 2))),
                     ("std", x.std((0, 1, 2)))):  # fmt: skip
        assert stats[key].shape == (3, 1, 1)
        np.testing.assert_allclose(stats[key].ravel(), ref, rtol=1e-10, atol=1e-15, err_msg=key)
    assert stats["count"].tolist() == [100]
