"""KITTI odometry loader with the IMU of the matching raw drive (OXTS) -> `Sequence`.

Layout read (``odometry_root`` is the benchmark's ``dataset`` folder)::

    odometry_root/sequences/XX/{image_2/*.png, times.txt, calib.txt}
    odometry_root/poses/XX.txt
    raw_root/<date>/{calib_imu_to_velo.txt, calib_velo_to_cam.txt[, calib_cam_to_cam.txt]}
    raw_root/<date>/<date>_drive_<nnnn>_extract/oxts/{timestamps.txt, data/0000000000.txt ...}
                                                 [image_02/timestamps.txt]

``raw_root`` defaults to ``odometry_root/raw``.  Sequence XX maps to a raw drive and frame
range through :data:`ODOMETRY_TO_RAW` (the table of the KITTI odometry devkit); sequence 03's
drive is not in the raw release, so 03 is rejected.

Choices (each one a known trap of learned-VIO code):

* **Camera / poses.** ``image_2`` is the left colour camera; ``K`` is ``P2[:, :3]``.  The
  poses (``T_world_cam``, 12 numbers a row, world = first camera) are those of rectified
  cam0; as in the common learned-VIO setups they are used for ``image_2`` as they are (the
  two rectified cameras share their rotation and sit ~6 cm apart along x, so the relative
  motions differ only by that lever arm).
* **Extrinsic.** ``T_bc = inv(R_rect_00 @ T_cam0_velo @ T_velo_imu)``: the IMU to rectified
  cam0 (the frame of the poses).  ``R_rect_00`` comes from ``calib_cam_to_cam.txt`` and is the
  identity when that file is absent (unrectified cam0; R_rect_00 is a < 1 degree rotation).
* **IMU.** OXTS body-frame ``ax ay az`` (fields 11-13) and ``wx wy wz`` (fields 17-19),
  never the earth-tangent ``af al au`` / ``wf wl wu``.  The unsynced ``_extract`` drive
  (~100 Hz) is preferred; ``_sync`` (10 Hz) is accepted with a warning.
* **IMU validation** (reported in ``seq.imu_report`` and by ``warnings.warn``; records are
  placed by their timestamps, never by row count): unsorted records are sorted (warning),
  duplicate stamps keep the first record (warning), a timestamp line without its data file
  is a dropped record (warning), gaps > :data:`REPORT_GAP_S` (or 1.5 record intervals, for the
  10 Hz sync stream) are reported and bridged
  linearly, a gap > :data:`MAX_BRIDGE_GAP_S` inside the frame span or a stream that does not
  cover the first/last frame is a :class:`DataFormatError`.  The validated stream is
  resampled with ``np.interp`` onto a uniform ``imu_rate_hz`` grid (the last sample is put
  exactly on the stream end if the grid misses it).
* **Clock.** ``times_s`` are the odometry ``times.txt`` (seconds from the drive start).  The
  IMU clock is tied to it by the raw time of the first frame, raw frame ``start``: taken from
  ``image_02/timestamps.txt`` of the ``_sync`` drive (whose frame numbering the odometry table
  uses), else of the ``_extract`` drive, else (warning) assumed to be the first OXTS stamp +
  ``start`` mean frame intervals of ``times.txt``.
* **Attitude.** The world is the first camera, not gravity aligned: AGE starts, as for every
  source, from the gravity direction of the first IMU samples (``Sequence.initial_attitude``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbvio_runtime.kitti_reader import (  # noqa: F401 -- the reader's names, as before
    ODOMETRY_TO_RAW,
    SEQUENCES_WITHOUT_IMU,
    KittiImuReport,
    kitti_T_body_cam,
    parse_kitti_timestamp,
    read_kitti_odometry,
    read_kitti_timestamps,
    read_oxts,
    read_rigid_calib,
)

from .formats import imread_rgb, read_depth_file
from .sequence import Sequence


def load_kitti(
    odometry_root: str | Path,
    seq_id: str | int,
    raw_root: str | Path | None = None,
    imu_rate_hz: float = 100.0,
    name: str | None = None,
    cache_images: bool = False,
    clock_offset_s: float | None = None,
) -> Sequence:
    """Read KITTI odometry sequence ``seq_id`` with its raw-drive IMU (see the module docstring).

    The result also carries ``imu_report`` (:class:`KittiImuReport`), ``time_origin_ns`` (raw
    clock of ``times_s == 0``), ``frame_files``, ``raw_frames`` (raw frame index per frame),
    ``segments`` (frame ranges no IMU gap crosses: :func:`~dbvio_train.data.sequence.split_segments`
    cuts them) and ``depth_provenance`` (the ``dbvio-depth`` manifest of ``depth_2``, or None).
    ``clock_offset_s``: the camera-IMU tie when the ``_sync`` drive's image timestamps are absent.
    """
    from dbvio_runtime.depth_provenance import read_depth_manifest

    k = read_kitti_odometry(odometry_root, seq_id, raw_root, imu_rate_hz, clock_offset_s=clock_offset_s)
    frame_files, depth_files = k.frame_files, k.depth_files
    seq = Sequence(
        name=name or f"kitti_{k.sid}",
        times_s=k.times_s,
        T_world_cam=k.T_world_cam,
        imu=k.imu,
        T_bc=k.T_bc,
        K=k.K,
        image_size=k.image_size,
        rgb_loader=lambda i: imread_rgb(frame_files[i]),
        depth_loader=None if depth_files is None else (lambda i: read_depth_file(depth_files[i], k.image_size)),
        cache_images=cache_images,
    )
    seq.imu_report = k.imu_report
    seq.time_origin_ns = k.time_origin_ns
    seq.frame_files = frame_files
    seq.raw_frames = np.arange(k.start, k.start + len(frame_files))
    seq.depth_files = depth_files
    seq.segments = k.segments
    seq.dropped = list(k.imu_report.dropped)
    seq.depth_provenance = read_depth_manifest(k.seq_dir / "depth_2") if depth_files is not None else None
    return seq
