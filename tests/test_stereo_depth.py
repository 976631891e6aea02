"""StereoDepthSource on the synthetic world: accuracy against rendered depth (the issue's target),
an unrectified rig, stereo sequences written in EuRoC layout, and the rig errors."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")  # the synthetic renderer lives in the training package

from dbvio_runtime.camera import CameraModel, read_euroc_camera  # noqa: E402
from dbvio_runtime.errors import CameraMismatchError, InputError  # noqa: E402
from dbvio_runtime.geometry import se3_from_rt, se3_inverse, so3_exp  # noqa: E402
from dbvio_runtime.stereo import SgbmParams, StereoDepthSource  # noqa: E402
from dbvio_train.data.synthetic import make_sequence, write_euroc  # noqa: E402
from dbvio_train.data.synthetic.render import render_frame  # noqa: E402

#: the issue's target: median |d_stereo - d| / d over rendered depths in [1, 20] m
TARGET_MEDIAN_REL = 0.05


def stereo_accuracy(src: StereoDepthSource, pairs) -> tuple[float, float]:
    """``(median |dd|/d over valid pixels, valid fraction)`` over rendered depth in [1, 20] m (the benchmark's definition)."""
    from benchmarks.stereo_depth import stereo_errors

    errs, valid = stereo_errors(src, pairs)
    return float(np.median(errs)), valid


@pytest.fixture(scope="module")
def stereo_seqs():
    """A street drive and a KITTI-00 replay at 128x256 with KITTI's 0.54 m baseline."""
    return [make_sequence(p, seconds=2.0, height=128, width=256, seed=s, stereo_baseline_m=0.54)
            for p, s in (("car", 3), ("kitti_replay", 5))]


def test_stereo_depth_meets_the_accuracy_target(stereo_seqs):
    cam = stereo_seqs[0].camera
    src = StereoDepthSource(cam, cam, stereo_seqs[0].T_right_left, min_depth_m=1.0)
    assert src.baseline_m == pytest.approx(0.54) and src.focal_px == pytest.approx(cam.fx)
    pairs = [(s.load_rgb(i), s.load_right_rgb(i), s.load_depth(i)) for s in stereo_seqs for i in range(0, len(s), 5)]
    med, valid = stereo_accuracy(src, pairs)
    assert med <= TARGET_MEDIAN_REL, f"median |dd|/d {med:.4f}"
    assert valid >= 0.7, f"valid fraction {valid:.3f}"
    # the left-padding option is what makes the left band valid
    med0, valid0 = stereo_accuracy(StereoDepthSource(cam, cam, stereo_seqs[0].T_right_left, min_depth_m=1.0,
                                                     params=SgbmParams(pad_left=False)), pairs)
    assert valid0 < valid - 0.15 and med0 <= TARGET_MEDIAN_REL
    # depth is in metres in the left camera's pixels: a wrong baseline scales it
    wrong = StereoDepthSource(cam, cam, se3_from_rt(np.eye(3), [-0.27, 0.0, 0.0]), min_depth_m=0.5)
    d, gt = wrong(*pairs[0][:2]), pairs[0][2]
    ok = (d > 0) & (gt > 1) & (gt < 20)
    assert np.median(d[ok] / gt[ok]) == pytest.approx(0.5, abs=0.03)


def test_unrectified_rig_is_rectified_and_depth_comes_back_in_left_pixels():
    """The right camera is toed in by 3 deg and offset vertically: without rectification SGBM
    would match along the wrong lines; the depth must still be the left camera's z-depth."""
    seq = make_sequence("car", seconds=1.0, height=128, width=256, seed=11)
    K = seq.K
    T_lr = se3_from_rt(so3_exp([0.004, -0.05, 0.01]), [0.5, 0.02, 0.01])  # left <- right
    cam = seq.camera
    src = StereoDepthSource(cam, cam, se3_inverse(T_lr), min_depth_m=1.0)
    assert np.abs(src.R1 - np.eye(3)).max() > 0.01  # the left camera is really rotated by rectification
    pairs = []
    for i in (0, 5, 10):
        right = render_frame(seq.scene, seq.T_world_cam[i] @ T_lr, K, 128, 256)[0]
        pairs.append((seq.load_rgb(i), right, seq.load_depth(i)))
    med, valid = stereo_accuracy(src, pairs)
    assert med <= TARGET_MEDIAN_REL and valid >= 0.6, (med, valid)


def test_stereo_euroc_layout_round_trip(tmp_path, stereo_seqs):
    seq = make_sequence("car", seconds=0.5, height=64, width=128, seed=2, stereo_baseline_m=0.3)
    write_euroc(seq, tmp_path / "s")
    mav = tmp_path / "s" / "mav0"
    c0, T_b0 = read_euroc_camera(mav / "cam0" / "sensor.yaml", mav / "imu0" / "sensor.yaml")
    c1, T_b1 = read_euroc_camera(mav / "cam1" / "sensor.yaml", mav / "imu0" / "sensor.yaml")
    assert c0 == seq.camera and c1 == seq.camera
    np.testing.assert_allclose(se3_inverse(T_b1) @ T_b0, seq.T_right_left, atol=1e-9)
    assert (mav / "cam1" / "data.csv").read_text() == (mav / "cam0" / "data.csv").read_text()
    # the training loader reads cam1 back: the right frames, camera and extrinsics dbvio-run uses
    from dbvio_train.data.euroc import load_euroc

    back = load_euroc(tmp_path / "s")
    np.testing.assert_array_equal(back.load_right_rgb(2), seq.load_right_rgb(2))
    assert back.right_camera == seq.camera
    np.testing.assert_allclose(back.T_right_left, seq.T_right_left, atol=1e-9)


def test_a_peer_gets_stereo_depth_from_a_folder_without_depth0(tmp_path):
    """The stereo demo's held-out folders have cam0/cam1 and no depth0 (dbvio-run computes the depth):
    a classical peer reading them gets the same SGBM depth, not a 'no depth' error."""
    from dbvio_train.data.synthetic import write_euroc
    from dbvio_train.peers.inputs import load_peer_inputs, peer_inputs_from_sequence

    seq = make_sequence("car", seconds=0.5, height=64, width=128, seed=2, stereo_baseline_m=0.54,
                        stereo_depth=True)
    write_euroc(seq, tmp_path / "s", depth=False)
    assert not (tmp_path / "s" / "mav0" / "depth0").exists()
    inputs = load_peer_inputs(tmp_path / "s")
    assert inputs.depth_source == "stereo"
    np.testing.assert_array_equal(inputs.depth(3), seq.load_depth(3))  # the runtime's SGBM, same pixels
    with pytest.raises(Exception, match="no sequence depth"):
        load_peer_inputs(tmp_path / "s", depth="sequence")
    assert peer_inputs_from_sequence(seq, depth="none").depth is None


def test_rig_errors():
    cam = CameraModel(128, 64, 74.0, 74.0, 63.5, 31.5)
    with pytest.raises(CameraMismatchError, match="vertical"):
        StereoDepthSource(cam, cam, se3_from_rt(np.eye(3), [0.0, -0.5, 0.0]))
    with pytest.raises(CameraMismatchError, match="swap"):
        StereoDepthSource(cam, cam, se3_from_rt(np.eye(3), [0.5, 0.0, 0.0]))
    with pytest.raises(CameraMismatchError, match="baseline 0"):
        StereoDepthSource(cam, cam, np.eye(4))
    src = StereoDepthSource(cam, cam, se3_from_rt(np.eye(3), [-0.5, 0.0, 0.0]))
    with pytest.raises(CameraMismatchError, match="128x64"):
        src(np.zeros((64, 130, 3), np.uint8), np.zeros((64, 128, 3), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        src(np.zeros((64, 128), np.float32), np.zeros((64, 128), np.uint8))
    # grey images work as RGB ones do
    gray = np.random.default_rng(0).integers(0, 255, (64, 128), dtype=np.uint8)
    np.testing.assert_array_equal(src(gray, gray), src(np.repeat(gray[..., None], 3, 2), np.repeat(gray[..., None], 3, 2)))


def test_synthetic_stereo_depth_sequences_and_the_demo_plan(tmp_path):
    """make_sequence(stereo_depth=True): load_depth is the runtime's stereo depth (what a model trained
    for a stereo rig sees), rendered depth stays available; the demo's stereo plan uses it and writes
    held-out sequences without depth0 so dbvio-run picks stereo."""
    from dataclasses import replace

    from dbvio_runtime.euroc_reader import EurocSequence
    from dbvio_train.demo import QUICK, make_datasets

    seq = make_sequence("car", seconds=0.5, height=64, width=128, seed=5, stereo_baseline_m=0.54, stereo_depth=True)
    cam = seq.camera
    expect = StereoDepthSource(cam, cam, seq.T_right_left, min_depth_m=1.0)(seq.load_rgb(2), seq.load_right_rgb(2))
    np.testing.assert_array_equal(seq.load_depth(2), expect)
    gt = seq.rendered_depth(2)
    assert not np.array_equal(seq.load_depth(2), gt)
    ok = (expect > 0) & (gt >= 1) & (gt <= 20)
    assert np.median(np.abs(expect[ok] - gt[ok]) / gt[ok]) < 0.15
    with pytest.raises(InputError, match="stereo_baseline_m"):
        make_sequence("car", seconds=0.5, height=64, width=128, stereo_depth=True)
    write_euroc(seq, tmp_path / "s", depth=False)
    reader = EurocSequence.open(tmp_path / "s")
    assert reader.depth_files is None and reader.right_files is not None
    plan = replace(QUICK, train_car=1, train_replay=0, test_car=1, train_seconds=1.0, test_seconds=1.0,
                   stereo_baseline_m=0.54)
    train, test = make_datasets(plan, progress=False)
    assert all(s.T_right_left is not None for s in train + test)
    np.testing.assert_array_equal(train[0].load_depth(1), StereoDepthSource(
        train[0].camera, train[0].camera, train[0].T_right_left, min_depth_m=1.0)(train[0].load_rgb(1),
                                                                                   train[0].load_right_rgb(1)))


def test_rectified_scale_matches_at_a_lower_resolution(stereo_seqs):
    """Matching a 128x256 pair at half resolution: depth still in the left camera's full pixels, within
    the target, with a quarter of SGBM's work."""
    cam = stereo_seqs[0].camera
    src = StereoDepthSource(cam, cam, stereo_seqs[0].T_right_left, min_depth_m=1.0, rectified_scale=0.5)
    assert src.rectified_size == (128, 64) and src.focal_px == pytest.approx(cam.fx / 2)
    pairs = [(s.load_rgb(i), s.load_right_rgb(i), s.load_depth(i)) for s in stereo_seqs for i in range(0, len(s), 5)]
    assert src(*pairs[0][:2]).shape == (128, 256)
    med, valid = stereo_accuracy(src, pairs)
    assert med <= 2 * TARGET_MEDIAN_REL and valid >= 0.7, (med, valid)  # half the resolution: ~1.7x the error
    with pytest.raises(InputError, match="rectified_scale"):
        StereoDepthSource(cam, cam, stereo_seqs[0].T_right_left, rectified_scale=1.5)
