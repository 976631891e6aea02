"""``OdometerState``: everything one stream carries from a step to the next, as one immutable value.

The odometer holds exactly one of these.  A step reads it, builds the next one and assigns it
last, so a refused step (any exception before that assignment) changes nothing -- by
construction, not by keeping lists of attributes in sync.  Its arrays are read-only and
``hidden`` refuses item assignment, so ``Odometer.state()`` can hand it out without a copy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import StateError
from .manifest import Manifest
from .zero_velocity import StillRun, track_shape

__all__ = ["FrozenDict", "OdometerState", "checked_state", "frozen_array", "initial_state", "sealed"]


def frozen_array(a: Any, dtype: type) -> NDArray:
    """``a`` as a read-only array of ``dtype`` that nothing else can write (copied unless it already is)."""
    if isinstance(a, np.ndarray) and a.dtype == dtype and not a.flags.writeable and a.base is None:
        return a
    out = np.array(a, dtype=dtype)
    out.flags.writeable = False
    return out


def sealed(a: NDArray, dtype: type) -> NDArray:
    """A new array the caller made (a step's output) made read-only in place; copied only if it does
    not own its memory (a view into a buffer something else may reuse)."""
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.base is None:
        a.flags.writeable = False
        return a
    return frozen_array(a, dtype)


class FrozenDict(dict):
    """A ``dict`` that refuses changes (``OdometerState.hidden``: still a dict to ``isinstance``)."""

    def _refuse(self, *args: object, **kwargs: object) -> None:
        raise TypeError("OdometerState.hidden is immutable")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _refuse  # type: ignore[assignment]
    __ior__ = _refuse  # type: ignore[assignment]

    def __reduce__(self) -> tuple:
        return FrozenDict, (dict(self),)


@dataclass(frozen=True)
class OdometerState:
    """The streaming state between two steps (immutable; ``Odometer.state()`` / ``load_state``).

    Before the first frame of a stream ``initialised`` is False, ``pose`` / ``pose_covariance``
    are the origin the stream will start from (identity and zeros, or the last pose with
    ``reset(keep_pose=True)``) and ``attitude`` is the AGE start given to ``reset(R_world_cam0=)``
    (None: the first IMU block's gravity alignment).  The trajectory is not part of it
    (``Odometer.trajectory``, :class:`~dbvio_runtime.results.TrajectoryRecorder`).
    """

    model_id: str
    initialised: bool
    index: int  #: index of the last accepted frame (0 after the first)
    last_time_s: float | None  #: its time (s, IMU clock)
    frame_shape: tuple[int, ...] | None  #: the stream's frame size after the camera remap
    prev_rgb: NDArray[np.float32] | None  #: (3, h, w) pre-processed previous frame
    prev_depth: NDArray[np.float32] | None  #: (1, h, w) its depth input (models with DGF)
    hidden: dict[str, NDArray[np.float32]]  #: recurrent state by graph input name
    attitude: NDArray[np.float64] | None  #: 3x3 AGE attitude R_world_cam at the last frame
    imu_tail: NDArray[np.float64]  #: (m, 7) IMU rows from the last one at or before the last frame
    pose: NDArray[np.float64]  #: 4x4 T_world_cam of the last frame
    pose_covariance: NDArray[np.float64] | None = None  #: 6x6, propagated since the stream started
    recent_intervals: tuple[float, ...] = field(default=())  #: the last frame intervals (FRAME_DROPPED)
    still_run: StillRun = field(default=StillRun())  #: what the zero-velocity image test carries

    def replace(self, **changes: Any) -> OdometerState:
        return dataclasses.replace(self, **changes)


def initial_state(manifest: Manifest, model_id: str, pose: NDArray[np.float64] | None = None,
                  pose_covariance: NDArray[np.float64] | None = None,
                  attitude: NDArray[np.float64] | None = None) -> OdometerState:
    """The state before the first frame of a stream, starting at ``pose`` (identity by default)."""
    hidden = FrozenDict({s.input: frozen_array(np.zeros(s.concrete_shape(1)), np.float32) for s in manifest.states})
    return OdometerState(
        model_id=model_id, initialised=False, index=0, last_time_s=None, frame_shape=None, prev_rgb=None,
        prev_depth=None, hidden=hidden, attitude=None if attitude is None else frozen_array(attitude, np.float64),
        imu_tail=frozen_array(np.empty((0, 7)), np.float64),
        pose=frozen_array(np.eye(4) if pose is None else pose, np.float64),
        pose_covariance=frozen_array(np.zeros((6, 6)) if pose_covariance is None else pose_covariance, np.float64),
    )


def checked_state(s: object, manifest: Manifest, model_id: str) -> OdometerState:
    """``s`` validated against this model and normalised to read-only arrays (``load_state``)."""
    if not isinstance(s, OdometerState):
        raise StateError(f"expected an OdometerState, got {type(s).__name__}")
    if s.model_id != model_id:
        raise StateError("state snapshot belongs to a different model")
    want = {st.input: st.concrete_shape(1) for st in manifest.states}
    if set(s.hidden) != set(want) or any(np.shape(s.hidden[k]) != v for k, v in want.items()):
        raise StateError("state snapshot's hidden tensors do not match this model")
    h, w = manifest.input_height, manifest.input_width
    if s.initialised and (s.prev_rgb is None or np.shape(s.prev_rgb) != (3, h, w)):
        raise StateError("state snapshot's previous frame does not match this model")
    if (s.attitude is None and s.initialised) or (s.attitude is not None and np.shape(s.attitude) != (3, 3)) \
            or np.shape(s.pose) != (4, 4) or np.ndim(s.imu_tail) != 2 \
            or (s.pose_covariance is not None and np.shape(s.pose_covariance) != (6, 6)):
        raise StateError("state snapshot is malformed")
    run = s.still_run
    track = track_shape(h, w)
    if not isinstance(run, StillRun) or isinstance(run.frames, bool) or not isinstance(run.frames, int) \
            or run.frames < 0 or any(a is not None and np.shape(a) != track for a in (run.anchor, run.last)):
        raise StateError(f"state snapshot's zero-velocity run is malformed (its track images must be {track})")
    opt = lambda a, dt: None if a is None else frozen_array(a, dt)  # noqa: E731
    return s.replace(
        prev_rgb=opt(s.prev_rgb, np.float32), prev_depth=opt(s.prev_depth, np.float32),
        hidden=FrozenDict({k: frozen_array(v, np.float32) for k, v in s.hidden.items()}),
        attitude=opt(s.attitude, np.float64), imu_tail=frozen_array(s.imu_tail, np.float64),
        pose=frozen_array(s.pose, np.float64),
        pose_covariance=frozen_array(np.zeros((6, 6)) if s.pose_covariance is None else s.pose_covariance,
                                     np.float64),
        recent_intervals=tuple(float(v) for v in s.recent_intervals),
        still_run=StillRun(opt(run.anchor, np.uint8), run.frames, opt(run.last, np.uint8)),
    )
