"""Synthetic world consistency, measured on the generated data itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dbvio_runtime.geometry import rotation_angle, so3_exp
from dbvio_train.data.euroc import load_euroc
from dbvio_train.data.synthetic import ImuNoise, make_sequence, write_euroc
from dbvio_train.data.synthetic.imu_synth import synthesize_imu

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
G = np.array([0.0, 0.0, 9.80665])


def strapdown_trapezoid(traj, imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integrate ``imu`` rows ``t, gyro, accel`` from the trajectory's true start (trapezoid);
    returns the final ``R_world_body`` and position: the reference the IMU tests hold the world to."""
    t, w, f = imu[:, 0], imu[:, 1:4], imu[:, 4:7]
    R, p, v = traj.R_world_body(t[:1])[0], traj.position_m(t[:1])[0], traj.velocity_m_s(t[:1])[0]
    for j in range(len(t) - 1):
        dt = t[j + 1] - t[j]
        R_next = R @ so3_exp(0.5 * (w[j] + w[j + 1]) * dt)
        a0, a1 = R @ f[j] - G, R_next @ f[j + 1] - G
        p = p + v * dt + dt * dt * (2 * a0 + a1) / 6.0
        v = v + 0.5 * (a0 + a1) * dt
        R = R_next
    return R, p


@pytest.mark.parametrize("preset", ["car", "mav"])
def test_noise_free_imu_integrates_to_ground_truth(preset):
    """(a) strapdown integration of the noise-free IMU (1 kHz, trapezoid) reproduces GT over 10 s."""
    seq = make_sequence(preset, seconds=10.0, seed=3, noise=ImuNoise.noise_free())
    traj = seq.trajectory
    imu = synthesize_imu(traj, 0.0, 10.0, 1000.0, ImuNoise.noise_free()).imu
    R, p = strapdown_trapezoid(traj, imu)
    T_end = traj.T_world_body(imu[-1:, 0])[0]
    assert np.linalg.norm(p - T_end[:3, 3]) < 0.01
    assert np.degrees(rotation_angle(R.T @ T_end[:3, :3])) < 0.01


def test_gyro_matches_finite_difference_of_rotation():
    seq = make_sequence("mav", seconds=5.0, seed=1, noise=ImuNoise.noise_free())
    t = np.linspace(0.5, 4.5, 9)
    h = 1e-5
    Rm, Rp = seq.trajectory.R_world_body(t - h), seq.trajectory.R_world_body(t + h)
    from dbvio_runtime.geometry import so3_log

    w_fd = so3_log(np.swapaxes(Rm, -1, -2) @ Rp) / (2 * h)
    np.testing.assert_allclose(seq.trajectory.angular_velocity_body_rad_s(t), w_fd, atol=1e-5)


def _reproject(seq, i, T_rel):
    """Warp frame i+1 into frame i with frame i's depth and pose delta T_rel = inv(T_i) T_{i+1}."""
    import cv2

    K = seq.K
    d = seq.load_depth(i)
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1).reshape(-1, 3)
    Q = (P - T_rel[:3, 3]) @ T_rel[:3, :3]  # into frame i+1: inv(T_rel) P
    z = Q[:, 2]
    uq = K[0, 0] * Q[:, 0] / z + K[0, 2] - 0.5
    vq = K[1, 1] * Q[:, 1] / z + K[1, 2] - 0.5
    valid = (d.reshape(-1) > 0) & (z > 0.1) & (uq >= 1) & (uq <= w - 2) & (vq >= 1) & (vq <= h - 2)
    img1 = seq.load_rgb(i + 1).astype(np.float32)
    d1 = seq.load_depth(i + 1)
    warped = cv2.remap(img1, uq.reshape(h, w).astype(np.float32), vq.reshape(h, w).astype(np.float32), cv2.INTER_LINEAR)
    dz = cv2.remap(d1, uq.reshape(h, w).astype(np.float32), vq.reshape(h, w).astype(np.float32), cv2.INTER_NEAREST)
    # visible = the depth that frame i+1 sees there agrees with the transformed point's depth
    visible = valid & (np.abs(dz.reshape(-1) - z) < 0.05 * z)
    err = np.abs(warped.reshape(-1, 3) - seq.load_rgb(i).reshape(-1, 3).astype(np.float32)).mean(1)
    return err[valid], visible.mean() / max(valid.mean(), 1e-9), err[visible]


@pytest.mark.parametrize("preset", ["car", "mav"])
def test_reprojection_with_gt_pose_is_photometrically_consistent(preset):
    """(b) depth + GT relative pose map frame t onto frame t+1; a wrong pose does not."""
    seq = make_sequence(preset, seconds=3.0, seed=5, height=96, width=192)
    rel = seq.relative_poses()
    good, bad = [], []
    for i in (5, 15, 25):
        e_valid, visible_frac, e_vis = _reproject(seq, i, rel[i])
        assert visible_frac > 0.8, "most valid pixels must be geometrically consistent with the next depth"
        good.append(np.median(e_vis))
        wrong = rel[i].copy()
        wrong[:3, :3] = wrong[:3, :3] @ so3_exp([0.0, 0.03, 0.0])
        wrong[:3, 3] += np.array([0.3, 0.0, 0.0])
        bad.append(np.median(_reproject(seq, i, wrong)[0]))
    assert np.mean(good) < 6.0, good  # intensity levels of 255
    assert np.mean(bad) > 3 * np.mean(good), (good, bad)


@pytest.mark.skipif(not (DATA / "KITTI_00_gt.txt").is_file(), reason="../shared/data/KITTI_00_gt.txt absent")
def test_kitti_replay_has_the_real_path_length():
    """(c) the replayed camera retraces the real KITTI 00 window's path length."""
    seconds, start = 30.0, 100.0
    seq = make_sequence("kitti_replay", seconds=seconds, start_s=start, seed=0, height=32, width=64)
    gt = np.loadtxt(DATA / "KITTI_00_gt.txt").reshape(-1, 3, 4)[:, :, 3]
    times = np.loadtxt(DATA / "KITTI_00_gt_times.txt")
    m = (times - times[0] >= start) & (times - times[0] <= start + seconds)
    real = np.linalg.norm(np.diff(gt[m], axis=0), axis=1).sum()
    synth = np.linalg.norm(np.diff(seq.T_world_cam[:, :3, 3], axis=0), axis=1).sum()
    assert real > 100.0
    assert abs(synth - real) / real < 0.01, (synth, real)


@pytest.mark.skipif(not (DATA / "V102_groundtruth.csv").is_file(), reason="../shared/data/V102_groundtruth.csv absent")
def test_euroc_replay_runs_and_keeps_motion():
    seq = make_sequence("euroc_replay", seconds=5.0, start_s=20.0, seed=0, height=32, width=64)
    ang = np.degrees(rotation_angle(seq.relative_poses()[:, :3, :3])).sum()
    assert len(seq) == 101 and ang > 5.0


def test_deterministic_from_seed_and_extrinsic_not_identity():
    a = make_sequence("car", seconds=2.0, seed=11)
    b = make_sequence("car", seconds=2.0, seed=11)
    c = make_sequence("car", seconds=2.0, seed=12)
    np.testing.assert_array_equal(a.load_rgb(7), b.load_rgb(7))
    np.testing.assert_array_equal(a.imu, b.imu)
    assert not np.array_equal(a.imu, c.imu)
    assert np.abs(a.T_bc - np.eye(4)).max() > 0.5
    speed = np.linalg.norm(np.diff(a.T_world_cam[:, :3, 3], axis=0), axis=1) * 10.0
    assert speed.max() <= 15.5


def test_every_frame_has_structure_and_near_depth():
    seq = make_sequence("car", seconds=20.0, seed=2, height=32, width=64)
    for i in range(0, len(seq), 10):
        d = seq.load_depth(i)
        assert (d > 0).mean() > 0.5 and ((d > 0) & (d < 15)).mean() > 0.2
        assert seq.load_rgb(i).std() > 15


def test_write_euroc_round_trip(tmp_path):
    seq = make_sequence("mav", seconds=2.0, seed=4, height=32, width=64)
    write_euroc(seq, tmp_path / "s")
    back = load_euroc(tmp_path / "s")
    assert len(back) == len(seq)
    np.testing.assert_allclose(back.times_s, seq.times_s, atol=1e-9)
    np.testing.assert_allclose(back.T_world_cam, seq.T_world_cam, atol=1e-8)
    np.testing.assert_allclose(back.imu, seq.imu, atol=1e-8)
    np.testing.assert_allclose(back.T_bc, seq.T_bc, atol=1e-10)
    np.testing.assert_array_equal(back.load_rgb(3), seq.load_rgb(3))
    np.testing.assert_array_equal(back.load_depth(3), seq.load_depth(3))
    np.testing.assert_allclose(back.age_phi(10), seq.age_phi(10), atol=1e-7)


def test_speed_scale_replays_the_same_path_faster_and_caps_the_car():
    from dbvio_runtime.errors import InputError
    from dbvio_train.data.synthetic.trajectories import _time_scaled
    from dbvio_train.data.synthetic.world import make_trajectory

    base, start = make_trajectory("kitti_replay", 20.0, 1, start_s=40.0)
    t = np.linspace(0.0, 15.0, 41)
    # time scaling itself is exact: new(t) = base(1.25 t), velocity and body rate x1.25
    fast = _time_scaled(base, 1.25)
    np.testing.assert_allclose(fast.position_m(t), base.position_m(1.25 * t), atol=1e-9)
    np.testing.assert_allclose(fast.velocity_m_s(t), 1.25 * base.velocity_m_s(1.25 * t), atol=1e-9)
    np.testing.assert_allclose(fast.angular_velocity_body_rad_s(t), 1.25 * base.angular_velocity_body_rad_s(1.25 * t),
                               atol=1e-9)
    # a faster replay covers seconds * scale of the recording: the same path as the plain replay
    replay, start_fast = make_trajectory("kitti_replay", 16.0, 1, start_s=40.0, speed_scale=1.25)
    assert start_fast == start and replay.t_end_s >= 16.0
    assert np.abs(replay.position_m(t) - base.position_m(1.25 * t)).max() < 0.01  # refit of a longer window: mm
    slow_car, _ = make_trajectory("car", 30.0, 3, speed_scale=0.5)
    v = np.linalg.norm(slow_car.velocity_m_s(np.arange(0.0, 30.0, 0.1)), axis=-1)
    assert v.max() <= 7.5 + 0.05  # the 15 m/s cap, halved
    with pytest.raises(InputError, match="speed_scale"):
        make_trajectory("car", 10.0, 3, speed_scale=0.0)


def test_demo_speed_randomises_training_sequences_only():
    from dbvio_train.demo import FULL, dataset_specs

    specs = dataset_specs(FULL)
    train = [kw.get("speed_scale", 1.0) for split, kw in specs if split == "train"]
    test = [kw.get("speed_scale", 1.0) for split, kw in specs if split == "test"]
    lo, hi = FULL.train_speed_scales
    assert min(train) == lo and max(train) == hi and len(set(train)) > 2
    assert test == [1.0] * (FULL.test_car + FULL.test_replay)
