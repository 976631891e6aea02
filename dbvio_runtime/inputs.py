"""A step's inputs, validated before anything runs (pure): the step contract lives here.

* ``frame``: uint8 ``(H, W, 3)`` **RGB** (convert OpenCV BGR first) or grey ``(H, W)`` /
  ``(H, W, 1)`` (replicated to three channels), any size >= 8x8 (resized to the manifest's input
  size); the size may not change within a stream.  With a ``camera`` (:class:`Rig`) the frame
  must have that camera's resolution and is first remapped into the manifest's virtual camera
  (depth too, nearest), and the timestamp is moved into the IMU clock by ``time_offset_s``.
* ``imu``: ``(n, 7) = [t_s, gyro_xyz rad/s, acc_xyz m/s^2]`` body frame, the samples that arrived
  since the previous frame, at any rate (:func:`dbvio_runtime.imu.validate_imu`, plus the options'
  size and magnitude limits).  The odometer keeps the tail of the previous block
  (:class:`~dbvio_runtime.imu_buffer.ImuBuffer`), so the pair's window ``[t_prev, t]`` starts
  covered; the block must reach ``t`` (within ``options.edge_tolerance_s``): deliver the samples up
  to and including the first one at or after the frame time.  The window is resampled to the
  manifest's ``k + 1`` samples (:func:`dbvio_runtime.imu.resample_imu`, the training side's rule).
  A dropout longer than ``options.max_imu_gap_s`` inside the interval is refused
  (``ImuWindowError``), as is a frame interval longer than ``options.max_gap_s`` (``TimestampError``)
  or shorter than ``options.min_interval_fraction`` of the training interval (``FrameRateError``).
  If the IMU never covers the interval (e.g. it starts after the first frame), ``reset()``.
* ``timestamp`` (s): the frame time; **if None, the time of the block's last IMU sample**.  It must
  increase strictly.
* ``depth``: float ``(H, W)`` metres for models with DGF (or a depth source); ignored otherwise.
* The **first** frame of a stream needs an AGE start: ``reset(R_world_cam0=)`` (or, deprecated and
  kept for one release, ``step(R_world_cam0=)`` on that frame, which warns), else the gravity
  alignment of its IMU block composed with ``R_bc`` (then the block must not be empty).
"""

from __future__ import annotations

import numbers
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import FrameRateError, ImuWindowError, InputError, NonFiniteInputError, TimestampError
from .imu import gravity_alignment, validate_imu
from .imu_buffer import ImuBuffer, ImuWindow
from .preprocess import as_rgb_frame, check_depth_map, check_rgb_frame

if TYPE_CHECKING:
    from .camera import CameraModel, CameraRemap
    from .manifest import Manifest
    from .options import OdometerOptions
    from .stream_state import OdometerState

__all__ = ["Rig", "StepInput", "as_array", "check_depth", "check_imu_block", "check_rotation", "check_time",
           "validate_step"]


def as_array(x: object, name: str) -> NDArray:
    """``np.asarray`` that turns NumPy's own failures (ragged lists, odd objects) into InputError."""
    if isinstance(x, np.ndarray):
        return x
    try:
        return np.asarray(x)
    except (ValueError, TypeError) as e:
        raise InputError(f"{name}: not convertible to an array: {e}") from None


@dataclass(frozen=True)
class Rig:
    """The real rig: camera remap, extrinsics and clock offset (validated once, by :meth:`create`).

    Why: the network was trained on one camera and one rig.  A sequence from another rig must show
    the network the virtual camera's geometry (``CameraRemap``) and must integrate AGE and align
    gravity with its own ``R_bc``; with the training rig's the attitude prior would be rotated by
    the difference between the two mountings.
    """

    camera: CameraModel | None
    remap: CameraRemap | None
    T_body_cam: NDArray[np.float64]  #: 4x4 IMU <- camera
    time_offset_s: float  #: added to frame times (Kalibr: t_imu = t_cam + shift)

    @property
    def R_bc(self) -> NDArray[np.float64]:
        return self.T_body_cam[:3, :3]

    @classmethod
    def create(cls, manifest: Manifest, camera: Any = None, T_body_cam: ArrayLike | None = None,
               time_offset_s: float = 0.0) -> Rig:
        from .camera import MIN_VIEW_COVERAGE, CameraModel, CameraRemap, PartialViewWarning, check_rigid
        from .errors import CameraMismatchError, DbvioRuntimeError

        remap = None
        if camera is not None:
            if not isinstance(camera, CameraModel):
                raise InputError(f"camera: expected a dbvio_runtime.camera.CameraModel, got {type(camera).__name__}")
            if manifest.camera is None:
                raise CameraMismatchError("camera given, but the model folder records no virtual camera "
                                          "(preprocessing.camera): re-export it with this version to remap frames")
            remap = CameraRemap(camera, manifest.camera)
            if remap.coverage < MIN_VIEW_COVERAGE:
                warnings.warn(PartialViewWarning(remap.coverage, camera.source), stacklevel=2)
        if T_body_cam is None:
            T = np.array(manifest.T_body_cam, dtype=np.float64)
        else:
            try:
                T = check_rigid(as_array(T_body_cam, "T_body_cam"), None, "T_body_cam")
            except DbvioRuntimeError as e:
                raise InputError(str(e)) from None
        T.flags.writeable = False
        if isinstance(time_offset_s, bool) or not isinstance(time_offset_s, numbers.Real) \
                or not np.isfinite(float(time_offset_s)) or abs(float(time_offset_s)) > 10.0:
            raise InputError("time_offset_s must be a finite number of seconds (|offset| <= 10), "
                             f"got {time_offset_s!r}")
        return cls(camera, remap, T, float(time_offset_s))

    def to_virtual_camera(self, frame: NDArray[np.uint8], depth: object, depth_required: bool
                          ) -> tuple[NDArray[np.uint8], object]:
        """Frame (and, for DGF models, depth) remapped into the model's virtual camera."""
        if self.remap is None:
            return frame, depth
        frame = self.remap.frame(frame)
        if depth is not None and depth_required:
            depth = self.remap.depth(check_depth_map(as_array(depth, "depth")))
        return frame, depth


@dataclass(frozen=True)
class StepInput:
    """One validated call: the frame in the virtual camera, the IMU block, the time in the IMU clock,
    the depth map (None: not needed, or the depth source makes it), and either the first frame's AGE
    start ``R_world_cam0`` or the interval's :class:`~dbvio_runtime.imu_buffer.ImuWindow`."""

    frame: NDArray[np.uint8]
    imu: NDArray[np.float64]
    t_s: float
    depth_m: NDArray[np.float32] | None
    R_world_cam0: NDArray[np.float64] | None = None
    imu_window: ImuWindow | None = None


def check_imu_block(imu: object, opts: OdometerOptions) -> NDArray[np.float64]:
    """:func:`~dbvio_runtime.imu.validate_imu` (empty blocks allowed) plus the options' limits."""
    a = as_array(imu, "imu")
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, 7)
    if a.ndim == 2 and a.shape[0] > opts.max_imu_samples:
        raise ImuWindowError(f"imu: {a.shape[0]} samples in one block exceed max_imu_samples {opts.max_imu_samples}")
    a = validate_imu(a, "imu", min_samples=0)
    if a.shape[0] and (np.abs(a[:, 1:4]).max() > opts.max_abs_gyro_rad_s
                       or np.abs(a[:, 4:7]).max() > opts.max_abs_acc_m_s2):
        raise InputError("imu: gyro/acc magnitudes beyond max_abs_gyro_rad_s / max_abs_acc_m_s2 "
                         "(units must be rad/s and m/s^2)")
    return a


def check_time(timestamp: object, imu: NDArray[np.float64]) -> float:
    if timestamp is None:
        if imu.shape[0] == 0:
            raise ImuWindowError("timestamp is None and the IMU block is empty: no time for this frame")
        return float(imu[-1, 0])
    if isinstance(timestamp, (bool, np.bool_)) or not isinstance(timestamp, numbers.Real):
        raise InputError(f"timestamp: expected seconds as a real number, got {type(timestamp).__name__}")
    t = float(timestamp)
    if not np.isfinite(t):
        raise NonFiniteInputError(f"timestamp: {t!r} is not finite")
    return t


def check_rotation(R: object, name: str = "R_world_cam0") -> NDArray[np.float64]:
    a = as_array(R, name)
    if a.dtype.kind not in "fiu" or a.shape != (3, 3):
        raise InputError(f"{name}: expected a (3, 3) rotation matrix, got {a.shape} {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise NonFiniteInputError(f"{name} holds NaN or Inf")
    if not np.allclose(a.T @ a, np.eye(3), atol=1e-6) or np.linalg.det(a) <= 0:
        raise InputError(f"{name} is not a rotation (orthonormal, det +1)")
    return a


def check_depth(depth: object, frame: NDArray[np.uint8], depth_required: bool,
                has_source: bool) -> NDArray[np.float32] | None:
    """The validated depth map (None: not needed, or the depth source will make it)."""
    if not depth_required:
        return None
    if depth is None:
        if not has_source:
            raise InputError("this model uses depth (DGF): pass depth= (metres) or give the odometer a depth_source")
        return None
    d = check_depth_map(as_array(depth, "depth"))
    if d.shape[:2] != frame.shape[:2]:
        raise InputError(f"depth: shape {d.shape} differs from the frame's {frame.shape[:2]}")
    return d


def _check_interval(t: float, t_prev: float, manifest: Manifest, opts: OdometerOptions) -> None:
    if t <= t_prev:
        raise TimestampError(f"frame time {t!r} s is not after the previous frame's {t_prev!r} s")
    if t - t_prev > opts.max_gap_s:
        raise TimestampError(f"frame interval {t - t_prev:.6f} s exceeds max_gap_s {opts.max_gap_s}")
    trained = manifest.frame_interval_s
    if trained is not None and opts.min_interval_fraction is not None \
            and t - t_prev < opts.min_interval_fraction * trained:
        raise FrameRateError(f"frame interval {(t - t_prev) * 1e3:.1f} ms is far below the model's training "
                             f"interval {trained * 1e3:.1f} ms: run every n-th frame and pass the skipped frames' "
                             "IMU on with the next one (dbvio_runtime.sequence_rig.decimation_factor)")


def validate_step(frame: ArrayLike, imu: ArrayLike, timestamp: float | None, depth: ArrayLike | None,
                  R_world_cam0: ArrayLike | None, *, state: OdometerState, manifest: Manifest,
                  opts: OdometerOptions, rig: Rig, buffer: ImuBuffer, has_depth_source: bool) -> StepInput:
    """Every check of one call against the current state, in the contract's order; raises the specific
    :class:`~dbvio_runtime.errors.DbvioRuntimeError` subclass and changes nothing."""
    f = check_rgb_frame(as_rgb_frame(as_array(frame, "frame")))  # grey (H, W) / (H, W, 1) -> 3 channels
    f, depth = rig.to_virtual_camera(f, depth, manifest.depth_required)  # checks the camera's resolution
    if state.frame_shape is not None and f.shape != state.frame_shape:
        raise InputError(f"frame: size {f.shape} differs from the stream's {state.frame_shape}")
    block = check_imu_block(imu, opts)
    t = check_time(timestamp, block)
    if timestamp is not None:
        t += rig.time_offset_s  # camera clock -> IMU clock (Kalibr: t_imu = t_cam + shift)
    R0 = window = None
    if not state.initialised:
        if R_world_cam0 is not None:
            R0 = check_rotation(R_world_cam0)
        elif state.attitude is not None:
            R0 = state.attitude  # given to reset()
        elif block.shape[0] == 0:
            raise ImuWindowError("first frame: no IMU samples to align with gravity; pass R_world_cam0 or IMU")
        else:
            R0 = gravity_alignment(block[:, 4:7]) @ rig.R_bc
    elif R_world_cam0 is not None:
        raise InputError("R_world_cam0 is only accepted on the first frame (or by reset())")
    else:
        t_prev = float(state.last_time_s)  # type: ignore[arg-type]  # set by the first step
        _check_interval(t, t_prev, manifest, opts)
        window = buffer.join(state.imu_tail, block, t_prev, t)
    d = check_depth(depth, f, manifest.depth_required, has_depth_source)
    return StepInput(f, block, t, d, R0, window)
