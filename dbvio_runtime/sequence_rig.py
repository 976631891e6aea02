"""A recorded sequence's own rig (camera, extrinsics, clock offset, stereo partner) and frame-rate matching.

Why: ``dbvio-run`` must run a sequence with *its* calibration, not the training rig's:
the camera model (remapped into the model's virtual camera), ``T_body_cam`` (AGE and gravity
alignment), Kalibr's ``timeshift_cam_imu`` and, for stereo depth, the second camera.  Sources:

* a EuRoC-layout folder: ``mav0/cam0/sensor.yaml`` (``T_BS`` = body <- cam0, intrinsics,
  distortion), ``mav0/imu0/sensor.yaml`` (``T_BS`` of the IMU, taken out), ``mav0/cam1/sensor.yaml``;
* a Kalibr ``camchain-imucam.yaml`` (``--camchain``), which overrides the folder's files.

Frame rate: the model predicts the displacement over its training frame interval
(``Manifest.frame_interval_s``).  :func:`decimation_factor` says how many frames of a faster
camera make one training interval (EuRoC's 20 Hz for a 10 Hz model: 2; the skipped frames'
IMU is carried on), and refuses rates it cannot match.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .camera import CameraModel, kalibr_T_cam_cam0, read_euroc_camera, read_kalibr_camchain
from .errors import FrameRateError
from .geometry import se3_inverse

#: how far (relative) a sequence's interval x factor may be from the training interval
FRAME_RATE_TOLERANCE = 0.1


@dataclass(frozen=True)
class SequenceRig:
    """What a sequence says about its sensors (``None``: not given by any file)."""

    camera: CameraModel | None = None  #: cam0 (the odometry camera)
    T_body_cam: NDArray[np.float64] | None = None  #: IMU <- cam0
    time_offset_s: float = 0.0  #: added to camera times (Kalibr's t_imu = t_cam + shift)
    right: CameraModel | None = None  #: cam1, for stereo depth
    T_right_left: NDArray[np.float64] | None = None  #: cam1 <- cam0
    source: str = "none"  #: which files gave it


def euroc_rig(seq_dir: str | Path) -> SequenceRig:
    """The rig of a EuRoC-layout folder from its ``sensor.yaml`` files (absent files: fields None)."""
    root = Path(seq_dir)
    mav = root / "mav0" if (root / "mav0").is_dir() else root
    cam0_yaml, imu_yaml, cam1_yaml = mav / "cam0" / "sensor.yaml", mav / "imu0" / "sensor.yaml", mav / "cam1" / "sensor.yaml"
    if not cam0_yaml.is_file():
        return SequenceRig()
    cam0, T_b0 = read_euroc_camera(cam0_yaml, imu_yaml)
    right = T_rl = None
    if cam1_yaml.is_file():
        right, T_b1 = read_euroc_camera(cam1_yaml, imu_yaml)
        T_rl = se3_inverse(T_b1) @ T_b0
    return SequenceRig(cam0, T_b0, 0.0, right, T_rl, source=str(cam0_yaml))


def kalibr_rig(camchain: str | Path, left: int = 0, right: int | None = 1) -> SequenceRig:
    """The rig of a Kalibr camchain (``camchain-imucam.yaml`` for the IMU extrinsics and time shift)."""
    cams = read_kalibr_camchain(camchain)
    c0 = cams[left]
    T_bc = c0.T_body_cam if c0.T_cam_imu is not None else None
    r = T_rl = None
    if right is not None and right < len(cams):
        r = cams[right].camera
        T_rl = kalibr_T_cam_cam0(cams, right) @ se3_inverse(kalibr_T_cam_cam0(cams, left))
    return SequenceRig(c0.camera, T_bc, c0.timeshift_cam_imu, r, T_rl, source=str(camchain))


def decimation_factor(frame_times_s: NDArray, training_interval_s: float | None,
                      tolerance: float = FRAME_RATE_TOLERANCE) -> int:
    """Every how many frames to run the model so its pairs span the training interval.

    1 when the model records no interval (nothing to match) or the rates agree; n when the
    camera is n times faster; :class:`FrameRateError` when the camera is slower than the
    training rate or no whole factor lands within ``tolerance``.
    """
    t = np.asarray(frame_times_s, dtype=np.float64)
    if training_interval_s is None or t.size < 2:
        return 1
    dt = float(np.median(np.diff(t)))
    ratio = training_interval_s / dt
    n = max(int(round(ratio)), 1)
    if abs(n * dt - training_interval_s) > tolerance * training_interval_s:
        raise FrameRateError(
            f"the sequence's frame interval {dt * 1e3:.1f} ms does not divide the model's training interval "
            f"{training_interval_s * 1e3:.1f} ms (ratio {ratio:.2f}): the model predicts displacements per training "
            "interval, so it cannot run on this rate (resample the frames, or train at this rate)")
    return n
