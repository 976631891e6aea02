"""Zero-velocity detection: the platform stands still, so the step's motion is zero (a ZUPT).

Why: a learned odometer trained on moving platforms invents motion when nothing moves (the demo's
car model estimated 5-8 m/s during a 2.6 s stop), and standing still is the first thing a robotics
user checks.  Classical VIO treats it as a measurement: OpenVINS's zero-velocity update accepts
"still" when the IMU agrees with rest *and* the tracked features barely move (its
``zupt_max_disparity``).  Neither alone is enough: an IMU cannot tell rest from constant velocity
(both read gravity only, no rotation), and image motion is small when the scene is far away or the
frames are noisy.  So a step is still when all three hold:

* gyro: the norm of the mean angular rate over the frame interval (the rotation over the interval
  divided by its length) is below ``zupt_max_gyro_rad_s``.  The mean first, then the norm: a
  hovering MAV's rotor vibration and the gyro's white noise are zero-mean and average out, while the
  mean of the norms adds them up (the first version of this test: a hover's 0.03-0.04 rad/s of mean
  norm never passed its 0.02, so the detector never fired in a hover).  A constant gyro bias does not
  average out; the threshold leaves room for a MEMS unit's turn-on bias (the demo MAV's ADIS16448
  unit reads 0.014 rad/s median at rest);
* accelerometer: the norm of the mean specific force differs from gravity by less than
  ``zupt_max_acc_deviation_m_s2`` (no linear acceleration along gravity; across it the norm grows
  only as a^2 / 2g, so gentle horizontal acceleration, below ~1 m/s^2, is left to the image test --
  without an attitude the IMU cannot tell a tilt from an acceleration);
* image: the 90th percentile of the displacement of up to 64 corners tracked from the previous
  frame to this one (pyramidal Lucas-Kanade on the frame shrunk to :data:`TRACK_WIDTH_PX`) is below
  ``zupt_max_disparity_px``.  A high percentile, not the median: while driving, the median corner
  can sit on the distant horizon and barely move, the near ones do not.  Or, for a noisy sensor, the
  same over a longer baseline (:class:`StillRun`): once the IMU has agreed with rest for
  ``zupt_anchor_min_frames`` frames, the corners are tracked from the frame where that agreement
  began, against the looser ``zupt_max_anchor_disparity_px``.  Sensor noise makes corners jitter
  by the same amount over any baseline (0.34 px median between two frames of the wide world's
  standing car, above the one-frame test's 0.2 px), while motion adds up with the baseline: over 8
  frames a car at 0.3-3 m/s moved its corners by >= 0.5 px in the same set.  The anchor restarts at
  the previous frame whenever the long test fails, so a platform cruising at constant velocity (the
  IMU's rest) never accumulates a stale baseline, and a stop is caught within a few frames.  The
  long test's 6 frames and 0.5 px were chosen with ``benchmarks/zupt_tuning.py`` (a grid of 3-6
  frames and 0.3-0.6 px): on the wide world's held-out stop it catches 69 % of the still intervals
  against 31 % for the one-frame test, without zeroing more true motion there or on the MAV demo's
  sequences, and 0.06 m more over the car demos' 8 400 intervals.

The image test (the only one that costs time: 0.58 ms at 64 x 128, 1.19 ms when the long baseline's
runs too, on a 2-vCPU AVX-512 Xeon, ``benchmarks/status_cost.py``; 2.7 / 5.6 ms at 256 x 512, where
tracking at the input size had cost 6.6 ms against 3.0 for the one test) runs only when the IMU test passes,
and the long one at most every ``zupt_anchor_min_frames - 1`` steps while the platform cruises.
The defaults were first set on the synthetic world's car, MAV and hand-held motion, rendered
clean and with the wide world's imaging noise (2 064 still and 8 336 moving frame intervals): they
flagged 94 % of the still intervals and zeroed 1.87 m of true motion in all (159 of the moving
intervals, all slower than 1.14 m/s: the crawl into and out of a stop).  The gyro statistic and its
0.03 rad/s were then chosen with ``benchmarks/zupt_tuning.py`` on the car and MAV demos' held-out,
OOD and standing-still sequences (10 120 intervals, 1 485 still; the MAV's hovers among them): the
MAV's still intervals caught rose from 43 % to 84 % (the rest are the OOD imaging set's, where the
noisy frames fail the image test, as they should), the true motion zeroed from 0.45 to 0.62 m in
all (``benchmarks/results/zupt-tuning-demo-heldout.json``).  The accelerometer test is loose on purpose (0.25
m/s^2): a first setting of 0.05 m/s^2 caught only 22 % of the demo's still intervals, whose IMU has
a 0.05 m/s^2 bias per axis; without any accelerometer test the same set zeroes 2.6 m at up to 1.1
m/s, so the image test does most of the work.  A still step keeps the pose (identity motion, no growth
of the pose covariance) and raises ``StepStatus.ZERO_VELOCITY``; the network still runs, so its
recurrent state follows the stream.  Turn it off with ``OdometerOptions(zero_velocity=False)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .imu import GRAVITY_M_S2

if TYPE_CHECKING:
    from .options import OdometerOptions

__all__ = ["TRACK_WIDTH_PX", "StillRun", "corner_disparity_px", "corner_tracks", "detect_still", "image_tracks",
           "imu_still", "imu_statistics", "is_still", "track_shape", "track_image", "tracks_disparity_px"]

#: corners tracked for the image test, and the fewest that must track for it to say "still"
_MAX_CORNERS = 64
_MIN_TRACKED = 8
#: the image tests track at this width (px): wider frames are shrunk to it first.  Their thresholds
#: are pixels at this width (where they were tuned: the demo's 64 x 128 input), so they mean the same
#: angle at every input size, and the corner search, which grows with the pixel count (4.9 ms at
#: 256 x 512 against 0.1 ms at 64 x 128 on a 2-vCPU Xeon), costs the same too.
TRACK_WIDTH_PX = 128


def imu_statistics(rows: NDArray[np.float64]) -> tuple[float, float]:
    """The IMU test's two statistics of the rows ``(n, 7)`` ``[t, gyro xyz, acc xyz]`` of a frame interval:
    the norm of the mean angular rate (rad/s: the rotation over the interval / dt) and the mean specific
    force's deviation from gravity (m/s^2).  Both are inf with fewer than 2 rows (one sample says nothing
    about the interval)."""
    if rows.shape[0] < 2:
        return float("inf"), float("inf")
    gyro = float(np.linalg.norm(rows[:, 1:4].mean(axis=0)))
    acc_dev = abs(float(np.linalg.norm(rows[:, 4:7].mean(axis=0))) - GRAVITY_M_S2)
    return gyro, acc_dev


def imu_still(rows: NDArray[np.float64], opts: OdometerOptions) -> bool:
    """The IMU rows ``(n, 7)`` ``[t, gyro xyz, acc xyz]`` of a frame interval agree with rest."""
    gyro, acc_dev = imu_statistics(rows)
    return gyro < opts.zupt_max_gyro_rad_s and acc_dev < opts.zupt_max_acc_deviation_m_s2


def track_image(rgb: NDArray[np.float32], track_width_px: int | None = TRACK_WIDTH_PX) -> NDArray[np.uint8]:
    """A pre-processed frame ``(3, h, w) = x/255 - 0.5`` as the 8-bit grey image the image tests track
    on, shrunk (area-averaged, aspect kept) to ``track_width_px`` when wider (None: as it is)."""
    _, h, w = rgb.shape
    if track_width_px is not None and w > track_width_px:
        import cv2

        # shrink each channel, then average (the same grey as the other order: both are linear),
        # so the average runs on the small images
        th, tw = track_shape(h, w, track_width_px)
        grey = sum(cv2.resize(c, (tw, th), interpolation=cv2.INTER_AREA) for c in rgb) / np.float32(rgb.shape[0])
    else:
        grey = rgb.mean(axis=0)
    return np.clip((grey + 0.5) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def track_shape(h: int, w: int, track_width_px: int | None = TRACK_WIDTH_PX) -> tuple[int, int]:
    """The ``(height, width)`` of :func:`track_image` for an ``h x w`` frame."""
    if track_width_px is None or w <= track_width_px:
        return h, w
    return max(1, round(h * track_width_px / w)), track_width_px


def image_tracks(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
    """Corners of the track image ``a`` and where pyramidal Lucas-Kanade finds them in ``b``: two
    ``(n, 2)`` arrays (x, y px) of the tracked ones; None when fewer than 8 corners track (a
    textureless or changed view: the image cannot confirm standing still)."""
    import cv2

    pts = cv2.goodFeaturesToTrack(a, maxCorners=_MAX_CORNERS, qualityLevel=0.01, minDistance=3)
    if pts is None or len(pts) < _MIN_TRACKED:
        return None
    nxt, ok, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(9, 9), maxLevel=2)
    ok = ok.ravel() == 1
    if int(ok.sum()) < _MIN_TRACKED:
        return None
    return pts.reshape(-1, 2)[ok], nxt.reshape(-1, 2)[ok]


def tracks_disparity_px(tracks: tuple[NDArray[np.float32], NDArray[np.float32]] | None,
                        percentile: float = 90.0) -> float | None:
    """The ``percentile`` of the tracks' displacement (px; None when there are too few tracks)."""
    if tracks is None:
        return None
    return float(np.percentile(np.linalg.norm(tracks[1] - tracks[0], axis=1), percentile))


def corner_tracks(prev_rgb: NDArray[np.float32], rgb: NDArray[np.float32],
                  track_width_px: int | None = TRACK_WIDTH_PX
                  ) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
    """:func:`image_tracks` between two pre-processed frames ``(3, h, w)`` (px at the tracking
    width, :data:`TRACK_WIDTH_PX`)."""
    return image_tracks(track_image(prev_rgb, track_width_px), track_image(rgb, track_width_px))


def corner_disparity_px(prev_rgb: NDArray[np.float32], rgb: NDArray[np.float32],
                        percentile: float = 90.0, track_width_px: int | None = TRACK_WIDTH_PX) -> float | None:
    """The ``percentile`` of the displacement (px at the tracking width) of corners tracked from
    ``prev_rgb`` to ``rgb`` (:func:`corner_tracks`; None when it finds too few)."""
    return tracks_disparity_px(corner_tracks(prev_rgb, rgb, track_width_px), percentile)


def is_still(rows: NDArray[np.float64], prev_rgb: NDArray[np.float32] | None, rgb: NDArray[np.float32],
             opts: OdometerOptions) -> bool:
    """Whether the frame interval is a zero-velocity one by the one-frame tests alone: a run that
    starts here is one interval long, and the long test needs at least two."""
    return detect_still(rows, prev_rgb, rgb, StillRun(), opts)[0]


@dataclass(frozen=True)
class StillRun:
    """What the image test carries from a step to the next: the long baseline's first frame, its
    length, and the last frame's track image.

    ``anchor`` is the :func:`track_image` of the frame the long baseline starts at, or None outside a
    run of frame intervals the IMU agrees with rest; ``frames`` counts the frame intervals from it to
    the last accepted frame.  ``last`` is the track image of that last frame (the next step's previous
    frame), so that a frame is converted once, not once per test and again as the previous frame;
    None where the step did not convert it (the IMU test failed).  Both are read-only uint8 arrays
    (``TRACK_WIDTH_PX`` wide: a few kB, where the frames they stand for are MB at 256 x 512).
    """

    anchor: NDArray[np.uint8] | None = None
    frames: int = 0
    last: NDArray[np.uint8] | None = None


def detect_still(rows: NDArray[np.float64], prev_rgb: NDArray[np.float32] | None, rgb: NDArray[np.float32],
                 run: StillRun, opts: OdometerOptions) -> tuple[bool, StillRun]:
    """Whether the frame interval is a zero-velocity one (the module docstring's tests), and the run
    the next interval continues.  Pure: ``run`` is not changed, so a refused step leaves it as it was.
    ``run.last`` must be the track image of ``prev_rgb`` when it is set (as the stream state keeps it)."""
    if not opts.zero_velocity or prev_rgb is None or not imu_still(rows, opts):
        return False, StillRun()
    prev = _read_only(track_image(prev_rgb)) if run.last is None else run.last
    cur = _read_only(track_image(rgb))
    anchor = prev if run.anchor is None else run.anchor
    run = StillRun(anchor, run.frames + 1, cur)
    d = tracks_disparity_px(image_tracks(prev, cur))
    if d is not None and d < opts.zupt_max_disparity_px:
        return True, run
    if not opts.zupt_anchor_min_frames or run.frames < opts.zupt_anchor_min_frames:
        return False, run
    d = tracks_disparity_px(image_tracks(anchor, cur))
    if d is not None and d < opts.zupt_max_anchor_disparity_px:
        return True, run
    return False, StillRun(prev, 1, cur)  # moved over the long baseline: it restarts


def _read_only(a: NDArray) -> NDArray:
    a.flags.writeable = False
    return a
