"""EuRoC loader on tiny fixtures in the real ASL layout (with a real V1_02 GT excerpt), and its errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dbvio_runtime.errors import DataFormatError
from dbvio_runtime.geometry import quat_wxyz_to_matrix, se3_from_rt, se3_inverse, se3_relative, se3_to_rotvec_trans
from dbvio_train.data.euroc import load_euroc

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
T_BS_CAM = np.array([[0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
                     [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
                     [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
                     [0.0, 0.0, 0.0, 1.0]])


def _write_fixture(root: Path, gt_lines: list[str], n_frames=6, frame_dt_ns=50_000_000):
    mav = root / "mav0"
    gt_ns = [int(l.split(",")[0]) for l in gt_lines]
    t0 = gt_ns[0] - 20_000_000  # images start before GT, as in EuRoC
    (mav / "cam0" / "data").mkdir(parents=True)
    cam_ts = [t0 + i * frame_dt_ns for i in range(n_frames)]
    for i, t in enumerate(cam_ts):
        cv2.imwrite(str(mav / "cam0" / "data" / f"{t}.png"), np.full((12, 16), 10 * i, np.uint8))
    (mav / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{t},{t}.png\n" for t in cam_ts))
    data = ", ".join(f"{v:.12g}" for v in T_BS_CAM.ravel())
    (mav / "cam0" / "sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [" + data + "]\n"
        "rate_hz: 20\nresolution: [16, 12]\nintrinsics: [458.654, 457.296, 367.215, 248.375]\n")
    (mav / "imu0").mkdir()
    imu_ts = range(t0 - 10_000_000, cam_ts[-1] + 10_000_000, 5_000_000)
    (mav / "imu0" / "data.csv").write_text("#timestamp [ns],w x,w y,w z,a x,a y,a z\n" + "".join(
        f"{t},0.01,0.02,0.03,9.8,0.1,-0.2\n" for t in imu_ts))
    (mav / "state_groundtruth_estimate0").mkdir()
    (mav / "state_groundtruth_estimate0" / "data.csv").write_text("#timestamp, p, q, v, bw, ba\n" + "".join(gt_lines))
    return cam_ts


@pytest.fixture
def v102_lines():
    path = DATA / "V102_groundtruth.csv"
    if not path.is_file():
        pytest.skip("../shared/data/V102_groundtruth.csv absent")
    with open(path) as f:
        return [l for l in f.readlines()[1:80]]  # 0.4 s of the real 200 Hz ground truth


def test_load_euroc_fixture_with_real_ground_truth(tmp_path, v102_lines):
    cam_ts = _write_fixture(tmp_path / "V1", v102_lines)
    seq = load_euroc(tmp_path / "V1")
    gt = np.array([[float(x) for x in l.split(",")] for l in v102_lines])
    gt_ns = np.array([int(l.split(",")[0]) for l in v102_lines])
    inside = [t for t in cam_ts if gt_ns[0] <= t <= gt_ns[-1]]
    assert len(seq) == len(inside) and len(seq) >= 4  # trimmed to the GT overlap
    assert seq.load_rgb(0).shape == (12, 16, 3) and seq.load_rgb(0).dtype == np.uint8
    np.testing.assert_allclose(seq.T_bc, T_BS_CAM)
    # hand computation: the frames on GT samples (every 50 ms = 10 GT rows) are exact GT poses
    T_cam = []
    for t in inside:
        # linear/slerp interpolation between bracketing rows, done by hand with scipy
        from scipy.spatial.transform import Rotation, Slerp

        a = np.searchsorted(gt_ns, t, side="right") - 1
        f = (t - gt_ns[a]) / (gt_ns[a + 1] - gt_ns[a])
        q = gt[[a, a + 1], 4:8][:, [1, 2, 3, 0]]
        R = Slerp([0, 1], Rotation.from_quat(q))([f]).as_matrix()[0]
        p = (1 - f) * gt[a, 1:4] + f * gt[a + 1, 1:4]
        T_cam.append(se3_from_rt(R, p) @ T_BS_CAM)
    T_cam = np.array(T_cam)
    np.testing.assert_allclose(seq.T_world_cam, T_cam, atol=1e-9)
    np.testing.assert_allclose(seq.relative_pose_labels(), se3_to_rotvec_trans(se3_relative(T_cam[:-1], T_cam[1:])), atol=1e-9)
    assert seq.age_phi(10).shape == (len(seq) - 1, 11, 3)


def _fixture_with(tmp_path, v102_lines, edit):
    root = tmp_path / "bad"
    _write_fixture(root, v102_lines)
    edit(root / "mav0")
    return root


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: (m / "imu0" / "data.csv").unlink(), "missing"),
        (lambda m: __import__("shutil").rmtree(m / "cam0"), "missing"),
        (lambda m: (m / "imu0" / "data.csv").write_text((m / "imu0" / "data.csv").read_text() + "123,1,2\n"), "truncated"),
        (lambda m: (m / "imu0" / "data.csv").write_text((m / "imu0" / "data.csv").read_text().replace(",0.02,", ",nan,", 1)), "NaN"),
        (lambda m: (m / "imu0" / "data.csv").write_text((m / "imu0" / "data.csv").read_text() + "5,0,0,0,9.8,0,0\n"), "increasing"),
        (lambda m: (m / "imu0" / "data.csv").write_text("\n".join(
            l for i, l in enumerate((m / "imu0" / "data.csv").read_text().splitlines()) if not 8 < i < 30) + "\n"), "IMU gap"),
    ],
)
def test_load_euroc_errors_name_file_and_line(tmp_path, v102_lines, edit, match):
    root = _fixture_with(tmp_path, v102_lines, edit)
    with pytest.raises(DataFormatError, match=match) as e:
        load_euroc(root)
    assert e.value.path is not None


def test_corrupt_image_is_reported(tmp_path, v102_lines):
    root = tmp_path / "c"
    _write_fixture(root, v102_lines)
    seq = load_euroc(root)
    seq.frame_files[1].write_bytes(b"not a png")
    with pytest.raises(DataFormatError, match="decode"):
        seq.load_rgb(1)
