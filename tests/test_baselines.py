"""IMU dead reckoning reproduces an analytic trajectory from a noise-free IMU."""

from __future__ import annotations

import numpy as np

from dbvio_runtime import geometry as g
from dbvio_runtime.imu import GRAVITY_M_S2
from dbvio_train.baselines import imu_dead_reckoning, initial_velocity


def test_dead_reckoning_of_a_circle_at_constant_speed():
    radius_m, yaw_rate = 20.0, 0.3  # 6 m/s around a 20 m circle
    t_imu = np.arange(0, 1001) * 0.01
    gyro = np.tile([0.0, 0.0, yaw_rate], (t_imu.size, 1))
    acc = np.tile([0.0, radius_m * yaw_rate**2, GRAVITY_M_S2], (t_imu.size, 1))  # centripetal + gravity, body frame
    imu = np.column_stack([t_imu, gyro, acc])
    t_frames = t_imu[::10]

    def truth(t):
        R = g.so3_exp(np.array([0.0, 0.0, yaw_rate * t]))
        p = radius_m * np.array([np.sin(yaw_rate * t), 1 - np.cos(yaw_rate * t), 0.0])
        return g.se3_from_rt(R, p)

    gt = np.stack([truth(t) for t in t_frames])
    v0 = initial_velocity(t_frames, gt[:, :3, 3])
    np.testing.assert_allclose(v0, [radius_m * yaw_rate, 0.0, 0.0], atol=0.02)
    est = imu_dead_reckoning(imu, t_frames, gt[0], [radius_m * yaw_rate, 0, 0])
    pos_err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    rot_err = g.rotation_angle(np.swapaxes(est[:, :3, :3], 1, 2) @ gt[:, :3, :3])
    # trapezoid integration at 100 Hz of a 1.8 m/s^2 centripetal acceleration: mm-level over 60 m
    assert pos_err.max() < 0.01, pos_err.max()
    assert rot_err.max() < 1e-9
    # a 0.05 m/s^2 accelerometer bias must show up as ~0.5 b t^2 = 2.5 m after 10 s
    biased = imu.copy()
    biased[:, 4] += 0.05
    drift = np.linalg.norm(imu_dead_reckoning(biased, t_frames, gt[0], [6.0, 0, 0])[-1, :3, 3] - gt[-1, :3, 3])
    assert 1.0 < drift < 4.0
