"""Degrade the renderer's perfect metric depth towards what a monocular depth network gives.

The paper feeds Metric3D depth; the synthetic world renders exact depth.  Training on exact
depth alone would overfit to a signal deployment never sees, so :class:`DepthDegradation`
optionally adds, in this order:

1. **max range** -- depth beyond ``max_range_m`` becomes a hole (0: no measurement);
2. **multiplicative noise** -- ``d * exp(noise_sigma * N(0, 1))`` per pixel (log-normal, so
   depth stays positive; ``noise_sigma`` is the standard deviation of ``log(d_out / d)``);
3. **relative scale** -- one unknown factor per *sequence*, log-uniform in
   ``relative_scale_range`` (scale-only / relative depth, as a network without metric scale);
4. **holes** -- ``hole_fraction`` of the valid pixels set to 0, as single pixels
   (``hole_blob_px = 0``) or as blobs of about ``hole_blob_px`` pixels radius (smoothed noise
   thresholded at its quantile, so the fraction is met exactly up to ties).

Existing holes (0 / NaN / Inf) stay holes (0).  Everything is a pure function of
``(depth, config, seed, frame_index)``: the scale from ``seed`` alone, the noise and holes
from ``(seed, frame_index)``, so a sequence re-renders bit-identically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dbvio_runtime.errors import InputError

_SCALE_STREAM = 0x5CA1E
_FRAME_STREAM = 0xDE97


@dataclass(frozen=True)
class DepthDegradation:
    """How to degrade metric depth (all off by default: :attr:`is_identity`)."""

    relative_scale_range: tuple[float, float] = (1.0, 1.0)  # per-sequence factor, log-uniform
    noise_sigma: float = 0.0  # std of log(d_out / d)
    hole_fraction: float = 0.0  # share of valid pixels turned into holes, [0, 1)
    hole_blob_px: float = 0.0  # 0: independent pixels; > 0: blob radius (px)
    max_range_m: float | None = None  # beyond: hole

    def __post_init__(self) -> None:
        lo, hi = (float(x) for x in self.relative_scale_range)
        if not (0 < lo <= hi) or not np.isfinite(hi):
            raise InputError(f"relative_scale_range must be 0 < lo <= hi, got {self.relative_scale_range}")
        if not (self.noise_sigma >= 0 and np.isfinite(self.noise_sigma)):
            raise InputError(f"noise_sigma must be finite and >= 0, got {self.noise_sigma}")
        if not 0 <= self.hole_fraction < 1:
            raise InputError(f"hole_fraction must be in [0, 1), got {self.hole_fraction}")
        if not self.hole_blob_px >= 0:
            raise InputError(f"hole_blob_px must be >= 0, got {self.hole_blob_px}")
        if self.max_range_m is not None and not self.max_range_m > 0:
            raise InputError(f"max_range_m must be > 0 or None, got {self.max_range_m}")

    @property
    def is_identity(self) -> bool:
        return (tuple(self.relative_scale_range) == (1.0, 1.0) and self.noise_sigma == 0
                and self.hole_fraction == 0 and self.max_range_m is None)


def sequence_depth_scale(deg: DepthDegradation, seed: int) -> float:
    """The per-sequence unknown scale factor (log-uniform in ``relative_scale_range``)."""
    lo, hi = (float(x) for x in deg.relative_scale_range)
    if lo == hi:
        return lo
    u = np.random.default_rng([int(seed) & 0xFFFFFFFF, _SCALE_STREAM]).uniform()
    return float(np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))))


def _hole_mask(valid: NDArray[np.bool_], deg: DepthDegradation, rng: np.random.Generator) -> NDArray[np.bool_]:
    noise = rng.standard_normal(valid.shape).astype(np.float32)
    if deg.hole_blob_px > 0:
        import cv2

        noise = cv2.GaussianBlur(noise, (0, 0), sigmaX=float(deg.hole_blob_px), borderType=cv2.BORDER_REFLECT)
    n_valid = int(np.count_nonzero(valid))
    n_holes = int(round(deg.hole_fraction * n_valid))
    mask = np.zeros(valid.shape, dtype=bool)
    if n_holes == 0:
        return mask
    vals = noise[valid]
    # the n_holes largest values among the valid pixels (argpartition: exact count, no ties issue)
    pick = np.argpartition(vals, -n_holes)[-n_holes:]
    idx = np.flatnonzero(valid.ravel())[pick]
    mask.ravel()[idx] = True
    return mask


def degrade_depth(depth_m: ArrayLike, deg: DepthDegradation, seed: int, frame_index: int) -> NDArray[np.float32]:
    """Apply ``deg`` to one ``(H, W)`` depth map (metres) -> float32 depth, holes 0.

    The identity configuration returns the input unchanged (as float32), bit for bit.
    """
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise InputError(f"depth must be (H, W), got {d.shape}")
    d = d.astype(np.float32, copy=False)
    if deg.is_identity:
        return d
    valid = np.isfinite(d) & (d > 0)
    if deg.max_range_m is not None:
        valid &= d <= np.float32(deg.max_range_m)
    out = np.where(valid, d, np.float32(0)).astype(np.float64)
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, _FRAME_STREAM, int(frame_index)])
    if deg.noise_sigma > 0:
        out *= np.exp(deg.noise_sigma * rng.standard_normal(d.shape))
    out *= sequence_depth_scale(deg, seed)
    if deg.hole_fraction > 0:
        out[_hole_mask(valid, deg, rng)] = 0.0
    return out.astype(np.float32)
