"""Frame and depth pre-processing: the one definition shared by training and the runtime.

* RGB: ``uint8 (H, W, 3)`` in **RGB** order -> ``float32 (3, h, w)`` = ``x / 255 - 0.5``,
  resized with ``cv2.INTER_AREA`` to the model's input size.
* Grey frames ``uint8 (H, W)`` / ``(H, W, 1)`` (EuRoC cam0, most VIO rigs) are replicated to
  three channels (:func:`as_rgb_frame`): the network was trained on colour, and R = G = B is
  the colour image a grey sensor would give.
* Depth: ``float32 (H, W)`` metres -> ``float32 (1, h, w)`` **normalised inverse depth**
  ``d_min / clip(d, d_min, d_max)`` in ``(0, 1]``; holes (0, negative, NaN, Inf) become 0.
  :class:`DepthNormalisation` is the one definition: training reads it from its config and
  records it in the checkpoint, export copies it into the manifest, the runtime reads it from
  there; :func:`preprocess_depth` has no default for it, so no caller can silently use another.
  Inverse depth is bounded, emphasises the near field that carries translation, and maps
  the far background (sky, which has no depth) to ~0 without a special case.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .errors import InputError

RGB_SCALE = 1.0 / 255.0
RGB_OFFSET = -0.5


@dataclass(frozen=True)
class DepthNormalisation:
    """How metric depth becomes network input (recorded in the manifest).

    The field values are the training configs' standard ones (``[data] depth_min_m`` /
    ``depth_max_m``); a model's own are in its manifest (``Manifest.depth_normalisation``).
    """

    min_depth_m: float = 0.5
    max_depth_m: float = 100.0
    #: median of the valid (non-zero) normalised inputs over the training frames, recorded by training
    #: (``dbvio_train.data.rig``): a relative-depth network's output has no scale, so the runtime
    #: scales it to this median (see :mod:`dbvio_runtime.depth`).  A statistic of the data, not of
    #: the formula: it does not take part in equality.
    train_median_input: float | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        lo, hi = float(self.min_depth_m), float(self.max_depth_m)
        if not (0 < lo < hi < float("inf")):
            raise InputError(f"depth normalisation needs 0 < min_depth_m < max_depth_m, got {lo}, {hi}")
        m = self.train_median_input
        if m is not None and not (isinstance(m, (int, float)) and 0 < float(m) <= 1):
            raise InputError(f"train_median_input must be in (0, 1], got {m!r}")

    def to_dict(self) -> dict[str, float]:
        d = {"min_depth_m": float(self.min_depth_m), "max_depth_m": float(self.max_depth_m)}
        if self.train_median_input is not None:
            d["train_median_input"] = float(self.train_median_input)
        return d

    def inverse(self, depth_m: NDArray[np.floating]) -> NDArray[np.float32]:
        """Metres -> normalised inverse depth ``d_min / clip(d, d_min, d_max)``; holes -> 0."""
        d = np.asarray(depth_m, dtype=np.float32)
        # whole-array passes into one buffer (2.4x faster than gathering the valid pixels at 384 x 768);
        # holes computed as NaN/Inf/garbage here are overwritten with 0 below
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = np.clip(d, self.min_depth_m, self.max_depth_m)
            np.divide(np.float32(self.min_depth_m), inv, out=inv)
        hole = ~(d > 0)  # NaN, 0 and negatives
        hole |= d == np.inf
        inv[hole] = 0.0
        return inv


def _resize(img: NDArray, height: int, width: int) -> NDArray:
    if img.shape[0] == height and img.shape[1] == width:
        return img  # a camera at the model's size never loads OpenCV for this (~15 MB of libraries)
    import cv2  # lazy: keeps `import dbvio_runtime` fast

    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def check_rgb_frame(frame: object, name: str = "frame") -> NDArray[np.uint8]:
    """Validate an ``(H, W, 3) uint8`` RGB frame; raise :class:`InputError` otherwise."""
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise InputError(f"{name}: expected dtype uint8 (RGB, H x W x 3), got {a.dtype}")
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 8 or a.shape[1] < 8:
        raise InputError(f"{name}: expected shape (H, W, 3) with H, W >= 8, got {a.shape}")
    return a


def as_rgb_frame(frame: object, name: str = "frame") -> NDArray[np.uint8]:
    """A uint8 frame as ``(H, W, 3)``: grey ``(H, W)`` / ``(H, W, 1)`` is replicated; others pass unchanged.

    Only the channel count is adapted: dtype and size rules stay :func:`check_rgb_frame`'s.
    """
    a = np.asarray(frame)
    if a.dtype == np.uint8 and (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 1)):
        g = a.reshape(a.shape[0], a.shape[1])
        return np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
    return a


def preprocess_rgb(frame: NDArray[np.uint8], height: int, width: int) -> NDArray[np.float32]:
    """``uint8 (H, W, 3) RGB -> float32 (3, height, width)`` network input."""
    a = _resize(check_rgb_frame(frame), height, width)
    out = np.empty((3, height, width), dtype=np.float32)
    np.copyto(out, a.transpose(2, 0, 1), casting="unsafe")  # HWC uint8 -> CHW float32 in one pass
    out *= np.float32(RGB_SCALE)
    out += np.float32(RGB_OFFSET)
    return out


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
    depth_m: NDArray[np.floating], height: int, width: int, norm: DepthNormalisation
) -> NDArray[np.float32]:
    """``float (H, W) metres -> float32 (1, height, width)`` normalised inverse depth (``norm``: the model's)."""
    if not isinstance(norm, DepthNormalisation):
        raise InputError(f"preprocess_depth: norm must be the model's DepthNormalisation, got {type(norm).__name__}")
    inv = norm.inverse(check_depth_map(depth_m))
    # resize the inverse depth (holes are 0 = "far"), so averaging never invents near depth
    return np.ascontiguousarray(_resize(inv, height, width)[None])
