"""A small torch-free reader of EuRoC-layout sequences for ``dbvio-run``.

Layout (``SEQ/mav0/``): ``cam0/data.csv`` (``#timestamp [ns],filename``) with images in
``cam0/data/``; ``imu0/data.csv`` (``#timestamp [ns],w_xyz rad/s,a_xyz m/s^2``); optional
``depth0/data.csv`` + ``depth0/data/`` with one depth map per camera frame (same
timestamps): ``.npy`` float metres, 16-bit PNG in millimetres, or float32 TIFF in metres;
optional ``cam1/data.csv`` + ``cam1/data/``: the stereo partner (same timestamps as cam0).
Calibration (``sensor.yaml``) is read by :func:`dbvio_runtime.sequence_rig.euroc_rig`.
Rows, images and depth maps are read by :mod:`dbvio_runtime.formats` (RGB out, the same
readers as the training loader ``dbvio_train.data.euroc``, which reads ground truth too); every
malformed file raises :class:`~dbvio_runtime.errors.DataFormatError` naming the file (and line).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import DataFormatError
from .file_sequence import FileSequence
from .formats import parse_floats, parse_ns, read_depth_file, read_rows

__all__ = ["EurocSequence", "read_depth_file"]


def _synced_files(folder: Path, t_ns: NDArray[np.int64], mismatch: str) -> tuple[Path, ...] | None:
    """The files of an optional stream (``depth0``, ``cam1``) stamped exactly like cam0; None if absent."""
    csv = folder / "data.csv"
    if not csv.is_file():
        return None
    rows, lines = read_rows(csv, 2, ",", min_cols=True, what="EuRoC image list")
    ts = parse_ns(csv, rows, lines)
    if ts.shape != t_ns.shape or np.any(ts != t_ns):
        raise DataFormatError(mismatch, csv)
    return tuple(folder / "data" / r[1] for r in rows)


@dataclass(frozen=True)
class EurocSequence(FileSequence):
    """Frame list, IMU stream and optional depth and cam1 lists of one EuRoC-layout sequence
    (loaders: :class:`~dbvio_runtime.file_sequence.FileSequence`)."""

    right_name = "cam1"

    root: Path
    frame_times_ns: NDArray[np.int64]
    frame_files: tuple[Path, ...]
    imu: NDArray[np.float64]  # (M, 7) [t_s, gyro, acc]
    depth_files: tuple[Path, ...] | None
    right_files: tuple[Path, ...] | None = None

    @classmethod
    def open(cls, seq_dir: str | Path) -> EurocSequence:
        root = Path(seq_dir)
        mav = root / "mav0" if (root / "mav0").is_dir() else root
        cam_csv = mav / "cam0" / "data.csv"
        rows, lines = read_rows(cam_csv, 2, ",", min_cols=True, what="EuRoC cam0")
        t = parse_ns(cam_csv, rows, lines)
        files = tuple(mav / "cam0" / "data" / r[1] for r in rows)

        imu_csv = mav / "imu0" / "data.csv"
        irows, ilines = read_rows(imu_csv, 7, ",", min_cols=True, what="EuRoC imu0")
        imu = np.empty((len(irows), 7))
        imu[:, 1:] = parse_floats(imu_csv, irows, ilines, start_col=1)
        imu[:, 0] = parse_ns(imu_csv, irows, ilines).astype(np.float64) * 1e-9

        depth_files = _synced_files(mav / "depth0", t, "depth timestamps must equal the camera timestamps")
        right_files = _synced_files(mav / "cam1", t, "cam1 timestamps must equal cam0's (a synchronised stereo pair)")
        return cls(root, t, files, imu, depth_files, right_files)
