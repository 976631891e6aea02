"""EuRoC ASL loader: ``<seq>/mav0/{cam0, imu0, state_groundtruth_estimate0[, depth0]}`` -> `Sequence`.

* cam0/data.csv ``timestamp [ns], filename``; images gray or colour (returned as RGB).
* imu0/data.csv ``timestamp, w_xyz (gyro first), a_xyz``; body = IMU frame.
* state_groundtruth_estimate0/data.csv ``timestamp, p_xyz, q_wxyz, ...`` -- the BODY pose in a
  gravity-aligned world; the camera pose is ``T_world_body @ T_BS(cam0)`` (``T_BS`` of imu0,
  when not identity, is taken out: ``T_bc = inv(T_BS_imu) @ T_BS_cam``).
* GT is interpolated to the image times (position linear, rotation slerp) and the frames are
  trimmed to where GT and IMU both cover them (EuRoC's GT starts after the images).
* Gaps and broken records split, never reject: a frame whose GT samples are more than
  :data:`MAX_GT_GAP_S` apart, a frame pair whose IMU has a hole longer than 5 sample intervals,
  and truncated IMU / GT rows (dropped, so they may make such a hole) cut the sequence into valid
  segments (``seq.segments``; :func:`~dbvio_train.data.sequence.split_segments` makes them
  sequences, so no window spans a gap); what was cut is in ``seq.dropped`` and a warning.
* optional depth0/data.csv + one depth map per frame, read by the runtime's
  :func:`dbvio_runtime.formats.read_depth_file` (``.npy`` float metres, 16-bit PNG millimetres,
  float TIFF metres: what ``dbvio-run`` reads), in the frame's shape (else an error naming the file); ``depth0/dbvio_depth.json``
  (written by ``dbvio-depth``) is ``seq.depth_provenance``.
* Distortion: cam0 is a radtan camera (k1 = -0.28).  With ``undistort`` (default) the training
  frames are remapped into the pinhole ``seq.virtual_camera`` (cam0's K, no distortion) by the
  runtime's :class:`dbvio_runtime.camera.CameraRemap` (``VioWindowDataset``), which is the camera
  the manifest then records -- so ``dbvio-run`` applies the very same map to cam0 and the network
  sees identical pixels in training and deployment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbvio_runtime.camera import read_euroc_camera
from dbvio_runtime.errors import DataFormatError
from dbvio_runtime.formats import imread_rgb as _imread_rgb
from dbvio_runtime.formats import parse_floats, parse_ns, read_depth_file, read_rows, require_dir, require_file
from dbvio_runtime.geometry import quat_wxyz_to_matrix, se3_from_rt, so3_exp, so3_log

from .sequence import Sequence

#: frames between two GT samples further apart than this are not interpolated (s)
MAX_GT_GAP_S = 0.1


def _read_image_list(csv: Path) -> tuple[np.ndarray, list[Path]]:
    rows, lines = read_rows(csv, 2, delimiter=",")
    ts = parse_ns(csv, rows, lines)
    return ts, [csv.parent / "data" / r[1] for r in rows]


def _files_at_frames(csv: Path, t_frames: np.ndarray, what: str) -> list[Path]:
    """The files of an image-list ``data.csv`` at each frame timestamp (DataFormatError naming the first missing)."""
    ts, files = _read_image_list(require_file(csv))
    by_ts = dict(zip(ts.tolist(), files))
    missing = [int(t) for t in t_frames if int(t) not in by_ts]
    if missing:
        raise DataFormatError(f"no {what} for frame timestamp {missing[0]} ns ({len(missing)} frames)", csv)
    return [by_ts[int(t)] for t in t_frames]


def interpolate_poses(t_query_ns: np.ndarray, t_ns: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Poses at ``t_query_ns`` (inside ``t_ns``): position linear, rotation slerp on SO(3)."""
    j = np.clip(np.searchsorted(t_ns, t_query_ns, side="right") - 1, 0, len(t_ns) - 2)
    f = ((t_query_ns - t_ns[j]) / (t_ns[j + 1] - t_ns[j]).astype(np.float64))[:, None]
    p = T[j, :3, 3] * (1 - f) + T[j + 1, :3, 3] * f
    R0 = T[j, :3, :3]
    dR = so3_log(np.swapaxes(R0, -1, -2) @ T[j + 1, :3, :3])
    return se3_from_rt(R0 @ so3_exp(dR * f), p)


def load_euroc(seq_dir: str | Path, name: str | None = None, cache_images: bool = False,
               undistort: bool = True) -> Sequence:
    """Read one EuRoC ASL sequence folder (the one holding ``mav0``, or ``mav0`` itself)."""
    import warnings

    from dbvio_runtime.camera import CameraModel
    from dbvio_runtime.depth_provenance import read_depth_manifest
    from dbvio_runtime.kitti_reader import valid_segments

    root = Path(seq_dir)
    mav = root if root.name == "mav0" else root / "mav0"
    require_dir(mav, "mav0 folder")
    cam, imu_dir, gt_dir = mav / "cam0", mav / "imu0", mav / "state_groundtruth_estimate0"
    for p in (cam, imu_dir, gt_dir):
        require_dir(p)
    cam_ts, cam_files = _read_image_list(require_file(cam / "data.csv"))
    # the runtime's reader (dbvio-run reads the same files the same way): camera model with its
    # distortion, T_bc = inv(T_BS_imu) @ T_BS_cam; errors name the file and the key
    camera, T_bc = read_euroc_camera(require_file(cam / "sensor.yaml", "sensor.yaml"), imu_dir / "sensor.yaml")
    K, (h, w) = camera.K, camera.size_hw

    imu_csv = require_file(imu_dir / "data.csv")
    dropped: list[str] = []
    bad_rows: list[tuple[int, str]] = []
    rows, lines_imu = read_rows(imu_csv, 7, delimiter=",", dropped=bad_rows)
    dropped += [f"{imu_csv}:{ln}: {why}, dropped" for ln, why in bad_rows]
    imu_ns = parse_ns(imu_csv, rows, lines_imu)
    imu_vals = parse_floats(imu_csv, rows, lines_imu, start_col=1)
    gt_csv = require_file(gt_dir / "data.csv")
    bad_rows = []
    rows, lines = read_rows(gt_csv, 8, delimiter=",", min_cols=True, dropped=bad_rows)
    dropped += [f"{gt_csv}:{ln}: {why}, dropped" for ln, why in bad_rows]
    gt_ns = parse_ns(gt_csv, rows, lines)
    gt = parse_floats(gt_csv, rows, lines, start_col=1)
    T_wb = se3_from_rt(quat_wxyz_to_matrix(gt[:, 3:7]), gt[:, 0:3])

    # frames covered by GT and IMU
    keep = (cam_ts >= max(gt_ns[0], imu_ns[0])) & (cam_ts <= min(gt_ns[-1], imu_ns[-1]))
    idx = np.flatnonzero(keep)
    if idx.size < 2:
        raise DataFormatError(
            f"fewer than 2 frames inside the GT [{gt_ns[0]}, {gt_ns[-1]}] and IMU [{imu_ns[0]}, {imu_ns[-1]}] ns ranges",
            cam / "data.csv")
    t_frames = cam_ts[idx]
    j = np.clip(np.searchsorted(gt_ns, t_frames, side="right") - 1, 0, len(gt_ns) - 2)
    gaps = (gt_ns[j + 1] - gt_ns[j]) * 1e-9
    frame_ok = gaps <= MAX_GT_GAP_S  # a frame inside a GT hole has no pose to learn
    for b in np.flatnonzero(~frame_ok):
        dropped.append(f"{gt_csv}:{lines[j[b]]}: ground truth gap of {gaps[b]:.3f} s (> {MAX_GT_GAP_S} s) around "
                       f"frame t={t_frames[b]} ns, frame dropped")
    pair_ok = frame_ok[:-1] & frame_ok[1:]
    inside = np.flatnonzero((imu_ns >= t_frames[0]) & (imu_ns <= t_frames[-1]))
    if inside.size > 2:
        lo, hi = max(inside[0] - 1, 0), min(inside[-1] + 1, len(imu_ns) - 1)
        dt = np.diff(imu_ns[lo : hi + 1])
        limit = max(5 * np.median(dt), 1)
        for b in np.flatnonzero(dt > limit) + lo:
            bad = (t_frames[1:] > imu_ns[b]) & (t_frames[:-1] < imu_ns[b + 1])  # pairs overlapping the hole
            pair_ok &= ~bad
            dropped.append(f"{imu_csv}:{lines_imu[b + 1]}: IMU gap of {(imu_ns[b + 1] - imu_ns[b]) * 1e-9:.4f} s "
                           f"at t={imu_ns[b]} ns, {int(bad.sum())} frame pair(s) dropped")
    segments = valid_segments(pair_ok, len(t_frames))
    if not segments:
        raise DataFormatError(f"no two consecutive frames are free of gaps ({'; '.join(dropped)})", gt_csv)
    if dropped:
        warnings.warn(f"{root}: split into {len(segments)} valid segment(s) {segments}: " + "; ".join(dropped),
                      stacklevel=2)
    T_wc = interpolate_poses(t_frames, gt_ns, T_wb) @ T_bc
    # times relative to the first IMU sample keep float64 seconds at ns precision
    t0_ns = int(imu_ns[0])
    times_s = (t_frames - t0_ns) * 1e-9
    imu = np.c_[(imu_ns - t0_ns) * 1e-9, imu_vals]
    frame_files = [cam_files[i] for i in idx]

    depth_loader = None
    depth_files = None
    dep = mav / "depth0"
    if dep.is_dir():
        depth_files = _files_at_frames(dep / "data.csv", t_frames, "depth")
        depth_loader = lambda i: read_depth_file(depth_files[i], (h, w))  # noqa: E731

    seq = Sequence(
        name=name or root.name,
        times_s=times_s,
        T_world_cam=T_wc,
        imu=imu,
        T_bc=T_bc,
        K=K,
        image_size=(h, w),
        rgb_loader=lambda i: _imread_rgb(frame_files[i]),
        depth_loader=depth_loader,
        cache_images=cache_images,
    )
    seq.time_origin_ns = t0_ns
    seq.frame_files = frame_files
    seq.camera = camera  # the real cam0, with its distortion
    if undistort and camera.distortion != "none":
        # the network's camera: cam0's K without distortion; frames reach it through the runtime's remap
        seq.virtual_camera = CameraModel.pinhole(K, (h, w), source=f"{cam / 'sensor.yaml'} (undistorted)")
    seq.depth_files = depth_files
    seq.segments = segments
    seq.dropped = dropped
    seq.depth_provenance = read_depth_manifest(dep) if depth_loader is not None else None
    _attach_right_camera(seq, mav, t_frames)
    return seq


def _attach_right_camera(seq: Sequence, mav: Path, t_frames: np.ndarray) -> None:
    """A stereo recording's ``cam1`` (when it has one): ``seq.load_right_rgb(i)``, ``seq.right_camera``
    and ``seq.T_right_left`` (right camera <- left camera), read by ``dbvio-run``'s own
    :func:`~dbvio_runtime.sequence_rig.euroc_rig`, so a peer computes the stereo depth the runtime computes."""
    from dbvio_runtime.sequence_rig import euroc_rig

    cam1 = mav / "cam1"
    if not (cam1 / "data.csv").is_file():
        return
    rig = euroc_rig(mav)
    if rig.right is None:
        raise DataFormatError("a right camera's frames without its sensor.yaml", cam1 / "sensor.yaml")
    right_files = _files_at_frames(cam1 / "data.csv", t_frames, "right frame")
    seq.right_camera, seq.T_right_left = rig.right, rig.T_right_left
    seq.load_right_rgb = lambda i: _imread_rgb(right_files[i])
