"""Client-side image resizing in numpy: what the server does to a frame, done before it is sent.

    >>> import numpy as np
    >>> from w2vla_client.images import resize_uint8
    >>> resize_uint8(np.zeros((480, 640, 3), np.uint8), 224).shape
    (224, 224, 3)

The server resizes every view to the model's square size with bilinear interpolation and antialiasing (the
PIL / `torch.nn.functional.interpolate(..., antialias=True)` triangle filter, frames squashed, not cropped) and
rounds back to uint8; a frame already at the size passes through untouched. Doing the same here, once, saves the
bandwidth of the full frame and gives the server the pixels it would have computed itself (to +-1 grey level of
float rounding). Separable: one sparse pass per axis over the few input pixels each output pixel covers, with the
filter taps cached per (input, output) length. No PIL or OpenCV needed.
"""

from __future__ import annotations

import threading
from typing import Dict, Tuple

import numpy as np

_TAPS: Dict[Tuple[int, int], Tuple[np.ndarray, np.ndarray]] = {}
_TAPS_LOCK = threading.Lock()


def _taps(n_in: int, n_out: int) -> Tuple[np.ndarray, np.ndarray]:
    """(index (n_out, k) int, weight (n_out, k) float32) of the antialiased triangle filter along one axis."""
    key = (n_in, n_out)
    got = _TAPS.get(key)
    if got is not None:
        return got
    scale = n_in / n_out
    support_scale = max(scale, 1.0)  # widen the filter when shrinking: that is the antialiasing
    support = 1.0 * support_scale  # the triangle's half-width is 1 input pixel at scale 1
    centers = (np.arange(n_out, dtype=np.float64) + 0.5) * scale
    lo = np.clip((centers - support + 0.5).astype(np.int64), 0, n_in)
    hi = np.clip((centers + support + 0.5).astype(np.int64), 0, n_in)
    k = int(np.max(hi - lo))
    idx = lo[:, None] + np.arange(k)[None, :]  # (n_out, k)
    x = (idx - centers[:, None] + 0.5) / support_scale
    w = np.clip(1.0 - np.abs(x), 0.0, None)
    w[idx >= hi[:, None]] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    idx = np.minimum(idx, n_in - 1)
    got = (idx, w.astype(np.float32))
    with _TAPS_LOCK:
        if len(_TAPS) > 64:
            _TAPS.clear()
        _TAPS[key] = got
    return got


def resize_uint8(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, C) uint8 -> (size, size, C) uint8, bilinear with antialias; the same array when already that size."""
    a = np.asarray(image)
    if a.ndim != 3:
        raise ValueError(f"image: expected (H, W, C), got shape {a.shape}")
    h, w = a.shape[:2]
    if h == size and w == size:
        return a
    iy, wy = _taps(h, size)
    ix, wx = _taps(w, size)
    # Width pass: (H, W, C) -> (H, size, C); then the height pass: -> (size, size, C). One gather + one
    # multiply-add per filter tap (a handful), never a dense (size x W) matrix.
    x = np.zeros((h, size, a.shape[2]), np.float32)
    for j in range(ix.shape[1]):
        x += a[:, ix[:, j], :] * wx[None, :, j, None]
    y = np.zeros((size, size, a.shape[2]), np.float32)
    for j in range(iy.shape[1]):
        y += x[iy[:, j], :, :] * wy[:, j, None, None]
    return np.clip(np.rint(y), 0, 255).astype(np.uint8)


def needs_resize(image: np.ndarray, size: int) -> bool:
    """Worth resizing on the client: not at the size yet, and more pixels than the target (never upsample here)."""
    h, w = np.shape(image)[:2]
    return size > 0 and (h != size or w != size) and h * w > size * size
