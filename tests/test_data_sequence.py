"""Sequence targets (windows, AGE, labels) and VioWindowDataset items."""

from __future__ import annotations

import numpy as np
import pytest

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import euler_zyx_to_matrix, se3_from_rt
from dbvio_runtime.imu import AttitudeIntegrator
from dbvio_runtime.preprocess import preprocess_depth, preprocess_rgb
from dbvio_train.data.sequence import Sequence
from dbvio_train.data.synthetic import make_sequence


def _toy(n=4, rate=10.0, k=10):
    times = np.arange(n) / rate
    T = se3_from_rt(euler_zyx_to_matrix(np.c_[np.zeros(n), np.zeros(n), 0.1 * np.arange(n)]), np.c_[np.arange(n), np.zeros((n, 2))])
    t_imu = np.arange((n - 1) * k + 1) / (rate * k)
    imu = np.c_[t_imu, np.zeros((len(t_imu), 2)), np.full(len(t_imu), 1.0), np.zeros((len(t_imu), 2)), np.full(len(t_imu), 9.81)]
    img = np.zeros((16, 16, 3), np.uint8)
    return Sequence("toy", times, T, imu, np.eye(4), np.eye(3), (16, 16), lambda i: img)


def test_labels_are_hand_computed_relative_poses():
    s = _toy()
    lab = s.relative_pose_labels()
    # hand: yaw steps of 0.1 rad about z; translation of 1 m along world x seen from the previous frame
    for i in range(3):
        yaw = 0.1 * i
        np.testing.assert_allclose(lab[i, :3], [0, 0, 0.1], atol=1e-12)
        np.testing.assert_allclose(lab[i, 3:], [np.cos(yaw), -np.sin(yaw), 0], atol=1e-12)


def test_imu_window_rule_shares_end_samples():
    s = _toy()
    w = s.imu_windows(10)
    assert w.shape == (3, 11, 7)
    np.testing.assert_allclose(w[0, :, 0], s.imu[0:11, 0])
    np.testing.assert_array_equal(w[0, -1], w[1, 0])
    np.testing.assert_allclose(w[1, :, 0], s.imu[10:21, 0], atol=1e-12)


def test_age_is_integrated_once_like_the_runtime():
    seq = make_sequence("mav", seconds=3.0, seed=0, height=16, width=32)
    phi = seq.age_phi(10)
    integ = AttitudeIntegrator(seq.R_bc, seq.initial_attitude)
    ref = np.stack([integ.step(w) for w in seq.imu_windows(10)])
    np.testing.assert_array_equal(phi, ref)
    # the attitude change integrated by AGE matches GT's over 3 s with the noisy (ADIS16448) gyro
    # (the start itself is gravity-aligned with yaw 0, as in the runtime, so compare changes)
    from dbvio_runtime.geometry import rotation_angle, so3_exp

    change_age = so3_exp(phi[0, 0]).T @ so3_exp(phi[-1, -1])
    change_gt = seq.T_world_cam[0, :3, :3].T @ seq.T_world_cam[-1, :3, :3]
    assert np.degrees(rotation_angle(change_age.T @ change_gt)) < 1.0


def test_initial_attitude_is_gravity_alignment_like_the_runtime():
    s = _toy()
    np.testing.assert_allclose(s.initial_attitude, np.eye(3), atol=1e-12)  # acc along body z, R_bc = I


def test_sequence_rejects_bad_inputs():
    s = _toy()
    with pytest.raises(InputError):
        Sequence("x", s.times_s[::-1], s.T_world_cam, s.imu, np.eye(4), np.eye(3), (16, 16), s.load_rgb)
    with pytest.raises(InputError, match="IMU covers"):
        Sequence("x", s.times_s + 5.0, s.T_world_cam, s.imu, np.eye(4), np.eye(3), (16, 16), s.load_rgb)
    with pytest.raises(InputError):
        s.load_rgb(99)


def test_window_dataset_items():
    import torch

    from dbvio_train.data.windows import VioWindowDataset

    seq = make_sequence("car", seconds=3.0, seed=0, height=32, width=64)
    from dbvio_runtime.errors import InputError
    from dbvio_runtime.preprocess import DepthNormalisation

    with pytest.raises(InputError, match="depth_norm"):  # no silent default normalisation
        VioWindowDataset([seq], seq_len=11, k=10, height=32, width=64, use_depth=True)
    norm = DepthNormalisation(0.7, 60.0)
    ds = VioWindowDataset([seq], seq_len=11, k=10, height=32, width=64, use_depth=True, depth_norm=norm)
    assert len(ds) == 3  # 31 frames, stride 10
    item = ds[1]
    shapes = {k: tuple(v.shape) for k, v in item.items()}
    assert shapes["rgb"] == (11, 3, 32, 64) and shapes["depth"] == (11, 1, 32, 64)
    assert shapes["imu"] == (10, 11, 6) and shapes["phi"] == (10, 11, 3) and shapes["rel_pose"] == (10, 6)
    assert all(v.dtype == torch.float32 for v in item.values())
    np.testing.assert_array_equal(item["rgb"][0].numpy(), preprocess_rgb(seq.load_rgb(10), 32, 64))
    np.testing.assert_array_equal(item["depth"][3].numpy(), preprocess_depth(seq.load_depth(13), 32, 64, norm))
    np.testing.assert_allclose(item["imu"].numpy(), seq.imu_windows(10)[10:20, :, 1:], rtol=1e-6)
    np.testing.assert_allclose(item["phi"].numpy(), seq.age_phi(10)[10:20], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(item["rel_pose"].numpy(), seq.relative_pose_labels()[10:20], rtol=1e-5, atol=1e-6)
    no_depth = VioWindowDataset([seq], seq_len=5, height=16, width=32, use_depth=False, augment=True)
    it = no_depth[0]
    assert float(it["depth"].abs().max()) == 0.0
    assert float(it["rgb"].min()) >= -0.5 and float(it["rgb"].max()) <= 0.5
