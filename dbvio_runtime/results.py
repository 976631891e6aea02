"""What a step hands back (:class:`StepResult`) and the trajectory a stream leaves (:class:`TrajectoryRecorder`).

Names carry their conventions as in the rest of dbvio: ``T_a_b`` is the 4x4 pose of frame *b*
in frame *a* (maps *b*-coordinates into *a*), ``R_a_b`` its rotation, ``t_s`` a time in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .health import StepStatus
from .stream_state import frozen_array
from .trajectory_io import TrajectoryData, TrajectoryFormat, write_kitti, write_tum

__all__ = ["StepResult", "TrajectoryData", "TrajectoryFormat", "TrajectoryRecorder", "read_only"]


def read_only(a: NDArray) -> NDArray[np.float64]:
    """A read-only float64 array nothing else can write (what results hand out)."""
    return frozen_array(a, np.float64)


@dataclass(frozen=True)
class StepResult:
    """One step's output; arrays are read-only float64.

    The old names stay as read-only aliases for one release: ``timestamp`` = :attr:`t_s`,
    ``pose`` = :attr:`T_world_cam`, ``delta`` = :attr:`T_prev_cur`, ``attitude`` = :attr:`R_world_cam`.
    """

    index: int  #: frame index in the stream, 0 for the first
    t_s: float  #: frame time (s, IMU clock)
    T_prev_cur: NDArray[np.float64]  #: 4x4 pose of this frame in the previous camera frame
    T_world_cam: NDArray[np.float64]  #: 4x4 accumulated pose (world = the stream's first camera frame)
    R_world_cam: NDArray[np.float64]  #: 3x3 AGE attitude (gravity-aligned world)
    rotvec: NDArray[np.float64]  #: network rotation output (rad), so(3) log of T_prev_cur's rotation
    trans: NDArray[np.float64]  #: network translation output (m)
    #: 6x6 covariance of [rotvec, trans] (rad^2, m^2; previous camera frame, rotation first), SPD;
    #: None for models without uncertainty heads; zeros on the first frame (see dbvio_runtime.uncertainty)
    covariance: NDArray[np.float64] | None = None
    #: 6x6 covariance of the pose's right perturbation [omega, v] (current camera frame), first-order
    #: propagation over the stream since the last reset (dbvio_runtime.uncertainty)
    pose_covariance: NDArray[np.float64] | None = None
    #: input health flags of this step (StepStatus.OK when none)
    status: StepStatus = StepStatus.OK
    #: fraction of valid depth pixels of this frame (None for models without depth)
    depth_coverage: float | None = None

    # ---- aliases of the names before 0.2 (kept for one release)
    @property
    def timestamp(self) -> float:
        """Alias of :attr:`t_s` (deprecated name)."""
        return self.t_s

    @property
    def pose(self) -> NDArray[np.float64]:
        """Alias of :attr:`T_world_cam` (deprecated name)."""
        return self.T_world_cam

    @property
    def delta(self) -> NDArray[np.float64]:
        """Alias of :attr:`T_prev_cur` (deprecated name)."""
        return self.T_prev_cur

    @property
    def attitude(self) -> NDArray[np.float64]:
        """Alias of :attr:`R_world_cam` (deprecated name)."""
        return self.R_world_cam


class TrajectoryRecorder:
    """The accepted frames' ``(t_s, T_world_cam)``, kept beside the stream state, not in it.

    Its cost grows with the stream, so it is not part of
    :class:`~dbvio_runtime.stream_state.OdometerState` snapshots: ``load_state`` only cuts it back
    to the snapshot's last frame (:meth:`truncate_after`); ``enabled=False``
    (``OdometerOptions.keep_trajectory``) records nothing.
    """

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self._times: list[float] = []
        self._poses: list[NDArray[np.float64]] = []

    def append(self, t_s: float, T_world_cam: NDArray[np.float64]) -> None:
        if self.enabled:
            self._times.append(float(t_s))
            self._poses.append(T_world_cam)  # read-only arrays: shared, never copied

    def clear(self) -> None:
        self._times, self._poses = [], []

    def truncate_after(self, t_s: float) -> None:
        """Forget the frames after ``t_s`` (``load_state`` rewinds the trajectory with the stream)."""
        keep = len(self._times)
        while keep and self._times[keep - 1] > t_s:
            keep -= 1
        del self._times[keep:], self._poses[keep:]

    def copy(self) -> TrajectoryRecorder:
        other = TrajectoryRecorder(self.enabled)
        other._times, other._poses = list(self._times), list(self._poses)
        return other

    def __len__(self) -> int:
        return len(self._times)

    def data(self) -> TrajectoryData:
        """``TrajectoryData(times_s (N,), T_world_cam (N, 4, 4))``; unpacks as a ``(times, poses)`` tuple."""
        return TrajectoryData(np.array(self._times, dtype=np.float64),
                              np.array(self._poses, dtype=np.float64).reshape(-1, 4, 4))

    def write(self, path: str | Path, fmt: TrajectoryFormat | str = TrajectoryFormat.TUM) -> None:
        """TUM (``t x y z qx qy qz qw``) or KITTI (12 numbers a row, no times)."""
        try:
            fmt = TrajectoryFormat(fmt)
        except ValueError:
            raise InputError(f"unknown trajectory format {fmt!r} (tum or kitti)") from None
        times, poses = self.data()
        if fmt is TrajectoryFormat.TUM:
            write_tum(path, times, poses)
        elif fmt is TrajectoryFormat.KITTI:
            write_kitti(path, poses)
        else:
            raise InputError(f"trajectory format {fmt.value!r} cannot be written (tum or kitti)")
