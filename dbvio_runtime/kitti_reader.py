"""KITTI odometry sequences with the IMU of the matching raw drive (OXTS): the one reader of training
(``dbvio_train.data.kitti.load_kitti``) and ``dbvio-run`` (:class:`KittiSequence`).

Layout read (``odometry_root`` is the benchmark's ``dataset`` folder)::

    odometry_root/sequences/XX/{image_2/*.png, times.txt, calib.txt}
    odometry_root/poses/XX.txt
    raw_root/<date>/{calib_imu_to_velo.txt, calib_velo_to_cam.txt, calib_cam_to_cam.txt}
    raw_root/<date>/<date>_drive_<nnnn>_extract/oxts/{timestamps.txt, data/0000000000.txt ...}
    raw_root/<date>/<date>_drive_<nnnn>_sync/image_02/timestamps.txt   (the camera clock)

Raw downloads needed per drive: ``<drive>_extract`` (the ~100 Hz OXTS; its ``oxts`` folder is
enough), ``<drive>_sync`` (``image_02/timestamps.txt``: the camera clock; its ``oxts`` is the
10 Hz fallback) and the day's ``<date>_calib``.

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
  cam0 (the frame of the poses).  ``R_rect_00`` comes from ``calib_cam_to_cam.txt``, which is
  required: without it the extrinsic would be the unrectified cam0's (off by R_rect_00, < 1 degree,
  a bias in every AGE attitude), so its absence is an error, not an identity.
* **IMU.** OXTS body-frame ``ax ay az`` (fields 11-13) and ``wx wy wz`` (fields 17-19),
  never the earth-tangent ``af al au`` / ``wf wl wu``.  The unsynced ``_extract`` drive
  (~100 Hz) is the documented default; ``_sync`` (10 Hz) is accepted with a warning (the k+1
  samples of a pair are then interpolated from 2 real records) and a coverage tolerance of its
  own clock's jitter (:data:`SYNC_JITTER_S`: its records are stamped a few ms off the frames).
* **IMU validation** (reported in ``seq.imu_report`` and by ``warnings.warn``; records are
  placed by their timestamps, never by row count): unsorted records are sorted (warning),
  duplicate stamps keep the first record (warning), a timestamp line without its data file
  is a dropped record (warning), so is a truncated record (a data file without its 30 fields);
  gaps > :data:`REPORT_GAP_S` (or 1.5 record intervals, for the 10 Hz sync stream) are reported
  and bridged linearly; a gap > :data:`MAX_BRIDGE_GAP_S` inside the frame span splits the
  frames into valid segments (``KittiOdometry.segments``: no frame pair spans the gap; training
  cuts its windows inside them, reported in ``imu_report.dropped``); a stream that does not
  cover the first/last frame is a :class:`DataFormatError`.  The validated stream is
  resampled with ``np.interp`` onto a uniform ``imu_rate_hz`` grid (the last sample is put
  exactly on the stream end if the grid misses it).
* **Clock.** ``times_s`` are the odometry ``times.txt`` (seconds from the drive start).  The
  IMU clock is tied to it by the raw time of the first frame, raw frame ``start``, taken from
  ``image_02/timestamps.txt`` of the ``_sync`` drive (whose frame numbering the odometry table
  uses).  It is never guessed: without that file the caller must give ``clock_offset_s`` (raw
  clock of frame ``start`` minus the first OXTS stamp, s; config ``data.kitti_clock_offset_s``),
  else :class:`DataFormatError` names the file to download (a guess from the mean frame
  interval was 0.31 s off on a real drive).
* **Attitude.** The world is the first camera, not gravity aligned: AGE starts, as for every
  source, from the gravity direction of the first IMU samples (``Sequence.initial_attitude``).
"""

from __future__ import annotations

import calendar
import re
import warnings
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .camera import kitti_calib_value as _calib_value
from .camera import read_kitti_calib_keys as read_calib_keys
from .errors import DataFormatError, InputError
from .file_sequence import FileSequence
from .formats import check_increasing, imread_rgb, parse_floats, read_rows, require_dir, require_file
from .geometry import se3_from_rt, se3_inverse

#: odometry sequence -> (raw date, drive number, first raw frame, last raw frame); 03: no raw data
ODOMETRY_TO_RAW: dict[str, tuple[str, str, int, int]] = {
    "00": ("2011_10_03", "0027", 0, 4540),
    "01": ("2011_10_03", "0042", 0, 1100),
    "02": ("2011_10_03", "0034", 0, 4660),
    "03": ("2011_09_26", "0067", 0, 800),
    "04": ("2011_09_30", "0016", 0, 270),
    "05": ("2011_09_30", "0018", 0, 2760),
    "06": ("2011_09_30", "0020", 0, 1100),
    "07": ("2011_09_30", "0027", 0, 1100),
    "08": ("2011_09_30", "0028", 1100, 5170),
    "09": ("2011_09_30", "0033", 0, 1590),
    "10": ("2011_09_30", "0034", 0, 1200),
}
SEQUENCES_WITHOUT_IMU = frozenset({"03"})

OXTS_NUM_FIELDS = 30
OXTS_ACC_COLS = (11, 12, 13)  # ax ay az: body frame (x forward, y left, z up), m/s^2
OXTS_GYRO_COLS = (17, 18, 19)  # wx wy wz: body frame, rad/s
#: IMU gaps longer than this (s) are reported
REPORT_GAP_S = 0.1
#: IMU gaps longer than this (s) inside the frame span are not bridged: an error
MAX_BRIDGE_GAP_S = 0.5
#: IMU kept around the frames (s): AGE's gravity alignment reads the first samples
IMU_MARGIN_S = 1.0
#: raw image timestamps and times.txt may disagree this much (s) over the sequence before a warning
CLOCK_MISMATCH_WARN_S = 0.05
#: the 10 Hz synced OXTS may start / end this far (s) inside the first / last frame (its stamps jitter
#: a few ms around the frames'); the stream is held constant over that bit
SYNC_JITTER_S = 0.02

_STAMP = re.compile(r"^(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?$")


@dataclass
class KittiImuReport:
    """What the OXTS validation found; attached to the loaded sequence as ``seq.imu_report``."""

    drive_dir: Path
    source: str  # "extract" (~100 Hz) or "sync" (10 Hz)
    clock: str  # how the IMU clock was tied to times.txt
    num_records: int = 0  # records used (after the fixes below)
    num_unsorted: int = 0  # records out of time order (sorted)
    num_duplicates: int = 0  # records with a repeated stamp (dropped)
    num_missing_files: int = 0  # timestamp lines without their data file (dropped records)
    num_truncated: int = 0  # data files without their 30 fields (dropped records)
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (start t_s, length s), > REPORT_GAP_S
    #: what was cut out: one line per unbridged gap (frames on each side, the pair dropped)
    dropped: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not (self.num_unsorted or self.num_duplicates or self.num_missing_files or self.num_truncated
                    or self.gaps)


def parse_kitti_timestamp(text: str, path: Path, line: int) -> int:
    """``"2011-10-03 12:55:34.910497697"`` -> integer nanoseconds since the Unix epoch (UTC)."""
    m = _STAMP.match(text.strip())
    if m is None:
        raise DataFormatError(f"timestamp {text.strip()!r} is not 'YYYY-MM-DD HH:MM:SS.fffffffff'", path, line)
    try:
        dt = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")
    except ValueError as e:
        raise DataFormatError(f"invalid timestamp {text.strip()!r}: {e}", path, line) from None
    frac_ns = int((m.group(2) or "0").ljust(9, "0"))
    return calendar.timegm(dt.timetuple()) * 1_000_000_000 + frac_ns


def read_kitti_timestamps(path: Path) -> tuple[NDArray[np.int64], list[int]]:
    """Every non-empty line of a raw ``timestamps.txt`` -> (ns, 1-based line numbers), file order."""
    require_file(path, "timestamps file")
    ts, lines = [], []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for ln, raw in enumerate(f, start=1):
            if raw.strip():
                ts.append(parse_kitti_timestamp(raw, path, ln))
                lines.append(ln)
    if not ts:
        raise DataFormatError("no timestamps", path)
    return np.asarray(ts, dtype=np.int64), lines


def read_rigid_calib(path: Path) -> NDArray[np.float64]:
    """A raw-drive ``R: (9) / T: (3)`` calibration file -> 4x4 transform."""
    keys = read_calib_keys(path)
    R = _calib_value(keys, "R", 9, path).reshape(3, 3)
    t = _calib_value(keys, "T", 3, path)
    return se3_from_rt(R, t)


def kitti_T_body_cam(date_dir: Path) -> NDArray[np.float64]:
    """``T_body_cam`` (IMU <- rectified cam0) of a raw recording day (see the module docstring)."""
    T_velo_imu = read_rigid_calib(date_dir / "calib_imu_to_velo.txt")
    T_cam_velo = read_rigid_calib(date_dir / "calib_velo_to_cam.txt")
    T_rect = np.eye(4)
    c2c = date_dir / "calib_cam_to_cam.txt"
    if not c2c.is_file():  # never the identity: R_rect_00 rotates the poses' frame (< 1 deg, but a bias)
        raise DataFormatError(f"missing calib_cam_to_cam.txt (R_rect_00, the rectification of cam0, the poses' "
                              f"frame): download the day's calibration {date_dir.name}_calib", c2c)
    T_rect[:3, :3] = _calib_value(read_calib_keys(c2c), "R_rect_00", 9, c2c).reshape(3, 3)
    return se3_inverse(T_rect @ T_cam_velo @ T_velo_imu)


def _read_poses(path: Path) -> NDArray[np.float64]:
    rows, lines = read_rows(require_file(path, "poses file"), 12, what="KITTI pose")
    vals = parse_floats(path, rows, lines)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = vals.reshape(-1, 3, 4)
    return T


def _find_drive(raw_root: Path, date: str, drive: str) -> tuple[Path, str]:
    date_dir = require_dir(raw_root / date, f"raw recording day folder (raw_root={raw_root})")
    ext = date_dir / f"{date}_drive_{drive}_extract"
    if (ext / "oxts").is_dir():
        return ext, "extract"
    sync = date_dir / f"{date}_drive_{drive}_sync"
    if (sync / "oxts").is_dir():
        warnings.warn(f"{sync}: using the 10 Hz synced OXTS (the ~100 Hz '_extract' drive, the documented "
                      "default, is absent): the samples of each frame pair are interpolated from 2 real "
                      "records", stacklevel=3)
        return sync, "sync"
    raise DataFormatError(f"missing OXTS: neither {ext.name}/oxts nor {sync.name}/oxts exists", date_dir)


def read_oxts(drive_dir: Path, report: KittiImuReport) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Validated OXTS records -> (ns sorted unique, (n, 6) [gyro wx wy wz, acc ax ay az])."""
    oxts = drive_dir / "oxts"
    ts_path = oxts / "timestamps.txt"
    ts, ts_lines = read_kitti_timestamps(ts_path)
    data_dir = require_dir(oxts / "data", "OXTS data folder")
    keep_t, keep_v, keep_ln = [], [], []
    for i, (t, ln) in enumerate(zip(ts, ts_lines)):
        p = data_dir / f"{i:010d}.txt"
        if not p.is_file():
            report.num_missing_files += 1
            continue
        try:
            rows, lines = read_rows(p, OXTS_NUM_FIELDS)
        except DataFormatError as e:
            if "fields" not in str(e) and "no data rows" not in str(e):
                raise
            report.num_truncated += 1  # a truncated record (interrupted copy): dropped like a missing one
            report.dropped.append(f"{p.name}: truncated OXTS record ({e.args[0] if e.args else e})")
            continue
        if len(rows) != 1:
            raise DataFormatError(f"an OXTS record holds one line, got {len(rows)}", p, lines[1])
        v = parse_floats(p, rows, lines)[0]
        keep_t.append(t)
        keep_v.append(v[list(OXTS_GYRO_COLS + OXTS_ACC_COLS)])
        keep_ln.append(ln)
    if report.num_truncated:
        warnings.warn(f"{data_dir}: {report.num_truncated} truncated OXTS records (dropped, skipped)", stacklevel=3)
    if report.num_missing_files:
        warnings.warn(f"{data_dir}: {report.num_missing_files} OXTS records have a timestamp but no data file "
                      "(dropped records, skipped)", stacklevel=3)
    if len(keep_t) < 2:
        raise DataFormatError("fewer than 2 OXTS records", ts_path)
    t = np.asarray(keep_t, dtype=np.int64)
    v = np.asarray(keep_v)
    ln = np.asarray(keep_ln)
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        report.num_unsorted = int(back.size)
        warnings.warn(f"{ts_path}:{ln[back[0] + 1]}: {back.size} OXTS timestamps go back in time; "
                      "records sorted by time", stacklevel=3)
        order = np.argsort(t, kind="stable")
        t, v, ln = t[order], v[order], ln[order]
    dup = np.flatnonzero(np.diff(t) == 0) + 1
    if dup.size:
        report.num_duplicates = int(dup.size)
        warnings.warn(f"{ts_path}:{ln[dup[0]]}: {dup.size} duplicate OXTS timestamps; the first record of each "
                      "is kept", stacklevel=3)
        t, v, ln = np.delete(t, dup), np.delete(v, dup, axis=0), np.delete(ln, dup)
    check_increasing(ts_path, t, ln.tolist())
    report.num_records = int(t.size)
    return t, v


def _raw_time_of_frame(drive_dir: Path, start: int, times: NDArray, oxts_t0_ns: int,
                       n: int, clock_offset_s: float | None = None) -> tuple[int, str]:
    """Raw clock (ns) of the first odometry frame, and how it was found (never guessed: see the docstring)."""
    date_dir = drive_dir.parent
    stem = drive_dir.name.rsplit("_", 1)[0]
    p = date_dir / f"{stem}_sync" / "image_02" / "timestamps.txt"
    if clock_offset_s is not None:
        if not np.isfinite(clock_offset_s):
            raise InputError(f"clock_offset_s must be a finite number of seconds, got {clock_offset_s!r}")
        return oxts_t0_ns + int(round(float(clock_offset_s) * 1e9)), f"offset {float(clock_offset_s):+.6f} s (given)"
    if not p.is_file():
        raise DataFormatError(
            f"no camera clock for the odometry frames: {p} is missing (download the raw drive {stem}_sync, whose "
            "image_02/timestamps.txt ties times.txt to the OXTS clock), or give the offset explicitly "
            "(training config data.kitti_clock_offset_s, or KittiSequence(clock_offset_s=...): raw time of the "
            "first odometry frame minus the first OXTS stamp, s); it is never guessed", p)
    for kind in ("sync",):
        ts, lines = read_kitti_timestamps(p)
        if ts.size <= start:
            raise DataFormatError(f"raw frame {start} (first frame of the odometry sequence) is not in the "
                                  f"{ts.size} image timestamps", p)
        last = start + n - 1
        if last < ts.size:
            span_raw = (ts[last] - ts[start]) * 1e-9
            if abs(span_raw - (times[-1] - times[0])) > CLOCK_MISMATCH_WARN_S:
                warnings.warn(f"{p}: raw frames {start}-{last} span {span_raw:.3f} s but times.txt spans "
                              f"{times[-1] - times[0]:.3f} s", stacklevel=4)
        return int(ts[start]), f"image_02 ({kind})"
    raise AssertionError("unreachable")


def _resample(t_s: NDArray, vals: NDArray, t_lo: float, t_hi: float, rate_hz: float) -> NDArray[np.float64]:
    """Uniform ``rate_hz`` grid over ``[t_lo, t_hi]`` (t_hi appended if missed) -> (n, 7)."""
    n = int(np.floor((t_hi - t_lo) * rate_hz + 1e-9)) + 1
    grid = t_lo + np.arange(n) / rate_hz
    if grid[-1] < t_hi - 1e-9:
        grid = np.r_[grid, t_hi]
    out = np.empty((grid.size, 7))
    out[:, 0] = grid
    for c in range(6):
        out[:, c + 1] = np.interp(grid, t_s, vals[:, c])
    return out


def _depth_files(seq_dir: Path, frame_files: list[Path]) -> list[Path] | None:
    """Optional precomputed monocular depth (the paper's Metric3D maps): ``sequences/XX/depth_2/<stem>``
    ``.npy`` (float32 m) or ``.png`` (16-bit mm), one per image; ``None`` when the folder is absent."""
    d = seq_dir / "depth_2"
    if not d.is_dir():
        return None
    out = []
    for f in frame_files:
        cands = [d / (f.stem + ext) for ext in (".npy", ".png") if (d / (f.stem + ext)).is_file()]
        if not cands:
            raise DataFormatError(f"no depth map for image {f.name} (expected {f.stem}.npy or .png; "
                                  "dbvio-depth kitti ROOT --source ... writes them, resumably)", d)
        out.append(cands[0])
    return out


@dataclass
class KittiOdometry:
    """What :func:`read_kitti_odometry` read: frames, clock, IMU, calibration (no training targets)."""

    sid: str
    seq_dir: Path
    frame_files: list[Path]
    times_s: NDArray[np.float64]
    T_world_cam: NDArray[np.float64] | None  #: poses/XX.txt (None when not asked for)
    imu: NDArray[np.float64]  #: (M, 7) resampled, times.txt clock
    T_bc: NDArray[np.float64]  #: IMU <- rectified cam0
    K: NDArray[np.float64]  #: P2[:, :3]
    image_size: tuple[int, int]
    depth_files: list[Path] | None
    imu_report: KittiImuReport
    time_origin_ns: int
    start: int
    #: ``[(a, b), ...]``: frame ranges ``a <= i < b`` whose pairs the IMU covers without an unbridged gap
    segments: list[tuple[int, int]] = field(default_factory=list)


def read_kitti_odometry(odometry_root: str | Path, seq_id: str | int, raw_root: str | Path | None = None,
                        imu_rate_hz: float = 100.0, poses: bool = True,
                        clock_offset_s: float | None = None) -> KittiOdometry:
    """Read KITTI odometry sequence ``seq_id`` with its raw-drive IMU (see the module docstring).

    One reader for training (``dbvio_train.data.kitti.load_kitti`` wraps it into a ``Sequence``)
    and ``dbvio-run`` (``poses=False``: ground truth is not needed to run).  ``clock_offset_s``:
    the camera-IMU tie when the ``_sync`` drive's ``image_02/timestamps.txt`` is not there.
    """
    root = Path(odometry_root)
    sid = f"{int(seq_id):02d}" if str(seq_id).strip().isdigit() else str(seq_id).strip()
    seq_dir = root / "sequences" / sid
    if sid in SEQUENCES_WITHOUT_IMU:
        date, drive, _, _ = ODOMETRY_TO_RAW[sid]
        raise DataFormatError(f"KITTI odometry sequence {sid} has no IMU data: its raw drive {date}_drive_{drive} "
                              "is not in the KITTI raw release (no OXTS); use another sequence", seq_dir)
    if sid not in ODOMETRY_TO_RAW:
        raise DataFormatError(f"KITTI odometry sequence {sid!r} has no raw drive (ground truth and IMU exist for "
                              f"{', '.join(sorted(set(ODOMETRY_TO_RAW) - SEQUENCES_WITHOUT_IMU))})", seq_dir)
    if imu_rate_hz <= 0:
        raise InputError(f"imu_rate_hz must be > 0, got {imu_rate_hz}")
    date, drive, start, end = ODOMETRY_TO_RAW[sid]
    require_dir(seq_dir, f"sequence folder for {sid}")
    img_dir = require_dir(seq_dir / "image_2", "image_2 folder (left colour camera)")
    frame_files = sorted(img_dir.glob("*.png"))
    if not frame_files:
        raise DataFormatError("no .png images", img_dir)
    times_path = require_file(seq_dir / "times.txt", "times.txt")
    rows, t_lines = read_rows(times_path, 1)
    times = parse_floats(times_path, rows, t_lines)[:, 0]
    check_increasing(times_path, times, t_lines)
    poses_path = root / "poses" / f"{sid}.txt"
    T_wc = _read_poses(poses_path) if poses else None
    n = len(frame_files)
    if times.size != n or (T_wc is not None and T_wc.shape[0] != n):
        raise DataFormatError(f"unequal lengths: {n} images in {img_dir}, {times.size} times in {times_path}"
                              + (f", {T_wc.shape[0]} poses" if T_wc is not None else ""),
                              poses_path if T_wc is not None else times_path)
    if n > end - start + 1:
        raise DataFormatError(f"{n} frames but the raw drive {date}_drive_{drive} holds odometry frames "
                              f"{start}-{end} ({end - start + 1})", times_path)
    if n < end - start + 1:
        warnings.warn(f"{seq_dir}: {n} frames, fewer than the {end - start + 1} of the full sequence "
                      "(a prefix is loaded)", stacklevel=2)
    calib_path = seq_dir / "calib.txt"
    P2 = _calib_value(read_calib_keys(calib_path), "P2", 12, calib_path).reshape(3, 4)
    K = P2[:, :3].copy()
    first = imread_rgb(frame_files[0])

    raw = root / "raw" if raw_root is None else Path(raw_root)
    drive_dir, source = _find_drive(raw, date, drive)
    T_bc = kitti_T_body_cam(drive_dir.parent)
    report = KittiImuReport(drive_dir=drive_dir, source=source, clock="")
    oxts_ns, oxts_vals = read_oxts(drive_dir, report)
    t0_ns, report.clock = _raw_time_of_frame(drive_dir, start, times, int(oxts_ns[0]), n, clock_offset_s)
    origin_ns = t0_ns - int(round(times[0] * 1e9))  # raw clock of times.txt's zero
    t_imu = (oxts_ns - origin_ns) * 1e-9
    ts_path = drive_dir / "oxts" / "timestamps.txt"
    tol = SYNC_JITTER_S if source == "sync" else 1e-3  # the synced stream's stamps jitter around the frames'
    if t_imu[0] > times[0] + tol or t_imu[-1] < times[-1] - tol:
        raise DataFormatError(f"the IMU does not cover the frames: OXTS spans [{t_imu[0]:.3f}, {t_imu[-1]:.3f}] s, "
                              f"frames [{times[0]:.3f}, {times[-1]:.3f}] s (times.txt clock)", ts_path)
    dt = np.diff(t_imu)
    # the 10 Hz synced stream's ~0.104 s record spacing is its rate, not a gap
    report_gap_s = max(REPORT_GAP_S, 1.5 * float(np.median(dt)))
    pair_ok = np.ones(max(n - 1, 0), dtype=bool)
    for j in np.flatnonzero(dt > report_gap_s):
        report.gaps.append((float(t_imu[j]), float(dt[j])))
        if dt[j] > MAX_BRIDGE_GAP_S and t_imu[j + 1] > times[0] and t_imu[j] < times[-1]:
            # not interpolated: every frame pair overlapping the hole is cut out (segments either side)
            bad = (times[1:] > t_imu[j]) & (times[:-1] < t_imu[j + 1])
            pair_ok &= ~bad
            idx = np.flatnonzero(bad)
            report.dropped.append(f"IMU gap of {dt[j]:.3f} s at t={t_imu[j]:.3f} s ({ts_path}): frame pairs "
                                  f"{idx[0]}-{idx[-1] + 1} dropped (> {MAX_BRIDGE_GAP_S} s is not interpolated)")
    if report.gaps:
        warnings.warn(f"{ts_path}: {len(report.gaps)} OXTS gaps > {report_gap_s:.3f} s (longest "
                      f"{max(g[1] for g in report.gaps):.3f} s), bridged by linear interpolation where "
                      f"<= {MAX_BRIDGE_GAP_S} s", stacklevel=2)
    segments = valid_segments(pair_ok, n)
    if not pair_ok.all():
        warnings.warn(f"{seq_dir}: split into {len(segments)} valid segment(s) {segments} (frame ranges); "
                      + "; ".join(report.dropped), stacklevel=2)
    t_lo = max(t_imu[0], times[0] - IMU_MARGIN_S)
    t_hi = min(t_imu[-1], times[-1] + IMU_MARGIN_S)
    if source == "sync":  # within the jitter tolerance: the stream held constant to the first / last frame
        t_lo, t_hi = min(t_lo, times[0]), max(t_hi, times[-1])
    imu = _resample(t_imu, oxts_vals, t_lo, t_hi, float(imu_rate_hz))

    depth_files = _depth_files(seq_dir, frame_files)
    return KittiOdometry(sid, seq_dir, frame_files, times, T_wc, imu, T_bc, K, first.shape[:2],
                         depth_files, report, origin_ns, start, segments)


def valid_segments(pair_ok: NDArray[np.bool_], n: int) -> list[tuple[int, int]]:
    """Frame ranges ``[(a, b), ...]`` (``a <= i < b``, at least 2 frames) joined by valid pairs only."""
    out, a = [], 0
    for i, ok in enumerate(np.asarray(pair_ok, dtype=bool)):
        if not ok:
            if i + 1 - a >= 2:
                out.append((a, i + 1))
            a = i + 1
    if n - a >= 2:
        out.append((a, n))
    return out


def is_kitti_sequence(path: str | Path) -> bool:
    """Whether ``path`` looks like a KITTI odometry ``sequences/XX`` folder."""
    p = Path(path)
    return (p / "times.txt").is_file() and (p / "image_2").is_dir() and (p / "calib.txt").is_file()


class KittiSequence(FileSequence):
    """A KITTI odometry ``sequences/XX`` folder as a ``dbvio-run`` source (``EurocSequence``'s interface).

    The IMU comes from the raw drive, exactly as training reads it (:func:`read_kitti_odometry`;
    ``raw_root`` defaults to ``<odometry root>/raw``); ground-truth poses are not needed.  ``rig``:
    ``image_2`` (P2) with ``T_body_cam`` = IMU <- rectified cam0 <- camera 2, and ``image_3`` (P3)
    as its stereo partner when the folder has it.  ``clock_offset_s``: the camera-IMU tie when the
    ``_sync`` drive's ``image_02/timestamps.txt`` is absent (see :func:`read_kitti_odometry`).
    ``segments``: the frame ranges no unbridged IMU gap crosses (the IMU over a gap is a straight
    line: a run across one should reset there).  Loaders: :class:`~dbvio_runtime.file_sequence.FileSequence`.
    """

    right_name = "image_3"

    def __init__(self, seq_dir: str | Path, raw_root: str | Path | None = None, imu_rate_hz: float = 100.0,
                 clock_offset_s: float | None = None):
        from .camera import read_kitti_calib
        from .sequence_rig import SequenceRig

        self.root = Path(seq_dir)
        k = read_kitti_odometry(self.root.parent.parent, self.root.name, raw_root, imu_rate_hz, poses=False,
                                clock_offset_s=clock_offset_s)
        self.segments = k.segments
        self.frame_files = k.frame_files
        self.frame_times_ns = np.rint(k.times_s * 1e9).astype(np.int64)
        self.imu = k.imu
        self.depth_files = k.depth_files
        self.image_size = k.image_size
        right = [self.root / "image_3" / f.name for f in k.frame_files]
        self.right_files = right if all(p.is_file() for p in right) else None
        st = read_kitti_calib(self.root / "calib.txt", k.image_size)
        self.rig = SequenceRig(camera=st.left, T_body_cam=k.T_bc @ st.T_cam0_left, time_offset_s=0.0,
                               right=st.right if self.right_files else None,
                               T_right_left=st.T_right_left if self.right_files else None,
                               source=str(self.root / "calib.txt"))

    def depth_hw(self) -> tuple[int, int]:
        return self.image_size
