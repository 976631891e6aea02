"""The KITTI odometry metric, exactly as the devkit's ``evaluate_odometry.cpp`` defines it.

For every first frame ``0, 10, 20, ...`` (``step_size = 10``) and every segment length
``L`` in 100..800 m, the last frame is the first one whose distance *along the ground
truth* exceeds ``dist[first] + L`` (``lastFrameFromSegmentLength``; segments that run off
the end are skipped).  With ``delta_gt = inv(P_gt[first]) P_gt[last]`` and ``delta_est``
likewise, ``pose_error = inv(delta_est) @ delta_gt`` (general matrix inverses, as the devkit); its rotation error is
``acos(clip((trace(R) - 1) / 2, -1, 1))`` and its translation error the norm of its
translation (the same numbers as for ``inv(delta_gt) @ delta_est``), each divided by ``L``.
The devkit averages over **all segments** (of every length, and of every sequence when
several are combined), not over per-length means.

Units are in every name: the devkit stores fractions and rad/m; tables print
``t_rel_pct`` (x100), ``r_rel_deg_per_100m`` (x100 x 180/pi) and, as the DB-VIO paper does,
``r_rel_deg_per_km`` (x1000 x 180/pi).  Distances are float64 here (the devkit uses
float32, which can move a segment end by one frame on very long sequences).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dbvio_runtime.errors import InputError, NonFiniteInputError

__all__ = [
    "KITTI_LENGTHS_M",
    "EUROC_LENGTHS_M",
    "KITTI_STEP_FRAMES",
    "SegmentErrors",
    "LengthErrors",
    "KittiMetricResult",
    "trajectory_distances_m",
    "last_frame_from_segment_length",
    "kitti_rotation_error_rad",
    "kitti_segment_errors",
    "kitti_metric",
    "combine_segment_errors",
    "summarise_segments",
]

#: the devkit's segment lengths (m)
KITTI_LENGTHS_M: tuple[float, ...] = tuple(float(v) for v in range(100, 801, 100))
#: the segment lengths the DB-VIO paper uses on EuRoC (m)
EUROC_LENGTHS_M: tuple[float, ...] = tuple(float(v) for v in range(20, 111, 10))
#: the devkit's spacing of first frames (10 frames = 1 s at 10 Hz)
KITTI_STEP_FRAMES = 10

_RAD_TO_DEG = 180.0 / np.pi


def _check_poses(T: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(T, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise InputError(f"{name} must be (N, 4, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteInputError(f"{name} holds NaN or Inf")
    return a


def trajectory_distances_m(T_world_cam: ArrayLike) -> NDArray[np.float64]:
    """Cumulative distance along the trajectory (devkit ``trajectoryDistances``), ``(N,)`` m."""
    T = _check_poses(T_world_cam, "T_world_cam")
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def last_frame_from_segment_length(dist_m: ArrayLike, first_frame: ArrayLike, length_m: float) -> NDArray[np.int64]:
    """First frame ``i >= first`` with ``dist[i] > dist[first] + length`` (devkit), ``-1`` if none.

    Vectorised over ``first_frame``: ``dist`` is non-decreasing, so a right-sided binary
    search finds the devkit's strict ``>`` crossing.
    """
    dist = np.asarray(dist_m, dtype=np.float64)
    first = np.asarray(first_frame, dtype=np.int64)
    last = np.searchsorted(dist, dist[first] + float(length_m), side="right")
    return np.where(last < dist.shape[0], last, -1).astype(np.int64)


def kitti_rotation_error_rad(R: ArrayLike) -> NDArray[np.float64]:
    """Devkit ``rotationError``: ``acos(clip((tr - 1) / 2, -1, 1))`` of ``(..., 3, 3)`` (or 4x4)."""
    R = np.asarray(R, dtype=np.float64)
    d = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


@dataclass(frozen=True)
class SegmentErrors:
    """One row per evaluated segment, in the devkit's order (first frame, then length).

    ``t_err_ratio`` is translation error / length (a fraction, the devkit's ``t_err``);
    ``r_err_rad_per_m`` is rotation error / length (the devkit's ``r_err``).
    """

    first_frame: NDArray[np.int64]
    last_frame: NDArray[np.int64]
    length_m: NDArray[np.float64]
    t_err_ratio: NDArray[np.float64]
    r_err_rad_per_m: NDArray[np.float64]

    @property
    def num_segments(self) -> int:
        return int(self.length_m.shape[0])


@dataclass(frozen=True)
class LengthErrors:
    """The mean errors over the segments of one length (``None`` fields: no segment)."""

    length_m: float
    num_segments: int
    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None
    r_rel_deg_per_km: float | None


@dataclass(frozen=True)
class KittiMetricResult:
    """Devkit averages over all segments, plus the per-length means and the raw segments."""

    t_rel_pct: float
    r_rel_deg_per_100m: float
    r_rel_deg_per_km: float
    num_segments: int
    lengths_m: tuple[float, ...]
    step_frames: int
    per_length: tuple[LengthErrors, ...]
    segments: SegmentErrors = field(repr=False)

    def to_dict(self) -> dict:
        """JSON-ready summary (no per-segment arrays)."""
        return {
            "t_rel_pct": self.t_rel_pct,
            "r_rel_deg_per_100m": self.r_rel_deg_per_100m,
            "r_rel_deg_per_km": self.r_rel_deg_per_km,
            "num_segments": self.num_segments,
            "lengths_m": list(self.lengths_m),
            "step_frames": self.step_frames,
            "per_length": [vars(p).copy() for p in self.per_length],
        }


def kitti_segment_errors(
    T_world_cam_gt: ArrayLike,
    T_world_cam_est: ArrayLike,
    lengths_m: Sequence[float] = KITTI_LENGTHS_M,
    step_frames: int = KITTI_STEP_FRAMES,
) -> SegmentErrors:
    """The devkit's ``calcSequenceErrors`` over frame-aligned poses (same count, same frames)."""
    gt = _check_poses(T_world_cam_gt, "T_world_cam_gt")
    est = _check_poses(T_world_cam_est, "T_world_cam_est")
    if gt.shape[0] != est.shape[0]:
        raise InputError(f"ground truth has {gt.shape[0]} poses but the estimate {est.shape[0]}")
    if int(step_frames) < 1:
        raise InputError(f"step_frames must be >= 1, got {step_frames}")
    lengths = np.asarray(lengths_m, dtype=np.float64)
    if lengths.ndim != 1 or lengths.size == 0 or np.any(lengths <= 0) or not np.all(np.isfinite(lengths)):
        raise InputError(f"lengths_m must be positive finite lengths, got {lengths_m!r}")

    dist = trajectory_distances_m(gt)
    firsts = np.arange(0, gt.shape[0], int(step_frames), dtype=np.int64)
    # (num_firsts, num_lengths) in the devkit's loop order: first frame outer, length inner
    first_grid = np.repeat(firsts[:, None], lengths.size, axis=1)
    length_grid = np.repeat(lengths[None, :], firsts.size, axis=0)
    last_grid = np.stack([last_frame_from_segment_length(dist, firsts, L) for L in lengths], axis=1)
    keep = last_grid >= 0
    f, l, L = first_grid[keep], last_grid[keep], length_grid[keep]

    # the devkit's Matrix::inv is a general inverse, not the transpose: files store rotations to
    # ~7 digits, and acos near 1 turns R^T R != I into ~3e-4 rad of phantom error per segment
    inv = np.linalg.inv
    delta_gt = inv(gt[f]) @ gt[l]
    delta_est = inv(est[f]) @ est[l]
    pose_error = inv(delta_est) @ delta_gt
    r_err = kitti_rotation_error_rad(pose_error[:, :3, :3])
    t_err = np.linalg.norm(pose_error[:, :3, 3], axis=-1)
    return SegmentErrors(f, l, L, t_err / L, r_err / L)


def combine_segment_errors(parts: Sequence[SegmentErrors]) -> SegmentErrors:
    """Concatenate several sequences' segments (the devkit's all-sequence average uses them all)."""
    if not parts:
        raise InputError("no segment errors to combine")
    return SegmentErrors(*(np.concatenate([getattr(p, n) for p in parts]) for n in SegmentErrors.__dataclass_fields__))


def summarise_segments(
    seg: SegmentErrors, lengths_m: Sequence[float] = KITTI_LENGTHS_M, step_frames: int = KITTI_STEP_FRAMES
) -> KittiMetricResult:
    """Average segment errors the devkit's way (over all segments) and per length."""
    if seg.num_segments == 0:
        raise InputError(
            f"no segment fits: the ground truth is shorter than the shortest segment length "
            f"({min(lengths_m):g} m)"
        )
    per_length = []
    for L in lengths_m:
        m = seg.length_m == float(L)
        n = int(np.count_nonzero(m))
        if n:
            t, r = float(np.mean(seg.t_err_ratio[m])), float(np.mean(seg.r_err_rad_per_m[m]))
            per_length.append(LengthErrors(float(L), n, 100.0 * t, 100.0 * _RAD_TO_DEG * r, 1000.0 * _RAD_TO_DEG * r))
        else:
            per_length.append(LengthErrors(float(L), 0, None, None, None))
    t_mean = float(np.mean(seg.t_err_ratio))
    r_mean = float(np.mean(seg.r_err_rad_per_m))
    return KittiMetricResult(
        t_rel_pct=100.0 * t_mean,
        r_rel_deg_per_100m=100.0 * _RAD_TO_DEG * r_mean,
        r_rel_deg_per_km=1000.0 * _RAD_TO_DEG * r_mean,
        num_segments=seg.num_segments,
        lengths_m=tuple(float(v) for v in lengths_m),
        step_frames=int(step_frames),
        per_length=tuple(per_length),
        segments=seg,
    )


def kitti_metric(
    T_world_cam_gt: ArrayLike,
    T_world_cam_est: ArrayLike,
    lengths_m: Sequence[float] = KITTI_LENGTHS_M,
    step_frames: int = KITTI_STEP_FRAMES,
) -> KittiMetricResult:
    """t_rel (%) and r_rel (deg/100 m, deg/km) of one sequence, the devkit's way.

    Use ``lengths_m=EUROC_LENGTHS_M`` for the paper's EuRoC setting (20..110 m).
    """
    seg = kitti_segment_errors(T_world_cam_gt, T_world_cam_est, lengths_m, step_frames)
    return summarise_segments(seg, lengths_m, step_frames)
