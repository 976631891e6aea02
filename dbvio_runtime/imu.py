"""IMU windows and Attitude-Guided Encoding (AGE) in NumPy.

The one definition used by training-data preparation and by the runtime, so what the
network sees in training is bit-for-bit what it sees deployed.

IMU arrays are ``(n, 7) = [t_s, gyro_xyz (rad/s), acc_xyz (m/s^2)]`` in the IMU/body
frame; the accelerometer reads specific force (+9.81 m/s^2 upward at rest).

**Window rule.** The pair of frames ``(t_a, t_b)`` gets ``k + 1`` samples on the uniform
grid ``t_a + j (t_b - t_a) / k, j = 0..k`` (paper: k = 10 on KITTI, 11 samples a pair),
linearly interpolated from the stream.  The end sample of one window is the start sample
of the next, so consecutive windows share exactly one sample.

**AGE.** ``R_{j+1} = R_j exp((R_cb w_j)^ dt_j)`` with the rate of sample *j* held over
``[t_j, t_{j+1}]`` (the paper's product of incremental exponentials), ``phi_j = log(R_j)``
for every sample of the window.  The paper writes the extrinsic as ``R_bc w``; with
dbvio's convention (``R_bc`` maps camera-frame vectors into the body frame) the rate in the
camera frame is ``R_bc^T w_b``, which is what is integrated: the attitude is the camera's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ImuWindowError, InputError, NonFiniteInputError, TimestampError
from .geometry import euler_zyx_to_matrix, so3_exp, so3_log

IMU_COLUMNS = ("t_s", "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2")
GRAVITY_M_S2 = 9.80665
#: a window may start/end this far (s) outside the IMU stream and still be served (clock jitter)
DEFAULT_EDGE_TOLERANCE_S = 1e-3
#: accelerometer seconds after the first frame averaged for the initial attitude (training and dbvio-run)
GRAVITY_ALIGN_WINDOW_S = 0.5


def validate_imu(imu: ArrayLike, name: str = "imu", min_samples: int = 1) -> NDArray[np.float64]:
    """Check an ``(n, 7)`` IMU block: real float dtype, finite, strictly increasing time.

    Returns a float64 copy-free view where possible. Raises the specific
    :class:`~dbvio_runtime.errors.InputError` subclass that says what was expected.
    """
    a = np.asarray(imu)
    if a.dtype.kind not in "fiu" or a.dtype == np.bool_:
        raise InputError(f"{name}: expected a real numeric array of shape (n, 7), got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 7:
        raise InputError(f"{name}: expected shape (n, 7) = [t_s, gyro_xyz, acc_xyz], got {a.shape}")
    if a.shape[0] < min_samples:
        raise ImuWindowError(f"{name}: expected at least {min_samples} samples, got {a.shape[0]}")
    a = a.astype(np.float64, copy=False)
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.isfinite(a))[0, 0])
        raise NonFiniteInputError(f"{name}: row {bad} holds NaN or Inf")
    if a.shape[0] > 1:
        dt = np.diff(a[:, 0])
        if np.any(dt <= 0):
            bad = int(np.argmax(dt <= 0))
            raise TimestampError(
                f"{name}: timestamps must be strictly increasing; row {bad + 1} has t={a[bad + 1, 0]!r} "
                f"after t={a[bad, 0]!r}"
            )
    return a


def window_times(t_start_s: float, t_end_s: float, num_samples: int) -> NDArray[np.float64]:
    """The uniform grid of ``num_samples`` times spanning ``[t_start_s, t_end_s]`` inclusive."""
    if num_samples < 2:
        raise InputError(f"num_samples must be >= 2, got {num_samples}")
    if not (np.isfinite(t_start_s) and np.isfinite(t_end_s)) or t_end_s <= t_start_s:
        raise TimestampError(f"frame interval must satisfy t_start < t_end, got [{t_start_s!r}, {t_end_s!r}]")
    return np.linspace(t_start_s, t_end_s, num_samples)


def resample_imu(
    imu: ArrayLike,
    t_start_s: float,
    t_end_s: float,
    num_samples: int,
    edge_tolerance_s: float = DEFAULT_EDGE_TOLERANCE_S,
) -> NDArray[np.float64]:
    """Interpolate an IMU stream onto ``num_samples`` (= k + 1) samples spanning a frame interval.

    The stream may have any rate and irregular timestamps but must cover the interval
    (to within ``edge_tolerance_s``, where the first/last sample is held).  Linear
    interpolation is exact for signals linear in time.  Returns ``(num_samples, 7)``.
    """
    a = validate_imu(imu, min_samples=2)
    grid = window_times(t_start_s, t_end_s, num_samples)
    t = a[:, 0]
    if t[0] > t_start_s + edge_tolerance_s or t[-1] < t_end_s - edge_tolerance_s:
        raise ImuWindowError(
            f"IMU covers [{t[0]:.6f}, {t[-1]:.6f}] s but the frame interval is "
            f"[{t_start_s:.6f}, {t_end_s:.6f}] s (tolerance {edge_tolerance_s} s)"
        )
    out = np.empty((num_samples, 7))
    out[:, 0] = grid
    for c in range(1, 7):
        out[:, c] = np.interp(grid, t, a[:, c])
    return out


@dataclass(frozen=True)
class AgeWindow:
    """One window's AGE output: ``phi`` (k+1, 3) camera attitude log per sample, ``R_end``."""

    phi: NDArray[np.float64]
    R_end: NDArray[np.float64]


def integrate_attitude(
    R_start: ArrayLike, gyro_rad_s: ArrayLike, t_s: ArrayLike, R_bc: ArrayLike | None = None
) -> AgeWindow:
    """AGE over one window: attitudes at every sample, from ``R_start`` at the first one.

    ``gyro_rad_s`` ``(m, 3)`` body-frame rates at times ``t_s`` ``(m,)``; the rate of
    sample *j* is held over ``[t_j, t_{j+1}]``.  ``R_bc`` (camera to body, identity by
    default) turns body rates into camera rates, so ``R_start`` and the results are
    camera attitudes ``R_world_cam``.
    """
    gyro = np.asarray(gyro_rad_s, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    R = np.asarray(R_start, dtype=np.float64)
    if gyro.ndim != 2 or gyro.shape[1] != 3 or t.shape != (gyro.shape[0],):
        raise InputError(f"expected gyro (m, 3) and t (m,), got {gyro.shape} and {t.shape}")
    if R.shape != (3, 3):
        raise InputError(f"R_start must be (3, 3), got {R.shape}")
    w_cam = gyro if R_bc is None else gyro @ np.asarray(R_bc, dtype=np.float64)  # = (R_bc^T w)^T
    dt = np.diff(t)
    incr = so3_exp(w_cam[:-1] * dt[:, None])  # (m-1, 3, 3)
    Rs = np.empty((gyro.shape[0], 3, 3))
    Rs[0] = R
    for j in range(incr.shape[0]):
        Rs[j + 1] = Rs[j] @ incr[j]
    # re-orthonormalise the carried attitude so hours of streaming do not drift off SO(3)
    u, _, vt = np.linalg.svd(Rs[-1])
    R_end = u @ vt
    return AgeWindow(phi=so3_log(Rs), R_end=R_end)


class AttitudeIntegrator:
    """AGE with the attitude carried across windows (the runtime's and the loader's state).

    ``step(window)`` takes one resampled ``(k+1, 7)`` window, returns ``phi`` ``(k+1, 3)``
    and advances the carried attitude to the window's last sample, which is the next
    window's first.  ``attitude`` is ``R_world_cam`` with a gravity-aligned world.
    """

    def __init__(self, R_bc: ArrayLike | None = None, R_world_cam0: ArrayLike | None = None):
        self.R_bc = np.eye(3) if R_bc is None else np.array(R_bc, dtype=np.float64)
        self.attitude = np.eye(3) if R_world_cam0 is None else np.array(R_world_cam0, dtype=np.float64)

    def peek(self, window: ArrayLike) -> AgeWindow:
        """The AGE result of ``window`` without changing the carried attitude."""
        w = np.asarray(window, dtype=np.float64)
        return integrate_attitude(self.attitude, w[:, 1:4], w[:, 0], self.R_bc)

    def step(self, window: ArrayLike) -> NDArray[np.float64]:
        res = self.peek(window)
        self.attitude = res.R_end
        return res.phi


def age_relative_rotation(phi: ArrayLike) -> NDArray[np.float64]:
    """Rotation vector of a window's last AGE attitude in its first: ``log(exp(phi_0)^T exp(phi_k))``.

    ``phi`` is ``(..., k+1, 3)`` (one window of :meth:`AttitudeIntegrator.step`); the result
    ``(..., 3)`` is the camera's relative rotation over the frame pair from the gyro alone --
    the prior the rotation branch corrects (``ModelConfig.age_rotation_prior``).
    """
    p = np.asarray(phi, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 3 or p.shape[-2] < 2:
        raise InputError(f"phi: expected (..., k+1 >= 2, 3), got {p.shape}")
    R0, R1 = so3_exp(p[..., 0, :]), so3_exp(p[..., -1, :])
    return so3_log(np.swapaxes(R0, -1, -2) @ R1)


def gravity_alignment(acc_m_s2: ArrayLike) -> NDArray[np.float64]:
    """``R_world_body`` with roll/pitch from the mean specific force, yaw 0 (world z up).

    At rest the accelerometer reads ``R_world_body^T @ [0, 0, g]``; the returned rotation
    maps that measured direction onto +z.  ``acc_m_s2`` is ``(3,)`` or ``(n, 3)`` (averaged).
    """
    f = np.asarray(acc_m_s2, dtype=np.float64)
    if f.ndim == 2:
        f = f.mean(axis=0)
    if f.shape != (3,) or not np.all(np.isfinite(f)):
        raise InputError(f"expected finite accelerometer samples (3,) or (n, 3), got shape {np.shape(acc_m_s2)}")
    if np.linalg.norm(f) < 0.5 * GRAVITY_M_S2:
        raise InputError(
            f"mean specific force {np.linalg.norm(f):.3f} m/s^2 is far below gravity: "
            "cannot align to gravity (is the accelerometer in m/s^2?)"
        )
    roll = np.arctan2(f[1], f[2])
    pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
    return euler_zyx_to_matrix(np.array([roll, pitch, 0.0]))


def initial_camera_attitude(
    imu: ArrayLike, t0_s: float, R_bc: ArrayLike, window_s: float = GRAVITY_ALIGN_WINDOW_S
) -> NDArray[np.float64]:
    """AGE's start ``R_world_cam``: gravity alignment of the samples in ``[t0 - 1 ms, t0 + window_s]``
    (the first sample if none), composed with ``R_bc``.  One definition for training data
    (``Sequence.initial_attitude``) and whole-sequence runs (``dbvio-run``)."""
    a = np.asarray(imu, dtype=np.float64)
    sel = (a[:, 0] >= t0_s - 1e-3) & (a[:, 0] <= t0_s + window_s)
    acc = a[sel, 4:7] if np.any(sel) else a[:1, 4:7]
    return gravity_alignment(acc) @ np.asarray(R_bc, dtype=np.float64)
