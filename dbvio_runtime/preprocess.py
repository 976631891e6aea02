"""Frame and depth pre-processing: the one definition shared by training and the runtime.

* RGB: ``uint8 (H, W, 3)`` in **RGB** order -> ``float32 (3, h, w)`` = ``x / 255 - 0.5``,
  resized with ``cv2.INTER_AREA`` to the model's input size.
* Depth: ``float32 (H, W)`` metres -> ``float32 (1, h, w)`` **normalised inverse depth**
  ``d_min / clip(d, d_min, d_max)`` in ``(0, 1]``; holes (0, negative, NaN, Inf) become 0.
  Inverse depth is bounded, emphasises the near field that carries translation, and maps
  the far background (sky, which has no depth) to ~0 without a special case.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import InputError

RGB_SCALE = 1.0 / 255.0
RGB_OFFSET = -0.5


@dataclass(frozen=True)
class DepthNormalisation:
    """How metric depth becomes network input (recorded in the manifest)."""

    min_depth_m: float = 0.5
    max_depth_m: float = 100.0


def _resize(img: NDArray, height: int, width: int) -> NDArray:
    import cv2  # lazy: keeps `import dbvio_runtime` fast

    if img.shape[0] == height and img.shape[1] == width:
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def check_rgb_frame(frame: object, name: str = "frame") -> NDArray[np.uint8]:
    """Validate an ``(H, W, 3) uint8`` RGB frame; raise :class:`InputError` otherwise."""
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise InputError(f"{name}: expected dtype uint8 (RGB, H x W x 3), got {a.dtype}")
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 8 or a.shape[1] < 8:
        raise InputError(f"{name}: expected shape (H, W, 3) with H, W >= 8, got {a.shape}")
    return a


def preprocess_rgb(frame: NDArray[np.uint8], height: int, width: int) -> NDArray[np.float32]:
    """``uint8 (H, W, 3) RGB -> float32 (3, height, width)`` network input."""
    a = _resize(check_rgb_frame(frame), height, width)
    out = a.astype(np.float32)
    out *= np.float32(RGB_SCALE)
    out += np.float32(RGB_OFFSET)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def check_depth_map(depth: object, name: str = "depth") -> NDArray[np.float32]:
    """Validate an ``(H, W)`` float depth map in metres (holes allowed as 0/NaN/Inf)."""
    a = np.asarray(depth)
    if a.dtype.kind != "f":
        raise InputError(f"{name}: expected a float depth map in metres, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2 or a.shape[0] < 8 or a.shape[1] < 8:
        raise InputError(f"{name}: expected shape (H, W) with H, W >= 8, got {a.shape}")
    return a.astype(np.float32, copy=False)


def preprocess_depth(
    depth_m: NDArray[np.floating], height: int, width: int, norm: DepthNormalisation = DepthNormalisation()
) -> NDArray[np.float32]:
    """``float (H, W) metres -> float32 (1, height, width)`` normalised inverse depth."""
    d = check_depth_map(depth_m)
    valid = np.isfinite(d) & (d > 0)
    inv = np.zeros(d.shape, dtype=np.float32)
    inv[valid] = norm.min_depth_m / np.clip(d[valid], norm.min_depth_m, norm.max_depth_m)
    # resize the inverse depth (holes are 0 = "far"), so averaging never invents near depth
    return np.ascontiguousarray(_resize(inv, height, width)[None])
