"""Input health of a step: :class:`StepStatus` flags computed from the inputs in NumPy.

Why: learned odometry fails silently on inputs unlike its training data (a black frame, a
saturated IMU, a dropped frame); a downstream EKF or safety monitor needs to be told.  The
checks are cheap by construction (a few vectorised passes over a sub-sampled image, the
IMU rows of the window) -- ``benchmarks/status_cost.py`` measures them against the step.
Thresholds live in :class:`dbvio_runtime.options.OdometerOptions` (documented there).

What to do with a flag (the README says the same):

* ``FRAME_DROPPED`` / ``IMU_GAP_BRIDGED``: the step is valid but covers a longer / worse-sampled
  interval than training did; expect a larger error, keep going.
* ``IMU_SATURATED``: the inertial input is clipped, the step's motion is under-estimated;
  trust it less (inflate the covariance) and ``reset(keep_pose=True)`` if it persists.
* ``ZERO_VELOCITY``: not a problem -- the IMU and the image agreed that the platform stood still,
  and the step's motion was set to zero instead of the network's (``OdometerOptions.zero_velocity``).
* ``UNDEREXPOSED`` / ``OVEREXPOSED`` / ``TEXTURELESS`` / ``LOW_DEPTH_COVERAGE``: the visual input
  carries little information; the pose rests on the IMU.  After several such steps in a row,
  or after a step was refused (``DbvioRuntimeError``), call ``reset(keep_pose=True)``: the
  recurrent state is cleared and the stream restarts from the last pose, no jump to the origin.
"""

from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from .options import OdometerOptions

__all__ = ["StepStatus", "depth_coverage", "frame_status", "image_status", "imu_status"]

#: at most about this many pixels are looked at per image check (a strided sub-sample)
_MAX_SAMPLES = 4096


class StepStatus(enum.IntFlag):
    """Flags of one step (``StepResult.status``); ``OK`` (0) when none is raised."""

    OK = 0
    IMU_GAP_BRIDGED = enum.auto()  #: an IMU gap longer than ``imu_gap_factor`` x the window's median interval
    IMU_SATURATED = enum.auto()  #: a gyro / accelerometer axis at or beyond the saturation threshold
    FRAME_DROPPED = enum.auto()  #: the frame interval exceeds ``frame_drop_factor`` x the recent median
    LOW_DEPTH_COVERAGE = enum.auto()  #: fewer valid depth pixels than ``min_depth_coverage``
    UNDEREXPOSED = enum.auto()  #: too many near-black pixels
    OVEREXPOSED = enum.auto()  #: too many near-white pixels
    TEXTURELESS = enum.auto()  #: mean absolute image gradient below ``min_texture``
    #: the platform stood still (IMU at rest and the image static, :mod:`dbvio_runtime.zero_velocity`):
    #: the step's motion was set to zero
    ZERO_VELOCITY = enum.auto()


def _stride(h: int, w: int) -> int:
    return max(1, math.ceil(math.sqrt(h * w / _MAX_SAMPLES)))


def image_status(rgb: NDArray[np.float32], opts: "OdometerOptions") -> StepStatus:
    """Exposure and texture of a pre-processed frame ``(3, h, w) = x/255 - 0.5`` (the network's view).

    On a strided sub-sample of at most ~4096 pixels; grey = the channel sum (thresholds scaled to it).
    """
    s = _stride(rgb.shape[1], rgb.shape[2])
    y = rgb[:, ::s, ::s].sum(0)  # 3 x grey, in [-1.5, 1.5]
    n = y.size
    st = StepStatus.OK
    if np.count_nonzero(y <= 3.0 * (opts.dark_level / 255.0 - 0.5)) > opts.max_dark_fraction * n:
        st |= StepStatus.UNDEREXPOSED
    if np.count_nonzero(y >= 3.0 * (opts.bright_level / 255.0 - 0.5)) > opts.max_bright_fraction * n:
        st |= StepStatus.OVEREXPOSED
    grad = (np.abs(y[1:] - y[:-1]).mean() + np.abs(y[:, 1:] - y[:, :-1]).mean()) * (255.0 / 6.0)
    if grad < opts.min_texture:
        st |= StepStatus.TEXTURELESS
    return st


def depth_coverage(depth_m: NDArray[np.floating]) -> float:
    """Fraction of valid (finite, > 0) pixels of a metric depth map, on a strided sub-sample."""
    s = _stride(depth_m.shape[0], depth_m.shape[1])
    d = depth_m[::s, ::s]
    return float(np.count_nonzero(np.isfinite(d) & (d > 0)) / d.size)


def imu_status(rows: NDArray[np.float64], opts: "OdometerOptions") -> StepStatus:
    """Saturation and bridged gaps of the IMU rows ``(n, 7)`` that cover the frame interval."""
    st = StepStatus.OK
    if rows.shape[0] == 0:
        return st
    peak = np.abs(rows[:, 1:7]).max(axis=0).tolist()
    if max(peak[:3]) >= opts.gyro_saturation_rad_s or max(peak[3:]) >= opts.acc_saturation_m_s2:
        st |= StepStatus.IMU_SATURATED
    if rows.shape[0] > 2:
        dt = sorted(np.diff(rows[:, 0]).tolist())
        if dt[-1] > opts.imu_gap_factor * dt[len(dt) // 2]:
            st |= StepStatus.IMU_GAP_BRIDGED
    return st


def frame_status(interval_s: float, recent_intervals: tuple[float, ...], opts: "OdometerOptions") -> StepStatus:
    """``FRAME_DROPPED`` when ``interval_s`` exceeds ``frame_drop_factor`` x the median of the recent ones."""
    if recent_intervals and interval_s > opts.frame_drop_factor * sorted(recent_intervals)[len(recent_intervals) // 2]:
        return StepStatus.FRAME_DROPPED
    return StepStatus.OK
