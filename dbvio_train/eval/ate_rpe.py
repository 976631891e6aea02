"""ATE and RPE with Umeyama alignment and timestamp association, defined as evo defines them.

* **Association** (:func:`associate_timestamps`): evo's ``sync.matching_time_indices`` --
  each stamp of the shorter trajectory takes the nearest stamp of the longer one within
  ``max_diff_s``.
* **Alignment** (:func:`umeyama_alignment`): Umeyama (1991) on positions, ``dst ~ s R src + t``;
  SE(3) (``s = 1``), Sim(3), or none.  The estimate is moved, the reference never.
* **ATE**: RMSE (and other statistics) of ``|p_ref_i - p_est_aligned_i|`` in m (evo's APE
  w.r.t. the translation part).
* **RPE**: for index pairs ``(i, j)``, ``E = inv(inv(Q_i) Q_j) @ (inv(P_i) P_j)`` (Q reference,
  P estimate); translation error ``|t(E)|`` in m and rotation error ``angle(R(E))`` in deg.
  Pairs every ``delta`` frames, or every ``delta`` metres of travelled path (evo's
  ``--delta_unit m``), consecutive or all pairs.

Everything is pure NumPy; poses are ``(N, 4, 4)`` float64 ``T_world_cam``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dbvio_runtime.errors import InputError, NonFiniteInputError, TimestampError
from dbvio_runtime.geometry import rotation_angle, se3_inverse

__all__ = [
    "Alignment",
    "DeltaUnit",
    "SimilarityTransform",
    "ErrorStats",
    "AteResult",
    "RpeResult",
    "associate_timestamps",
    "umeyama_alignment",
    "align_trajectory",
    "error_statistics",
    "absolute_trajectory_error",
    "rpe_pairs_by_frames",
    "rpe_pairs_by_distance",
    "relative_pose_error",
]

_RAD_TO_DEG = 180.0 / np.pi


class Alignment(str, enum.Enum):
    """How the estimate is aligned to the reference before ATE (value = CLI spelling)."""

    SE3 = "se3"
    SIM3 = "sim3"
    NONE = "none"


class DeltaUnit(str, enum.Enum):
    """What an RPE ``delta`` counts."""

    FRAMES = "frames"
    METERS = "m"


@dataclass(frozen=True)
class SimilarityTransform:
    """``p -> scale * R @ p + t`` (applied to the estimate); identity for no alignment."""

    R: NDArray[np.float64]
    t: NDArray[np.float64]
    scale: float

    def apply(self, T_world_cam: ArrayLike) -> NDArray[np.float64]:
        """Move whole poses: rotation ``R @ R_i``, position ``s R p_i + t`` (evo's scale-then-transform)."""
        T = np.array(T_world_cam, dtype=np.float64, copy=True)
        T[:, :3, 3] = self.scale * T[:, :3, 3] @ self.R.T + self.t
        T[:, :3, :3] = self.R @ T[:, :3, :3]
        return T


@dataclass(frozen=True)
class ErrorStats:
    """evo's statistics of an error array (same names)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    num: int

    def to_dict(self) -> dict:
        return dict(vars(self))


@dataclass(frozen=True)
class AteResult:
    alignment: Alignment
    rmse_m: float
    stats_m: ErrorStats
    transform: SimilarityTransform
    errors_m: NDArray[np.float64]

    @property
    def scale(self) -> float:
        return self.transform.scale


@dataclass(frozen=True)
class RpeResult:
    delta: float
    delta_unit: DeltaUnit
    all_pairs: bool
    pairs: NDArray[np.int64]  # (M, 2) index pairs (i, j)
    trans_errors_m: NDArray[np.float64]
    rot_errors_deg: NDArray[np.float64]
    trans_stats_m: ErrorStats
    rot_stats_deg: ErrorStats


def _check_poses(T: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(T, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise InputError(f"{name} must be (N, 4, 4), got {a.shape}")
    if a.shape[0] == 0:
        raise InputError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise NonFiniteInputError(f"{name} holds NaN or Inf")
    return a


def _check_pair(T_ref: ArrayLike, T_est: ArrayLike) -> tuple[NDArray, NDArray]:
    ref, est = _check_poses(T_ref, "T_world_cam_ref"), _check_poses(T_est, "T_world_cam_est")
    if ref.shape[0] != est.shape[0]:
        raise InputError(
            f"reference has {ref.shape[0]} poses but the estimate {est.shape[0]}: associate them first"
        )
    return ref, est


# --------------------------------------------------------------------------- association


def _check_stamps(t: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(t, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise InputError(f"{name} must be a non-empty (N,) array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteInputError(f"{name} holds NaN or Inf")
    if np.any(np.diff(a) <= 0):
        raise TimestampError(f"{name} must increase strictly")
    return a


def _match_sorted(short: NDArray, long: NDArray, max_diff_s: float) -> tuple[NDArray, NDArray]:
    """evo's binary-search matching of every ``short`` stamp to its nearest ``long`` stamp."""
    idx = np.minimum(np.searchsorted(long, short, side="right"), long.size - 1)
    diff_ub = long[idx] - short
    diff_lb = np.where(idx > 0, short - long[np.maximum(idx - 1, 0)], np.inf)
    in_range = (short >= long[0] - max_diff_s) & (short <= long[-1] + max_diff_s)
    take_ub = (diff_ub <= max_diff_s) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff_s) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    return np.flatnonzero(ok).astype(np.int64), best[ok].astype(np.int64)


def associate_timestamps(
    times_ref_s: ArrayLike, times_est_s: ArrayLike, max_diff_s: float = 0.01, offset_est_s: float = 0.0
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices ``(ref_idx, est_idx)`` of matched poses (evo's ``associate_trajectories``).

    Every stamp of the shorter trajectory is matched to the nearest stamp of the longer one
    within ``max_diff_s``; ``offset_est_s`` is added to the estimate's stamps first.
    Raises :class:`TimestampError` when nothing matches.
    """
    ref = _check_stamps(times_ref_s, "times_ref_s")
    est = _check_stamps(times_est_s, "times_est_s") + float(offset_est_s)
    if not max_diff_s >= 0:
        raise InputError(f"max_diff_s must be >= 0, got {max_diff_s}")
    if est.size > ref.size:  # iterate over the shorter one, like evo
        ref_idx, est_idx = _match_sorted(ref, est, max_diff_s)
    else:
        est_idx, ref_idx = _match_sorted(est, ref, max_diff_s)
    if ref_idx.size == 0:
        raise TimestampError(
            f"no matching timestamps within {max_diff_s} s (reference {ref[0]:.3f}..{ref[-1]:.3f} s, "
            f"estimate {est[0]:.3f}..{est[-1]:.3f} s)"
        )
    return ref_idx, est_idx


# --------------------------------------------------------------------------- alignment


def umeyama_alignment(src_xyz: ArrayLike, dst_xyz: ArrayLike, with_scale: bool = False) -> SimilarityTransform:
    """Least-squares ``dst ~ s R src + t`` (Umeyama 1991, eqs. 34-43), points ``(N, 3)``."""
    x = np.asarray(src_xyz, dtype=np.float64)
    y = np.asarray(dst_xyz, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"point sets must both be (N, 3), got {x.shape} and {y.shape}")
    n = x.shape[0]
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = np.sum(xc * xc) / n
    cov_xy = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise InputError("degenerate point set (all points on a line or one point): Umeyama alignment impossible")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0  # a proper rotation, not a reflection
    R = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    t = mean_y - scale * R @ mean_x
    return SimilarityTransform(R, t, scale)


def align_trajectory(
    T_ref: ArrayLike, T_est: ArrayLike, alignment: Alignment | str = Alignment.NONE, num_poses: int | None = None
) -> tuple[NDArray[np.float64], SimilarityTransform]:
    """Return the estimate aligned to the reference (a copy) and the transform used.

    ``num_poses`` limits the alignment to the first poses (evo's ``--n_to_align``).
    """
    ref, est = _check_pair(T_ref, T_est)
    alignment = Alignment(alignment)
    if alignment is Alignment.NONE:
        tf = SimilarityTransform(np.eye(3), np.zeros(3), 1.0)
    else:
        k = ref.shape[0] if num_poses is None else int(num_poses)
        tf = umeyama_alignment(est[:k, :3, 3], ref[:k, :3, 3], with_scale=alignment is Alignment.SIM3)
    return tf.apply(est), tf


# --------------------------------------------------------------------------- metrics


def error_statistics(errors: ArrayLike) -> ErrorStats:
    """RMSE, mean, median, std, min, max, SSE and count of a non-empty error array."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise InputError("no errors to summarise (no pose pairs)")
    sq = e * e
    return ErrorStats(
        rmse=float(np.sqrt(np.mean(sq))),
        mean=float(np.mean(e)),
        median=float(np.median(e)),
        std=float(np.std(e)),
        min=float(np.min(e)),
        max=float(np.max(e)),
        sse=float(np.sum(sq)),
        num=int(e.size),
    )


def absolute_trajectory_error(
    T_ref: ArrayLike, T_est: ArrayLike, alignment: Alignment | str = Alignment.NONE, num_poses: int | None = None
) -> AteResult:
    """ATE (m) of associated poses after the chosen alignment; ``scale`` is 1 unless Sim(3)."""
    ref, _ = _check_pair(T_ref, T_est)
    est_aligned, tf = align_trajectory(T_ref, T_est, alignment, num_poses)
    err = np.linalg.norm(ref[:, :3, 3] - est_aligned[:, :3, 3], axis=-1)
    stats = error_statistics(err)
    return AteResult(Alignment(alignment), stats.rmse, stats, tf, err)


def rpe_pairs_by_frames(num_poses: int, delta_frames: int, all_pairs: bool = False) -> NDArray[np.int64]:
    """``(i, i + delta)`` pairs: every pose (all pairs) or every ``delta``-th pose (evo)."""
    if int(delta_frames) != delta_frames or delta_frames < 1:
        raise InputError(f"delta in frames must be a positive integer, got {delta_frames}")
    d = int(delta_frames)
    starts = np.arange(0, num_poses - d, dtype=np.int64) if all_pairs else np.arange(0, num_poses, d, dtype=np.int64)[:-1]
    if not all_pairs:
        starts = starts[starts + d < num_poses]
    return np.stack([starts, starts + d], axis=1) if starts.size else np.zeros((0, 2), np.int64)


def rpe_pairs_by_distance(
    T_world_cam: ArrayLike, delta_m: float, all_pairs: bool = False, tol_m: float | None = None
) -> NDArray[np.int64]:
    """Pairs ``delta_m`` metres of travelled path apart (evo's ``filter_pairs_by_path``).

    Consecutive mode: a new pair end each time the path since the last end reaches
    ``delta_m``.  All-pairs mode: for each ``i``, the later pose whose path distance is
    nearest ``delta_m``, kept if within ``tol_m`` (default 10 % of ``delta_m``, as evo).
    """
    T = _check_poses(T_world_cam, "T_world_cam")
    if not delta_m > 0:
        raise InputError(f"delta_m must be > 0, got {delta_m}")
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=-1)
    if all_pairs:
        tol = 0.1 * delta_m if tol_m is None else float(tol_m)
        dist = np.concatenate([[0.0], np.cumsum(steps)])
        pairs = []
        for i in range(dist.size - 1):
            ahead = dist[i + 1 :] - dist[i]
            k = int(np.argmin(np.abs(ahead - delta_m)))
            if abs(ahead[k] - delta_m) <= tol:
                pairs.append((i, i + 1 + k))
        return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    # consecutive: the running path resets at each end; same float accumulation order as evo
    ends = [0]
    path = 0.0
    for i, step in enumerate(steps.tolist(), start=1):
        path += step
        if path >= delta_m:
            ends.append(i)
            path = 0.0
    e = np.asarray(ends, dtype=np.int64)
    return np.stack([e[:-1], e[1:]], axis=1)


def _nearest_rotation(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Project ``(..., 3, 3)`` onto SO(3) (SVD): files store rotations to ~7 digits, and the
    angle of a slightly non-orthonormal matrix is only defined to that precision; projecting
    first makes it well defined (scipy's ``Rotation.from_matrix``, which evo uses, does the same)."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    u = u * np.stack([np.ones_like(d), np.ones_like(d), d], axis=-1)[..., None, :]
    return u @ vt


def relative_pose_error(
    T_ref: ArrayLike,
    T_est: ArrayLike,
    delta: float = 1,
    delta_unit: DeltaUnit | str = DeltaUnit.FRAMES,
    all_pairs: bool = False,
    pairs_from_reference: bool = True,
) -> RpeResult:
    """RPE translation (m) and rotation (deg) over pose pairs ``delta`` frames or metres apart.

    Distance pairs come from the reference's path by default (``pairs_from_reference``; evo's
    own default picks them on the estimate's path -- pass ``False`` for that).
    """
    ref, est = _check_pair(T_ref, T_est)
    unit = DeltaUnit(delta_unit)
    if unit is DeltaUnit.FRAMES:
        pairs = rpe_pairs_by_frames(ref.shape[0], delta, all_pairs)
    else:
        pairs = rpe_pairs_by_distance(ref if pairs_from_reference else est, float(delta), all_pairs)
    if pairs.shape[0] == 0:
        raise InputError(f"no pose pair {delta} {unit.value} apart in {ref.shape[0]} poses")
    i, j = pairs[:, 0], pairs[:, 1]
    E = se3_inverse(se3_inverse(ref[i]) @ ref[j]) @ (se3_inverse(est[i]) @ est[j])
    trans = np.linalg.norm(E[:, :3, 3], axis=-1)
    rot = rotation_angle(_nearest_rotation(E[:, :3, :3])) * _RAD_TO_DEG
    return RpeResult(
        float(delta), unit, bool(all_pairs), pairs, trans, rot, error_statistics(trans), error_statistics(rot)
    )
