"""Camera models, calibration readers (Kalibr, EuRoC, KITTI), their errors, and the remap into
the model's virtual camera."""

from __future__ import annotations

import numpy as np
import pytest

from dbvio_runtime.calib_yaml import parse_calib_yaml
from dbvio_runtime.camera import (
    CameraModel,
    CameraRemap,
    kalibr_T_cam_cam0,
    read_euroc_camera,
    read_kalibr_camchain,
    read_kitti_calib,
)
from dbvio_runtime.errors import CalibrationError, CameraMismatchError, DbvioRuntimeError, InputError
from dbvio_runtime.geometry import se3_inverse

# EuRoC V1_01 cam0/cam1 as Kalibr writes them (camchain-imucam.yaml), with a time shift
CAMCHAIN = """\
cam0:
  T_cam_imu:
  - [0.0148655429818, 0.999557249008, -0.0257744366974, 0.0652229095355]
  - [-0.999880929698, 0.0149672133247, 0.00375618835797, -0.0207063854198]
  - [0.00414029679422, 0.025715529948, 0.999660727178, -0.00805460246644]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: 0.0024
cam1:
  T_cam_imu:
{T1}  T_cn_cnm1:
  - [0.999997256477881, 0.002312067192424, 0.000376008102415, -0.110073808127187]
  - [-0.002317135723281, 0.999898048506644, 0.014089835846648, 0.000399121547014]
  - [-0.000343393120525, -0.014090668452714, 0.999900662637729, -0.000853702503357]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
  distortion_model: radtan
  intrinsics: [457.587, 456.134, 379.999, 255.238]
  resolution: [752, 480]
  rostopic: /cam1/image_raw
  timeshift_cam_imu: 0.0024
"""
_T0 = np.array([[0.0148655429818, 0.999557249008, -0.0257744366974, 0.0652229095355],
                [-0.999880929698, 0.0149672133247, 0.00375618835797, -0.0207063854198],
                [0.00414029679422, 0.025715529948, 0.999660727178, -0.00805460246644], [0, 0, 0, 1.0]])
_T10 = np.array([[0.999997256477881, 0.002312067192424, 0.000376008102415, -0.110073808127187],
                 [-0.002317135723281, 0.999898048506644, 0.014089835846648, 0.000399121547014],
                 [-0.000343393120525, -0.014090668452714, 0.999900662637729, -0.000853702503357], [0, 0, 0, 1.0]])
# cam1's T_cam_imu as Kalibr would write it: consistent with T_cn_cnm1 to the printed digits
CAMCHAIN = CAMCHAIN.replace("{T1}", "".join("  - [" + ", ".join(f"{v:.12g}" for v in row) + "]\n"
                                            for row in _T10 @ _T0))

EUROC_CAM0 = """\
%YAML:1.0
---
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""

KITTI_CALIB = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


# ---------------------------------------------------------------------- YAML subset
def test_calib_yaml_subset_matches_pyyaml_on_real_files():
    yaml = pytest.importorskip("yaml")
    assert parse_calib_yaml(CAMCHAIN) == yaml.safe_load(CAMCHAIN)
    assert parse_calib_yaml(EUROC_CAM0) == yaml.safe_load(EUROC_CAM0.replace("%YAML:1.0", ""))


@pytest.mark.parametrize("text, what", [
    ("a: {b: 1}\n", "unsupported"), ("a: [1, 2\n", "unterminated"), ("a: 1\na: 2\n", "duplicate"),
    ("a: &x 1\n", "unsupported"), ("just text\n", "key: value"),
])
def test_calib_yaml_refuses_what_it_does_not_parse(tmp_path, text, what):
    p = _write(tmp_path, "c.yaml", text)
    from dbvio_runtime.calib_yaml import read_calib_yaml

    with pytest.raises(CalibrationError, match=what) as e:
        read_calib_yaml(p)
    assert str(p) in str(e.value)


# ---------------------------------------------------------------------- camera model
@pytest.mark.parametrize("model, coeffs", [
    ("radtan", (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)),
    ("radtan", (-0.2, 0.05, 0.001, -0.0005, -0.01)),
    ("equidistant", (-0.013, 0.02, -0.015, 0.004)),
    ("none", ()),
])
def test_project_unproject_round_trip(model, coeffs):
    cam = CameraModel(752, 480, 458.6, 457.3, 367.2, 248.4, model, coeffs)
    xy = np.random.default_rng(0).uniform(-0.6, 0.6, (200, 2))
    uv = cam.project_normalised(xy)
    np.testing.assert_allclose(cam.unproject_normalised(uv), xy, atol=1e-8)
    if model != "none":  # distortion really acts
        assert np.abs(uv - (xy * [cam.fx, cam.fy] + [cam.cx, cam.cy])).max() > 1.0


def test_scaled_keeps_the_field_of_view():
    cam = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
    s = cam.scaled(240, 320)
    # the image corners' rays are unchanged (OpenCV pixel centres: the corner is at -0.5)
    np.testing.assert_allclose(s.unproject_normalised([[-0.5, -0.5], [319.5, 239.5]]),
                               cam.unproject_normalised([[-0.5, -0.5], [639.5, 479.5]]), atol=1e-12)


def test_camera_model_rejects_bad_values():
    with pytest.raises(InputError, match="unknown distortion"):
        CameraModel(64, 48, 50, 50, 32, 24, "mei", (0.1,))
    with pytest.raises(InputError, match="coefficients"):
        CameraModel(64, 48, 50, 50, 32, 24, "equidistant", (0.1, 0.2))
    with pytest.raises(InputError, match="fx, fy > 0"):
        CameraModel(64, 48, -50, 50, 32, 24)


# ---------------------------------------------------------------------- Kalibr
def test_kalibr_camchain_imucam(tmp_path):
    cams = read_kalibr_camchain(_write(tmp_path, "camchain-imucam.yaml", CAMCHAIN))
    assert [c.name for c in cams] == ["cam0", "cam1"]
    c0, c1 = cams
    assert c0.camera.distortion == "radtan" and c0.camera.size_hw == (480, 752)
    assert c0.camera.fx == pytest.approx(458.654) and c1.camera.cx == pytest.approx(379.999)
    assert c0.timeshift_cam_imu == pytest.approx(0.0024)
    assert c0.rostopic == "/cam0/image_raw"
    # T_cam_imu is camera <- IMU: T_body_cam (IMU <- camera) is its inverse
    np.testing.assert_allclose(c0.T_body_cam @ c0.T_cam_imu, np.eye(4), atol=1e-9)
    # EuRoC's T_BS of cam0 (body = IMU) is the same transform as Kalibr's inverse T_cam_imu
    p = _write(tmp_path, "sensor.yaml", EUROC_CAM0)
    _, T_bc = read_euroc_camera(p)
    np.testing.assert_allclose(c0.T_body_cam[:3, :3], T_bc[:3, :3], atol=1e-6)
    # chained T_cn_cnm1 agrees with the two IMU extrinsics
    T10 = kalibr_T_cam_cam0(cams, 1)
    np.testing.assert_allclose(T10, c1.T_cam_imu @ se3_inverse(c0.T_cam_imu), atol=1e-9)
    assert T10[0, 3] == pytest.approx(-0.110, abs=1e-3)  # EuRoC's 11 cm baseline


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace("  intrinsics: [458.654, 457.296, 367.215, 248.375]\n", ""), "cam0.intrinsics"),
    (lambda t: t.replace("distortion_model: radtan", "distortion_model: fov", 1), "cam0.distortion_model"),
    (lambda t: t.replace("camera_model: pinhole", "camera_model: omni", 1), "cam0.camera_model"),
    (lambda t: t.replace("[0.0148655429818, 0.999557249008", "[0.5148655429818, 0.999557249008", 1),
     "cam0.T_cam_imu"),
    (lambda t: t.replace("resolution: [752, 480]", "resolution: [752]", 1), "cam0.resolution"),
    (lambda t: t.replace("  T_cn_cnm1:\n", "  T_cn_cnx:\n").replace("cam1:\n  T_cam_imu:", "cam1:\n  T_xx:"),
     "cam1.T_cn_cnm1"),
])
def test_kalibr_errors_name_file_and_key(tmp_path, edit, key):
    p = _write(tmp_path, "camchain.yaml", edit(CAMCHAIN))
    with pytest.raises(CalibrationError) as e:
        read_kalibr_camchain(p)
    assert isinstance(e.value, DbvioRuntimeError)
    assert str(p) in str(e.value) and key in str(e.value), str(e.value)
    assert e.value.key == key


def test_kalibr_without_imu_says_so(tmp_path):
    text = "\n".join(ln for ln in CAMCHAIN.splitlines() if "T_cam_imu" not in ln)
    # drop the 4 matrix rows that followed each T_cam_imu
    lines, out, skip = text.splitlines(), [], 0
    for ln in CAMCHAIN.splitlines():
        if "T_cam_imu" in ln:
            skip = 4
            continue
        if skip:
            skip -= 1
            continue
        out.append(ln)
    cams = read_kalibr_camchain(_write(tmp_path, "camchain.yaml", "\n".join(out) + "\n"))
    assert cams[0].T_cam_imu is None and lines
    with pytest.raises(CalibrationError, match="camchain-imucam"):
        cams[0].T_body_cam


# ---------------------------------------------------------------------- EuRoC / KITTI
def test_euroc_sensor_yaml(tmp_path):
    cam, T_bc = read_euroc_camera(_write(tmp_path, "sensor.yaml", EUROC_CAM0))
    assert cam.distortion == "radtan" and cam.coeffs[0] == pytest.approx(-0.28340811)
    assert T_bc[1, 3] == pytest.approx(-0.064676986768)
    # an imu0 sensor.yaml with a non-identity T_BS is taken out: T_bc = inv(T_BS_imu) T_BS_cam
    T_imu = np.eye(4)
    T_imu[:3, 3] = [0.1, 0.2, 0.3]
    imu = _write(tmp_path, "imu.yaml", "T_BS:\n  rows: 4\n  cols: 4\n  data: [" +
                 ", ".join(str(v) for v in T_imu.ravel()) + "]\n")
    _, T2 = read_euroc_camera(tmp_path / "sensor.yaml", imu)
    np.testing.assert_allclose(T2, se3_inverse(T_imu) @ T_bc, atol=1e-12)
    bad = _write(tmp_path, "bad.yaml", EUROC_CAM0.replace("distortion_coefficients", "dist_coeffs"))
    with pytest.raises(CalibrationError, match="distortion_coefficients"):
        read_euroc_camera(bad)


def test_kitti_calib(tmp_path):
    st = read_kitti_calib(_write(tmp_path, "calib.txt", KITTI_CALIB), (370, 1226))
    assert st.left.fx == pytest.approx(718.856) and st.left.size_hw == (370, 1226)
    # KITTI's colour cameras are ~0.54 m apart; right <- left is a translation along -x
    # (K^-1 P[:, 3]: t_x = (P03 - cx P23) / fx per camera)
    t3 = (-337.2877 - 607.1928 * 4.915215e-3) / 718.856
    t2 = (45.38225 - 607.1928 * 3.779761e-3) / 718.856
    assert st.T_right_left[0, 3] == pytest.approx(t3 - t2, rel=1e-6)
    assert st.T_right_left[0, 3] == pytest.approx(-0.533, abs=2e-3)
    np.testing.assert_allclose(st.T_right_left[:3, :3], np.eye(3))
    with pytest.raises(CalibrationError, match="P3") as e:
        read_kitti_calib(_write(tmp_path, "c2.txt", KITTI_CALIB.replace("P3:", "PX:")), (370, 1226))
    assert "c2.txt" in str(e.value)


# ---------------------------------------------------------------------- remap into the virtual camera
def _points_in_view(rng, n=400):
    return np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.2, 1.2, n), rng.uniform(3, 10, n)])


@pytest.mark.parametrize("model, coeffs", [("radtan", (-0.28, 0.074, 2e-4, 2e-5)),
                                           ("equidistant", (-0.01, 0.02, -0.01, 0.003))])
def test_remap_puts_scene_points_where_the_virtual_camera_sees_them(model, coeffs):
    """A dot drawn at a 3-D point's distorted pixel in the real image lands, after the remap, at the
    virtual pinhole camera's projection of the same point (within a pixel of the output)."""
    import cv2

    real = CameraModel(640, 400, 330.0, 331.0, 322.0, 197.0, model, coeffs)
    virtual = CameraModel.pinhole([[70.0, 0, 63.5], [0, 70.0, 31.5], [0, 0, 1]], (64, 128))
    remap = CameraRemap(real, virtual)
    assert remap.oversample == 4 and remap.output.size_hw == (256, 512)
    rng = np.random.default_rng(1)
    P = _points_in_view(rng, 60)
    uv_real = real.project_normalised(P[:, :2] / P[:, 2:])
    uv_virt = remap.output.project_normalised(P[:, :2] / P[:, 2:])
    inside = ((uv_real > 8).all(1) & (uv_real[:, 0] < 632) & (uv_real[:, 1] < 392)
              & (uv_virt > 8).all(1) & (uv_virt[:, 0] < 504) & (uv_virt[:, 1] < 248))
    assert inside.sum() > 15
    for (ur, vr), (uvx, uvy) in zip(uv_real[inside], uv_virt[inside]):
        img = np.zeros((400, 640), np.uint8)
        cv2.circle(img, (int(round(ur)), int(round(vr))), 3, 255, -1)
        out = remap.frame(img).astype(np.float64)
        ys, xs = np.nonzero(out > 40)
        w = out[ys, xs]
        centre = np.array([np.sum(xs * w), np.sum(ys * w)]) / w.sum()
        # the dot's own rounding (<= 0.5 px real) shrinks by the scale; 1 output px is generous
        assert np.linalg.norm(centre - [uvx, uvy]) < 1.0


def test_remap_depth_nearest_and_holes():
    real = CameraModel(320, 200, 160.0, 160.0, 159.5, 99.5, "radtan", (-0.25, 0.06, 0.0, 0.0))
    virtual = CameraModel.pinhole([[40.0, 0, 63.5], [0, 40.0, 31.5], [0, 0, 1]], (64, 128))
    remap = CameraRemap(real, virtual, oversample=1)
    depth = np.where(np.arange(320)[None, :] < 160, 2.0, 7.0).astype(np.float32) * np.ones((200, 1), np.float32)
    depth[:50] = 0.0  # a hole
    out = remap.depth(depth)
    assert out.shape == (64, 128) and out.dtype == np.float32
    assert set(np.unique(out).tolist()) <= {0.0, 2.0, 7.0}  # nearest: never a blend of 2 and 7
    assert (out == 0).any() and (out == 2).any() and (out == 7).any()
    # the virtual camera is wider than the real one: its border is outside the real view -> 0
    assert remap.coverage < 1.0 and out[32, 0] == 0.0


def test_remap_refuses_frames_of_another_resolution():
    real = CameraModel(320, 200, 160.0, 160.0, 159.5, 99.5)
    remap = CameraRemap(real, real.scaled(64, 128))
    with pytest.raises(CameraMismatchError, match="320x200"):
        remap.frame(np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(CameraMismatchError):
        remap.depth(np.zeros((200, 300), np.float32))
