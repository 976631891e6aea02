"""EuRoC loader on tiny fixtures in the real ASL layout (with a real V1_02 GT excerpt), and its errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dbvio_runtime.errors import DataFormatError
from dbvio_runtime.geometry import se3_from_rt, se3_relative, se3_to_rotvec_trans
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
        (lambda m: (m / "imu0" / "data.csv").write_text((m / "imu0" / "data.csv").read_text().replace(",0.02,", ",nan,", 1)), "NaN"),
        (lambda m: (m / "imu0" / "data.csv").write_text((m / "imu0" / "data.csv").read_text() + "5,0,0,0,9.8,0,0\n"), "increasing"),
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


def test_gaps_and_truncated_records_split_into_valid_segments(tmp_path, v102_lines):
    """An IMU hole, a GT hole and a truncated row cut the sequence where they are; nothing spans them."""
    import warnings

    from dbvio_train.data.sequence import split_segments

    root = tmp_path / "g"
    _write_fixture(root, v102_lines, n_frames=9)
    full = load_euroc(root)
    imu = root / "mav0" / "imu0" / "data.csv"
    lines = imu.read_text().splitlines()
    t_imu = [int(l.split(",")[0]) for l in lines[1:]]
    # IMU hole over frame pair (1, 2) of the loaded frames; one truncated IMU row elsewhere
    t1, t2 = full.frame_files[1].stem, full.frame_files[2].stem
    keep = [lines[0]] + [l for l, t in zip(lines[1:], t_imu) if not int(t1) < t < int(t2)]
    keep[-3] = ",".join(keep[-3].split(",")[:4])
    imu.write_text("\n".join(keep) + "\n")
    with pytest.warns(UserWarning, match="valid segment") as w:
        seq = load_euroc(root)
    msgs = " ".join(str(x.message) for x in w)
    assert "IMU gap" in msgs and f"{imu}:" in msgs and "truncated" in msgs
    assert seq.segments[0] == (0, 2) and seq.segments[1][0] == 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parts = split_segments(seq, min_frames=2)
    assert [len(p) for p in parts] == [b - a for a, b in seq.segments]
    np.testing.assert_allclose(parts[1].relative_pose_labels(), seq.relative_pose_labels()[2:seq.segments[1][1] - 1],
                               atol=1e-12)
    # a GT hole longer than MAX_GT_GAP_S drops the frames inside it
    root2 = tmp_path / "h"
    gt = [l for l in v102_lines]
    gt_ns = [int(l.split(",")[0]) for l in gt]
    hole = [l for l, t in zip(gt, gt_ns) if not gt_ns[30] < t < gt_ns[30] + 150_000_000]
    _write_fixture(root2, hole, n_frames=9)
    with pytest.warns(UserWarning, match="ground truth gap"):
        seq2 = load_euroc(root2)
    assert len(seq2.segments) == 2 and sum(b - a for a, b in seq2.segments) < len(seq2)


def test_distorted_cam0_is_remapped_by_the_runtime_camera_model(tmp_path, v102_lines):
    """EuRoC cam0 (radtan, k1 = -0.28): training frames are CameraRemap(cam0, pinhole virtual camera) output,
    the map dbvio-run applies with the manifest camera rig_meta records."""
    pytest.importorskip("torch")
    from dbvio_runtime.camera import CameraRemap
    from dbvio_runtime.preprocess import preprocess_rgb
    from dbvio_train.data.rig import rig_meta
    from dbvio_train.data.windows import VioWindowDataset
    from dbvio_runtime.preprocess import DepthNormalisation

    root = tmp_path / "d"
    _write_fixture(root, v102_lines)
    y = root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(y.read_text() + "distortion_model: radial-tangential\n"
                 "distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n")
    rng = np.random.default_rng(0)
    for f in sorted((root / "mav0" / "cam0" / "data").glob("*.png")):
        cv2.imwrite(str(f), rng.integers(0, 255, (12, 16), np.uint8))
    seq = load_euroc(root)
    assert seq.camera.distortion == "radtan" and seq.virtual_camera.distortion == "none"
    meta = rig_meta([seq], 8, 8, DepthNormalisation())
    assert meta["camera"]["distortion"] == "none"  # the manifest's camera: pinhole
    from dbvio_runtime.camera import CameraModel

    virt = CameraModel(8, 8, *np.array(meta["camera"]["K"])[[0, 1, 0, 1], [0, 1, 2, 2]])
    runtime = CameraRemap(seq.camera, virt)  # what the Odometer builds from the manifest
    ds = VioWindowDataset([seq], seq_len=2, k=4, height=8, width=8, use_depth=False)
    want = preprocess_rgb(runtime.frame(seq.load_rgb(1)), 8, 8)
    np.testing.assert_array_equal(ds[0]["rgb"][1].numpy(), want)
    assert not np.array_equal(want, preprocess_rgb(seq.load_rgb(1), 8, 8))  # the remap did something
    plain = load_euroc(root, undistort=False)
    assert not hasattr(plain, "virtual_camera")
