"""A small torch-free reader of EuRoC-layout sequences for ``dbvio-run``.

Layout (``SEQ/mav0/``): ``cam0/data.csv`` (``#timestamp [ns],filename``) with images in
``cam0/data/``; ``imu0/data.csv`` (``#timestamp [ns],w_xyz rad/s,a_xyz m/s^2``); optional
``depth0/data.csv`` + ``depth0/data/`` with one depth map per camera frame (same
timestamps): ``.npy`` float metres, 16-bit PNG in millimetres, or float32 TIFF in metres;
optional ``cam1/data.csv`` + ``cam1/data/``: the stereo partner (same timestamps as cam0).
Calibration (``sensor.yaml``) is read by :func:`dbvio_runtime.sequence_rig.euroc_rig`.
OpenCV reads BGR: frames are converted to RGB here, at the edge.  Every malformed file
raises :class:`~dbvio_runtime.errors.DataFormatError` naming the file (and line).
The training side's full loader is ``dbvio_train.data.euroc``; this one reads only what
the runtime needs.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import DataFormatError


def _read_csv(path: Path, min_cols: int) -> tuple[list[list[str]], list[int]]:
    if not path.is_file():
        raise DataFormatError("missing file", path)
    rows, lines = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for ln, raw in enumerate(f, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            fields = [x.strip() for x in s.split(",")]
            if len(fields) < min_cols:
                raise DataFormatError(f"expected {min_cols} comma-separated fields, got {len(fields)}", path, ln)
            rows.append(fields)
            lines.append(ln)
    if not rows:
        raise DataFormatError("no data rows", path)
    return rows, lines


def _ns(field: str, path: Path, line: int) -> int:
    try:
        return int(field)
    except ValueError:
        raise DataFormatError(f"timestamp {field!r} is not an integer (ns)", path, line) from None


def _increasing(t: NDArray[np.int64], lines: list[int], path: Path) -> None:
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise DataFormatError("timestamps are not strictly increasing", path, lines[int(bad[0]) + 1])


def _synced_files(folder: Path, t_ns: NDArray[np.int64], mismatch: str) -> tuple[Path, ...] | None:
    """The files of an optional stream (``depth0``, ``cam1``) stamped exactly like cam0; None if absent."""
    csv = folder / "data.csv"
    if not csv.is_file():
        return None
    rows, lines = _read_csv(csv, 2)
    ts = np.array([_ns(r[0], csv, ln) for r, ln in zip(rows, lines)], dtype=np.int64)
    if ts.shape != t_ns.shape or np.any(ts != t_ns):
        raise DataFormatError(mismatch, csv)
    return tuple(folder / "data" / r[1] for r in rows)


@dataclass(frozen=True)
class EurocSequence:
    """Frame list, IMU stream and optional depth list of one EuRoC-layout sequence."""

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
        rows, lines = _read_csv(cam_csv, 2)
        t = np.array([_ns(r[0], cam_csv, ln) for r, ln in zip(rows, lines)], dtype=np.int64)
        _increasing(t, lines, cam_csv)
        files = tuple(mav / "cam0" / "data" / r[1] for r in rows)

        imu_csv = mav / "imu0" / "data.csv"
        irows, ilines = _read_csv(imu_csv, 7)
        imu = np.empty((len(irows), 7))
        for i, (r, ln) in enumerate(zip(irows, ilines)):
            imu[i, 0] = _ns(r[0], imu_csv, ln) * 1e-9
            try:
                vals = [float(x) for x in r[1:7]]
            except ValueError:
                raise DataFormatError(f"non-numeric IMU field in {r[1:7]}", imu_csv, ln) from None
            if not np.all(np.isfinite(vals)):
                raise DataFormatError("IMU row holds NaN or Inf", imu_csv, ln)
            imu[i, 1:] = vals
        t_imu_ns = np.array([_ns(r[0], imu_csv, ln) for r, ln in zip(irows, ilines)], dtype=np.int64)
        _increasing(t_imu_ns, ilines, imu_csv)

        depth_files = _synced_files(mav / "depth0", t, "depth timestamps must equal the camera timestamps")
        right_files = _synced_files(mav / "cam1", t, "cam1 timestamps must equal cam0's (a synchronised stereo pair)")
        return cls(root, t, files, imu, depth_files, right_files)

    def __len__(self) -> int:
        return len(self.frame_files)

    def load_rgb(self, i: int) -> NDArray[np.uint8]:
        return _read_rgb(self.frame_files[i])

    def load_right(self, i: int) -> NDArray[np.uint8]:
        """cam1's frame i as RGB (grey images come replicated, as cam0's)."""
        if self.right_files is None:
            raise DataFormatError("the sequence has no cam1 (stereo partner)", self.root)
        return _read_rgb(self.right_files[i])

    def load_depth(self, i: int) -> NDArray[np.float32] | None:
        if self.depth_files is None:
            return None
        return read_depth_file(self.depth_files[i])

    def imu_blocks(self, time_offset_s: float = 0.0) -> Iterator[tuple[int, float, NDArray[np.float64]]]:
        """``(i, t_s, block)``: per frame, the IMU since the previous block up to the first sample >= t.

        ``t_s`` is the camera time; blocks are cut at ``t_s + time_offset_s`` (the frame in the
        IMU clock, Kalibr's ``t_imu = t_cam + shift``), where the odometer will put the frame.
        """
        t_imu = self.imu[:, 0]
        start = 0
        for i, t_ns in enumerate(self.frame_times_ns):
            t_s = float(t_ns) * 1e-9
            end = min(int(np.searchsorted(t_imu, t_s + time_offset_s, side="left")) + 1, t_imu.size)
            yield i, t_s, self.imu[start:end]
            start = max(start, end)


def _read_rgb(path: Path) -> NDArray[np.uint8]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataFormatError("cannot read image", path)
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def read_depth_file(path: Path) -> NDArray[np.float32]:
    """A depth map in metres: ``.npy`` (float m), 16-bit PNG (mm), float TIFF/EXR (m)."""
    if not path.is_file():
        raise DataFormatError("missing depth file", path)
    if path.suffix == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DataFormatError(f"unreadable .npy depth: {e}", path) from None
        if d.dtype.kind != "f" or d.ndim != 2:
            raise DataFormatError(f"depth .npy must be a 2-D float array in metres, got {d.dtype} {d.shape}", path)
        return d.astype(np.float32)
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2:
        raise DataFormatError("cannot read a single-channel depth image", path)
    if d.dtype == np.uint16:
        return d.astype(np.float32) / 1000.0
    if d.dtype.kind == "f":
        return d.astype(np.float32)
    raise DataFormatError(f"depth image dtype {d.dtype}: expected uint16 mm or float m", path)
