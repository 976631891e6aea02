"""Trajectory files: TUM, KITTI and EuRoC ground truth, read and written at the edge.

Formats (all poses are ``T_world_X`` 4x4 float64; quaternions are **wxyz** inside dbvio):

* **TUM** -- ``t x y z qx qy qz qw`` per row, whitespace separated, ``#`` comments; the
  quaternion is **xyzw in the file** and converted here (the one place it is).
* **KITTI** -- 12 numbers per row, the row-major top 3x4 of ``T_world_cam``; no
  timestamps (a separate times file holds one float per row, seconds).
* **EuRoC** ground truth csv (``state_groundtruth_estimate0/data.csv``) -- ``#timestamp [ns],
  p_RS_R xyz [m], q_RS wxyz, ...`` (extra columns ignored).  The pose is the body (IMU)
  frame's, ``T_world_body``; timestamps are int64 ns in the file, float64 s here.

Readers return a :class:`TrajectoryData` ``(times_s or None, T_world_cam)`` and raise
:class:`~dbvio_runtime.errors.DataFormatError` naming the file and line of a malformed row.
NumPy only: this module belongs to the torch-free runtime (``dbvio-run`` writes with it).
"""

from __future__ import annotations

import enum
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import DataFormatError, InputError, NonFiniteInputError
from .formats import check_increasing, parse_floats, parse_ns, read_rows, split_rows
from .geometry import (
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    se3_from_rt,
)

__all__ = [
    "TrajectoryFormat",
    "TrajectoryData",
    "detect_format",
    "read_tum",
    "write_tum",
    "read_kitti",
    "write_kitti",
    "read_times",
    "write_times",
    "read_euroc_groundtruth",
    "read_trajectory",
]

#: a quaternion whose norm is further than this from 1 is a broken row, not rounding
QUAT_NORM_TOL = 0.05
#: digits written for pose entries (%.17g round-trips float64 exactly)
_POSE_FMT = "%.17g"
#: timestamps in seconds with nanosecond resolution
_TIME_FMT = "%.9f"


class TrajectoryFormat(str, enum.Enum):
    """The trajectory file formats dbvio reads (the value is the CLI spelling)."""

    TUM = "tum"
    KITTI = "kitti"
    EUROC = "euroc"


class TrajectoryData(NamedTuple):
    """A trajectory as read from a file.

    ``times_s`` is ``(N,)`` float64 seconds, or ``None`` for KITTI files without a times
    file; ``T_world_cam`` is ``(N, 4, 4)`` float64 (for EuRoC ground truth it is the
    body/IMU pose ``T_world_body``, the frame that file records).
    """

    times_s: NDArray[np.float64] | None
    T_world_cam: NDArray[np.float64]


# --------------------------------------------------------------------------- parsing


def _check_quats(q: NDArray[np.float64], path: Path, lines: list[int]) -> None:
    """Every row of ``q`` (N, 4) a unit quaternion within :data:`QUAT_NORM_TOL`; else the first that is not."""
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUAT_NORM_TOL)
    if bad.size:
        i = int(bad[0])
        raise DataFormatError(f"quaternion norm {float(norms[i]):.4g} is not 1", path, lines[i])


class RepeatedTimestampsWarning(UserWarning):
    """Rows with a timestamp equal to the previous one were dropped (``repeated="keep_first"``).

    Real SLAM outputs (ORB-SLAM keyframe trajectories) repeat timestamps; evo reads them.
    ``dropped`` is how many rows went, ``path`` the file."""

    def __init__(self, dropped: int, path: Path):
        super().__init__(f"{path}: {dropped} row(s) repeat the previous timestamp; kept the first pose of each")
        self.dropped = dropped
        self.path = path


#: what a reader does with a row whose timestamp equals the previous row's
REPEATED_POLICIES = ("error", "keep_first")


def _drop_repeated(times_s: NDArray, repeated: str, path: Path) -> NDArray[np.intp]:
    """Indices of the rows to keep: all (``error``: the increase check refuses repeats), or the first of each run."""
    if repeated not in REPEATED_POLICIES:
        raise InputError(f"repeated must be one of {REPEATED_POLICIES}, got {repeated!r}")
    idx = np.arange(len(times_s))
    if repeated == "error" or len(times_s) < 2:
        return idx
    first = np.r_[True, np.diff(times_s) != 0.0]
    dropped = int((~first).sum())
    if dropped:
        import warnings

        warnings.warn(RepeatedTimestampsWarning(dropped, path), stacklevel=3)
    return idx[first]


def detect_format(path: str | Path) -> TrajectoryFormat:
    """Guess a file's format from its first data row (commas: EuRoC; 12 numbers: KITTI; 8: TUM)."""
    path = Path(path)
    rows, lines = split_rows(path)
    lineno, fields = lines[0], rows[0]
    line = " ".join(fields)
    if "," in line:
        n = len([f for f in line.split(",") if f.strip()])
        if n >= 8:
            return TrajectoryFormat.EUROC
        raise DataFormatError(f"comma-separated row with {n} columns is no known trajectory format", path, lineno)
    if len(fields) == 12:
        return TrajectoryFormat.KITTI
    if len(fields) == 8:
        return TrajectoryFormat.TUM
    raise DataFormatError(
        f"row with {len(fields)} columns: expected 8 (TUM), 12 (KITTI) or a EuRoC csv", path, lineno
    )


# --------------------------------------------------------------------------- readers


def read_tum(path: str | Path, repeated: str = "error") -> TrajectoryData:
    """Read a TUM file ``t x y z qx qy qz qw`` (quaternion xyzw in the file, wxyz inside).

    ``repeated="keep_first"`` keeps the first pose of rows that repeat a timestamp (and warns
    :class:`RepeatedTimestampsWarning`); decreasing timestamps are refused either way.
    """
    path = Path(path)
    rows, lines = read_rows(path, 8, what="TUM")
    data = parse_floats(path, rows, lines)
    _check_quats(data[:, 4:8], path, lines)
    keep = _drop_repeated(data[:, 0], repeated, path)
    data = data[keep]
    times_s = data[:, 0].copy()
    check_increasing(path, times_s, [lines[i] for i in keep])
    rot = quat_wxyz_to_matrix(quat_xyzw_to_wxyz(data[:, 4:8]))
    return TrajectoryData(times_s, se3_from_rt(rot, data[:, 1:4]))


def read_kitti(path: str | Path, times_path: str | Path | None = None) -> TrajectoryData:
    """Read a KITTI pose file (12 numbers a row: the top 3x4 of ``T_world_cam``).

    ``times_path`` optionally names a times file (one float a row, seconds) of the same length.
    """
    path = Path(path)
    rows, lines = read_rows(path, 12, what="KITTI")
    top = parse_floats(path, rows, lines)
    top = top.reshape(-1, 3, 4)
    T = se3_from_rt(top[:, :, :3], top[:, :, 3])
    times_s = None
    if times_path is not None:
        times_s = read_times(times_path)
        if times_s.shape[0] != T.shape[0]:
            raise DataFormatError(
                f"times file has {times_s.shape[0]} rows but {path} has {T.shape[0]} poses", times_path
            )
    return TrajectoryData(times_s, T)


def read_times(path: str | Path) -> NDArray[np.float64]:
    """Read a times file (one float a row, seconds, strictly increasing) as ``(N,)`` float64."""
    path = Path(path)
    rows, lines = read_rows(path, 1, what="times")
    times_s = parse_floats(path, rows, lines)[:, 0]
    check_increasing(path, times_s, lines)
    return times_s


def read_euroc_groundtruth(path: str | Path) -> TrajectoryData:
    """Read a EuRoC ground-truth csv: ``t [ns], p xyz, q wxyz, ...`` -> (times s, ``T_world_body``)."""
    path = Path(path)
    rows, lines = read_rows(path, 8, ",", min_cols=True, what="EuRoC")
    times_s = parse_ns(path, rows, lines).astype(np.float64) * 1e-9
    pq = parse_floats(path, rows, lines, start_col=1)
    _check_quats(pq[:, 3:7], path, lines)
    rot = quat_wxyz_to_matrix(pq[:, 3:7])
    return TrajectoryData(times_s, se3_from_rt(rot, pq[:, 0:3]))


def read_trajectory(
    path: str | Path,
    fmt: TrajectoryFormat | str | None = None,
    times_path: str | Path | None = None,
    repeated: str = "error",
) -> TrajectoryData:
    """Read any supported file; ``fmt=None`` detects the format (see :func:`detect_format`).

    ``repeated`` applies to TUM files (see :func:`read_tum`); the other formats are strict.
    """
    fmt = detect_format(path) if fmt is None else TrajectoryFormat(fmt)
    if fmt is TrajectoryFormat.KITTI:
        return read_kitti(path, times_path)
    if times_path is not None:
        raise InputError(f"a times file is only meaningful for KITTI files, not {fmt.value}")
    if fmt is TrajectoryFormat.TUM:
        return read_tum(path, repeated)
    return read_euroc_groundtruth(path)


# --------------------------------------------------------------------------- writers


def _check_poses(T_world_cam: ArrayLike) -> NDArray[np.float64]:
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T_world_cam must be (N, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise NonFiniteInputError("T_world_cam holds NaN or Inf")
    return T


def _check_times(times_s: ArrayLike, n: int) -> NDArray[np.float64]:
    t = np.asarray(times_s, dtype=np.float64)
    if t.shape != (n,):
        raise InputError(f"times_s must be ({n},), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise NonFiniteInputError("times_s holds NaN or Inf")
    return t


def _atomic_savetxt(path: str | Path, rows: NDArray, fmt: list[str] | str, header: str = "") -> None:
    """Write via a temp file in the same folder + rename, so a reader never sees half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            np.savetxt(fh, rows, fmt=fmt, header=header, comments="# ")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_tum(path: str | Path, times_s: ArrayLike, T_world_cam: ArrayLike) -> None:
    """Write ``t x y z qx qy qz qw`` rows (quaternion xyzw in the file, as TUM and evo expect)."""
    T = _check_poses(T_world_cam)
    t = _check_times(times_s, T.shape[0])
    q_xyzw = quat_wxyz_to_xyzw(matrix_to_quat_wxyz(T[:, :3, :3]))
    rows = np.column_stack([t, T[:, :3, 3], q_xyzw])
    _atomic_savetxt(path, rows, [_TIME_FMT] + [_POSE_FMT] * 7, header="timestamp tx ty tz qx qy qz qw")


def write_kitti(path: str | Path, T_world_cam: ArrayLike) -> None:
    """Write KITTI rows: the row-major top 3x4 of each ``T_world_cam`` (no header)."""
    T = _check_poses(T_world_cam)
    _atomic_savetxt(path, T[:, :3, :].reshape(-1, 12), _POSE_FMT)


def write_times(path: str | Path, times_s: ArrayLike) -> None:
    """Write a KITTI-style times file (one float a row, seconds)."""
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    _check_times(t, t.shape[0])
    _atomic_savetxt(path, t[:, None], _TIME_FMT)
