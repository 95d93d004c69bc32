"""Image resizing shared by every format (numpy, CPU): colour, depth and labels.

One method per kind, used by :class:`~sgtool.data.base.FileSequence` for every reader, so SLAM,
eval and the tools see the same pixels:

- colour: :func:`area_resize` (area interpolation when shrinking, bilinear when enlarging);
- depth: :func:`downscale_depth` (block mean of valid depths at integer factors, no samples
  across depth edges; nearest otherwise);
- labels (and depth at other factors): :func:`nearest_resize` (pixel-centre nearest sample).

Pixel centres sit at integer coordinates (``sgtool.geometry.camera``): destination pixel u
covers source ``[u * W / w, (u + 1) * W / w)``.
"""

from __future__ import annotations

import cv2
import numpy as np

#: a block whose valid depths spread more than this fraction of their mean is a depth edge
EDGE_SPREAD = 0.05


def nearest_resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize sampling at the destination pixel centres; never blends values.

    Destination (u, v) reads source ``floor((u + 0.5) * W / w)`` (cv2's ``INTER_NEAREST`` picks
    the top-left source pixel instead, shifting the image by half a block). The coordinate is
    computed in float32 as SLAM always has; a centre exactly on a source border (only at
    non-integer factors) goes whichever way that rounding takes it.

    Args:
        img: [H, W] or [H, W, C], any dtype.
        width, height: destination size in pixels.

    Returns:
        [height, width(, C)] of ``img``'s dtype (``img`` itself when the size already matches).
    """
    h0, w0 = img.shape[:2]
    if (h0, w0) == (height, width):
        return img
    xs = (np.arange(width, dtype=np.float32) + 0.5) * (w0 / width) - 0.5
    ys = (np.arange(height, dtype=np.float32) + 0.5) * (h0 / height) - 0.5
    cols = np.clip(np.floor(xs + 0.5).astype(np.int64), 0, w0 - 1)
    rows = np.clip(np.floor(ys + 0.5).astype(np.int64), 0, h0 - 1)
    return img[rows[:, None], cols[None, :]]


def area_resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Colour resize: area interpolation when shrinking, bilinear when enlarging.

    Args:
        img: [H, W, 3] float32 in [0, 1].

    Returns:
        [height, width, 3] float32 (``img`` itself when the size already matches).
    """
    h0, w0 = img.shape[:2]
    if (h0, w0) == (height, width):
        return img
    interp = cv2.INTER_AREA if width <= w0 and height <= h0 else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def downscale_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Depth resize without invented surfaces.

    At an integer factor k (the same along both axes) each destination pixel is the mean of its
    k x k block's valid depths, or 0 (invalid) where fewer than half the block is valid or the
    block spans a depth edge (valid depths spread more than ``EDGE_SPREAD`` of their mean): no
    flying pixels between foreground and background. At other factors: :func:`nearest_resize`.

    Args:
        depth: [H, W] float32 metres, 0 = invalid (finite, non-negative).
        width, height: destination size in pixels.

    Returns:
        [height, width] float32 metres, 0 = invalid (``depth`` itself when the size matches).
    """
    h, w = depth.shape
    dw, dh = width, height
    if (h, w) == (dh, dw):
        return depth
    if h % dh == 0 and w % dw == 0 and h // dh == w // dw:
        k = h // dh
        blocks = depth.reshape(dh, k, dw, k).transpose(0, 2, 1, 3).reshape(dh, dw, k * k)
        valid = blocks > 0
        n = valid.sum(-1)
        mean = np.where(n > 0, blocks.sum(-1) / np.maximum(n, 1), 0.0)
        hi = np.where(valid, blocks, -np.inf).max(-1)
        lo = np.where(valid, blocks, np.inf).min(-1)
        ok = (n * 2 > k * k) & (hi - lo <= EDGE_SPREAD * np.maximum(mean, 1e-6))
        return np.where(ok, mean, 0.0).astype(np.float32)
    return nearest_resize(depth, dw, dh)
