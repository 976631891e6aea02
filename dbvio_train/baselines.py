"""Non-learned baselines the learned model is judged against.

``imu_dead_reckoning`` is strapdown integration of the same noisy IMU the network sees,
given the *true* initial attitude and velocity (the fairest start a baseline can get), so
"beats dead reckoning" means the network adds information, not that the baseline was
handicapped.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dbvio_runtime.geometry import se3_from_rt, so3_exp
from dbvio_runtime.imu import GRAVITY_M_S2, resample_imu

GRAVITY_WORLD_M_S2 = np.array([0.0, 0.0, -GRAVITY_M_S2])


def initial_velocity(times_s: ArrayLike, p_world: ArrayLike) -> NDArray[np.float64]:
    """Velocity at the first frame from the first three GT positions (second-order accurate)."""
    t = np.asarray(times_s, dtype=np.float64)
    p = np.asarray(p_world, dtype=np.float64)
    # derivative at t0 of the parabola through (t0, p0), (t1, p1), (t2, p2)
    h1, h2 = t[1] - t[0], t[2] - t[0]
    return (-(h1 + h2) / (h1 * h2)) * p[0] + (h2 / (h1 * (h2 - h1))) * p[1] - (h1 / (h2 * (h2 - h1))) * p[2]


def imu_dead_reckoning(
    imu: ArrayLike,
    times_s: ArrayLike,
    T_world_body0: ArrayLike,
    v_world0_m_s: ArrayLike,
    T_body_cam: ArrayLike | None = None,
    samples_per_interval: int = 11,
    gravity_world_m_s2: ArrayLike = GRAVITY_WORLD_M_S2,
) -> NDArray[np.float64]:
    """Integrate gyro + accelerometer from a known start; camera poses ``(N, 4, 4)`` at ``times_s``.

    Each frame interval is resampled with the runtime's window rule (``samples_per_interval``
    samples) and integrated sample to sample: attitude by the so(3) exponential of the held
    rate, velocity and position with the mean world acceleration of the two ends (trapezoid).
    """
    t = np.asarray(times_s, dtype=np.float64)
    g_w = np.asarray(gravity_world_m_s2, dtype=np.float64)
    T0 = np.asarray(T_world_body0, dtype=np.float64)
    T_bc = np.eye(4) if T_body_cam is None else np.asarray(T_body_cam, dtype=np.float64)
    R, p, v = T0[:3, :3].copy(), T0[:3, 3].copy(), np.asarray(v_world0_m_s, dtype=np.float64).copy()
    out = np.empty((t.size, 4, 4))
    out[0] = se3_from_rt(R, p) @ T_bc
    for i in range(t.size - 1):
        w = resample_imu(imu, t[i], t[i + 1], samples_per_interval)
        dts = np.diff(w[:, 0])
        for j, dt in enumerate(dts):
            a0 = R @ w[j, 4:7] + g_w
            R_next = R @ so3_exp(w[j, 1:4] * dt)
            a1 = R_next @ w[j + 1, 4:7] + g_w
            a = 0.5 * (a0 + a1)
            p = p + v * dt + 0.5 * a * dt * dt
            v = v + a * dt
            R = R_next
        out[i + 1] = se3_from_rt(R, p) @ T_bc
    return out
