"""Policy-side image preprocessing, as openpi's DROID client does it before every request.

openpi `examples/droid/main.py` (commit 326195c) sends `image_tools.resize_with_pad(img, 224,
224)` of the exterior and the wrist image; openpi-client's `image_tools.resize_with_pad`
(openpi-client 0.1.2) replicates `tf.image.resize_with_pad` with PIL: the image is scaled by
1 / max(w / W, h / H), each side truncated to an integer (`int`), with PIL's bilinear filter,
and pasted onto a black W x H canvas at offsets int((W - w') / 2), int((H - h') / 2). An
image already W x H is returned as it is. A 180 x 320 DROID image becomes 126 x 224 inside
the 224 x 224 frame, 49 black rows above it and 49 below.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from datafarm.errors import InputError

POLICY_IMAGE_SIZE = 224  # openpi's DROID example: resize_with_pad(..., 224, 224)


def padded_size(height: int, width: int, out_h: int, out_w: int) -> tuple[int, int, int, int]:
    """(h', w', top, left): the resized image's size and its offset in the out_h x out_w canvas."""
    ratio = max(width / out_w, height / out_h)
    h, w = int(height / ratio), int(width / ratio)
    return h, w, max(0, int((out_h - h) / 2)), max(0, int((out_w - w) / 2))


def resize_with_pad(
    image: np.ndarray, out_h: int = POLICY_IMAGE_SIZE, out_w: int = POLICY_IMAGE_SIZE
) -> np.ndarray:
    """One uint8 RGB image (H, W, 3) -> (out_h, out_w, 3), aspect kept, zero padding (module docstring)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(
            f"resize_with_pad: expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}"
        )
    height, width = image.shape[:2]
    if (height, width) == (out_h, out_w):
        return image
    h, w, top, left = padded_size(height, width, out_h, out_w)
    resized = np.asarray(Image.fromarray(image).resize((w, h), resample=Image.Resampling.BILINEAR))
    out = np.zeros((out_h, out_w, 3), dtype=np.uint8)
    out[top : top + h, left : left + w] = resized
    return out
