"""Write a :class:`Sequence` in the EuRoC ASL layout, so :func:`dbvio_train.data.euroc.load_euroc` reads it.

::

    <out>/mav0/cam0/data.csv            #timestamp [ns],filename
    <out>/mav0/cam0/data/<ns>.png       RGB frames (PNG, written as OpenCV BGR)
    <out>/mav0/cam0/sensor.yaml         intrinsics [fu, fv, cu, cv] (OpenCV pixel centres), resolution [W, H],
                                        T_BS (= T_body_cam)
    <out>/mav0/cam1/...                 stereo sequences (``stereo_baseline_m``): the right camera, same layout,
                                        T_BS = T_body_cam @ inv(T_right_left)
    <out>/mav0/depth0/data.csv          #timestamp [ns],filename
    <out>/mav0/depth0/data/<ns>.npy     float32 (H, W) metric z-depth in METRES, 0 = no depth (sky)
    <out>/mav0/imu0/data.csv            #timestamp [ns], w_RS_S xyz [rad s^-1], a_RS_S xyz [m s^-2]
    <out>/mav0/imu0/sensor.yaml         T_BS = identity (body = IMU)
    <out>/mav0/state_groundtruth_estimate0/data.csv   body pose p, q (wxyz), v, gyro/acc biases

Ground truth is written at the frame times (body pose ``T_world_cam @ inv(T_bc)``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dbvio_runtime.geometry import matrix_to_quat_wxyz, se3_inverse

from ..sequence import Sequence


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(t_s) * 1e9).astype(np.int64)


def _yaml_matrix(T: np.ndarray) -> str:
    vals = ", ".join(f"{v:.12g}" for v in np.asarray(T).ravel())
    return f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{vals}]\n"


def _camera_yaml(seq: Sequence, T_BS: np.ndarray) -> str:
    """A EuRoC camera sensor.yaml; intrinsics in OpenCV's pixel convention (``seq.camera`` when it has one)."""
    cam = getattr(seq, "camera", None)
    K = cam.K if cam is not None else seq.K
    h, w = seq.image_size
    model = {"none": "radial-tangential", "radtan": "radial-tangential", "equidistant": "equidistant"}[
        cam.distortion if cam is not None else "none"]
    coeffs = list(cam.coeffs) if cam is not None and cam.coeffs else [0.0, 0.0, 0.0, 0.0]
    return ("sensor_type: camera\ncomment: dbvio synthetic camera, RGB PNG\n"
            + _yaml_matrix(T_BS)
            + f"rate_hz: {1.0 / np.median(np.diff(seq.times_s)):.6g}\nresolution: [{w}, {h}]\ncamera_model: pinhole\n"
            + f"intrinsics: [{K[0, 0]:.12g}, {K[1, 1]:.12g}, {K[0, 2]:.12g}, {K[1, 2]:.12g}]\n"
            + f"distortion_model: {model}\ndistortion_coefficients: [{', '.join(f'{c:.12g}' for c in coeffs)}]\n")


def write_euroc(seq: Sequence, out_dir: str | Path, time_offset_s: float = 0.0, progress: bool = False,
                depth: bool = True) -> Path:
    """Write ``seq`` under ``out_dir/mav0`` (and ``cam1`` when it is stereo); returns ``out_dir``.

    ``depth=False`` leaves ``depth0`` out (a stereo rig's recording: depth comes from cam0/cam1).
    """
    out = Path(out_dir)
    mav = out / "mav0"
    cam, dep, imu_dir, gt = mav / "cam0", mav / "depth0", mav / "imu0", mav / "state_groundtruth_estimate0"
    for p in (cam / "data", imu_dir, gt):
        p.mkdir(parents=True, exist_ok=True)
    ts = _ns(seq.times_s + time_offset_s)
    rng = range(len(seq))
    if progress:
        from tqdm import tqdm

        rng = tqdm(rng, desc=f"write {seq.name}", unit="frame", leave=False)
    has_depth = seq.has_depth and depth
    if has_depth:
        (dep / "data").mkdir(parents=True, exist_ok=True)
    right = getattr(seq, "load_right_rgb", None)
    cam1 = mav / "cam1"
    if right is not None:
        (cam1 / "data").mkdir(parents=True, exist_ok=True)
    for i in rng:
        cv2.imwrite(str(cam / "data" / f"{ts[i]}.png"), np.ascontiguousarray(seq.load_rgb(i)[:, :, ::-1]))
        if right is not None:
            cv2.imwrite(str(cam1 / "data" / f"{ts[i]}.png"), np.ascontiguousarray(right(i)[:, :, ::-1]))
        if has_depth:
            np.save(dep / "data" / f"{ts[i]}.npy", np.asarray(seq.load_depth(i), dtype=np.float32))
    rows = "".join(f"{t},{t}.png\n" for t in ts)
    (cam / "data.csv").write_text("#timestamp [ns],filename\n" + rows)
    if has_depth:
        (dep / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{t},{t}.npy\n" for t in ts))
        (dep / "sensor.yaml").write_text("sensor_type: depth\ncomment: float32 .npy, metres, z-depth, 0 = no depth\n"
                                         + _yaml_matrix(seq.T_bc))
    (cam / "sensor.yaml").write_text(_camera_yaml(seq, seq.T_bc))
    if right is not None:
        (cam1 / "data.csv").write_text("#timestamp [ns],filename\n" + rows)
        (cam1 / "sensor.yaml").write_text(_camera_yaml(seq, seq.T_bc @ se3_inverse(seq.T_right_left)))
    imu = seq.imu
    lines = [f"{t},{r[1]:.12g},{r[2]:.12g},{r[3]:.12g},{r[4]:.12g},{r[5]:.12g},{r[6]:.12g}\n"
             for t, r in zip(_ns(imu[:, 0] + time_offset_s), imu)]
    (imu_dir / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n" + "".join(lines))
    (imu_dir / "sensor.yaml").write_text("sensor_type: imu\n" + _yaml_matrix(np.eye(4)) + "rate_hz: "
                                         f"{1.0 / np.median(np.diff(imu[:, 0])):.6g}\n")
    T_wb = seq.T_world_cam @ se3_inverse(seq.T_bc)
    q = matrix_to_quat_wxyz(T_wb[:, :3, :3])
    v = np.gradient(T_wb[:, :3, 3], seq.times_s, axis=0)
    gt_lines = []
    for t, T, qq, vv in zip(ts, T_wb, q, v):
        vals = list(T[:3, 3]) + list(qq) + list(vv) + [0.0] * 6
        gt_lines.append(f"{t}," + ",".join(f"{x:.12g}" for x in vals) + "\n")
    (gt / "data.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
        "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n" + "".join(gt_lines))
    return out
