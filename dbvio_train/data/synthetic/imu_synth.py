"""IMU synthesis from a trajectory's analytic derivatives, with white noise and bias random walk.

The accelerometer measures specific force in the body frame, ``f = R_wb^T (a_world + g e_z)``
(world z up, so a resting IMU reads +g upward); the gyroscope the body rate ``w`` with
``dR_wb/dt = R_wb hat(w)``.  Noise follows the continuous-time model of Kalibr / EuRoC:
white noise of density ``sigma`` [unit/sqrt(Hz)] becomes ``sigma * sqrt(rate)`` per sample,
a bias random walk of density ``sigma_rw`` steps by ``sigma_rw * sqrt(dt)`` per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError
from dbvio_runtime.imu import GRAVITY_M_S2

from .trajectories import SplineTrajectory


@dataclass(frozen=True)
class ImuNoise:
    """Noise densities; defaults = EuRoC's ADIS16448 sensor.yaml values."""

    gyro_noise_rad_s_sqrt_hz: float = 1.6968e-4
    gyro_random_walk_rad_s2_sqrt_hz: float = 1.9393e-5
    acc_noise_m_s2_sqrt_hz: float = 2.0e-3
    acc_random_walk_m_s3_sqrt_hz: float = 3.0e-3
    gyro_bias_init_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_bias_init_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def noise_free(cls) -> "ImuNoise":
        return cls(0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SynthImu:
    """``imu (M, 7)`` measurements plus the true biases that corrupted them."""

    imu: NDArray[np.float64]
    gyro_bias_rad_s: NDArray[np.float64] = field(repr=False)
    acc_bias_m_s2: NDArray[np.float64] = field(repr=False)


def ideal_imu(traj: SplineTrajectory, t_s: NDArray, gravity_m_s2: float = GRAVITY_M_S2) -> NDArray[np.float64]:
    """Noise-free ``(M, 7)`` [t, gyro, specific force] at times ``t_s``."""
    R = traj.R_world_body(t_s)
    a_w = traj.acceleration_m_s2(t_s) + np.array([0.0, 0.0, gravity_m_s2])
    f_b = np.einsum("nji,nj->ni", R, a_w)  # R^T a
    return np.c_[t_s, traj.angular_velocity_body_rad_s(t_s), f_b]


def synthesize_imu(
    traj: SplineTrajectory,
    t_start_s: float,
    t_end_s: float,
    rate_hz: float,
    noise: ImuNoise = ImuNoise(),
    seed: int = 0,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> SynthImu:
    """IMU at ``rate_hz`` on ``t_start_s + j / rate_hz`` covering ``[t_start_s, t_end_s]``."""
    if rate_hz <= 0 or t_end_s <= t_start_s:
        raise InputError(f"need rate_hz > 0 and t_end > t_start, got {rate_hz}, [{t_start_s}, {t_end_s}]")
    n = int(np.floor((t_end_s - t_start_s) * rate_hz + 1e-6)) + 1
    t = t_start_s + np.arange(n) / rate_hz
    imu = ideal_imu(traj, t, gravity_m_s2)
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    bg = np.asarray(noise.gyro_bias_init_rad_s, float) + np.cumsum(
        rng.standard_normal((n, 3)) * noise.gyro_random_walk_rad_s2_sqrt_hz * np.sqrt(dt), axis=0)
    ba = np.asarray(noise.acc_bias_init_m_s2, float) + np.cumsum(
        rng.standard_normal((n, 3)) * noise.acc_random_walk_m_s3_sqrt_hz * np.sqrt(dt), axis=0)
    imu[:, 1:4] += bg + rng.standard_normal((n, 3)) * noise.gyro_noise_rad_s_sqrt_hz * np.sqrt(rate_hz)
    imu[:, 4:7] += ba + rng.standard_normal((n, 3)) * noise.acc_noise_m_s2_sqrt_hz * np.sqrt(rate_hz)
    return SynthImu(imu, bg, ba)
