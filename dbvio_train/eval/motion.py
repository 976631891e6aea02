"""The paper's model-free motion-dynamics analysis: do rotation and translation have different memory?

From ground-truth poses (no model involved):

1. angular velocity ``omega_i = log(R_i^T R_{i+1}) / dt_i`` (rad/s, body/camera frame, what a
   gyro measures) and linear velocity ``v_i = (p_{i+1} - p_i) / dt_i`` (m/s) in the world frame
   (what EuRoC's ``v_RS_R`` records); ``velocity_frame="body"`` gives ``R_i^T (p_{i+1} - p_i) / dt_i``
   instead, the relative-translation label per second.  On KITTI 00 the world frame reproduces
   the paper's translation numbers far better (a car's lateral and vertical body velocity is
   small and noisy, which normalisation turns into high-frequency "energy");
2. each axis normalised to zero mean and unit variance, so the comparison reflects temporal
   structure, not rad/s versus m/s;
3. Welch PSD per axis (:func:`scipy.signal.welch`); the fraction of energy below
   ``cutoff_hz`` (0.5 Hz) is the in-band power summed over the three axes over the total;
4. normalised autocorrelation (biased estimator, ``acf[0] = 1``) averaged over the axes that vary;
   the lag where it first drops below 0.5, linearly interpolated between samples, searched
   over ``window_s`` (10 s); ``None`` when it stays above within the window ("> window").

Optionally the poses are first resampled to ``rate_hz`` (positions linear, rotations slerp),
which makes very high-rate ground truth (EuRoC Vicon, 200 Hz) comparable.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import welch
from scipy.spatial.transform import Rotation, Slerp

from dbvio_runtime.errors import InputError, NonFiniteInputError, TimestampError
from dbvio_runtime.geometry import se3_from_rt, so3_log

__all__ = [
    "VelocityFrame",
    "MotionSignals",
    "MotionDynamics",
    "resample_poses",
    "body_velocities",
    "normalise_axes",
    "energy_fraction_below",
    "autocorrelation",
    "first_lag_below",
    "motion_dynamics",
]

#: the paper's frequency split (Hz) and ACF threshold / window
CUTOFF_HZ = 0.5
ACF_THRESHOLD = 0.5
ACF_WINDOW_S = 10.0
#: Welch segment length (s): long enough for a fine resolution around 0.5 Hz at any rate
WELCH_SEGMENT_S = 25.6


class VelocityFrame(str, enum.Enum):
    BODY = "body"
    WORLD = "world"


@dataclass(frozen=True)
class MotionSignals:
    """Per-interval velocities at ``times_s`` (the interval starts), and the sample rate used."""

    times_s: NDArray[np.float64]
    angular_velocity_rad_s: NDArray[np.float64]  # (M, 3)
    linear_velocity_m_s: NDArray[np.float64]  # (M, 3)
    rate_hz: float


@dataclass(frozen=True)
class MotionDynamics:
    """Results of :func:`motion_dynamics`; curves kept for the figure."""

    rate_hz: float
    cutoff_hz: float
    window_s: float
    rot_energy_below_cutoff: float
    trans_energy_below_cutoff: float
    rot_acf_lag_s: float | None  # None: stays above the threshold over the whole window
    trans_acf_lag_s: float | None
    freqs_hz: NDArray[np.float64] = field(repr=False)
    rot_psd: NDArray[np.float64] = field(repr=False)  # (F, 3), of the normalised signals
    trans_psd: NDArray[np.float64] = field(repr=False)
    lags_s: NDArray[np.float64] = field(repr=False)
    rot_acf: NDArray[np.float64] = field(repr=False)  # mean over axes
    trans_acf: NDArray[np.float64] = field(repr=False)

    def to_dict(self) -> dict:
        """JSON-ready summary; key names follow ``dbvio-motion --json`` (cutoff 0.5 Hz)."""
        tag = f"{self.cutoff_hz:g}".replace(".", "p")
        return {
            f"rot_energy_below_{tag}hz": self.rot_energy_below_cutoff,
            f"trans_energy_below_{tag}hz": self.trans_energy_below_cutoff,
            "rot_acf_lag_s": self.rot_acf_lag_s,
            "trans_acf_lag_s": self.trans_acf_lag_s,
            "rate_hz": self.rate_hz,
            "window_s": self.window_s,
        }


def _check(times_s: ArrayLike, T_world_cam: ArrayLike) -> tuple[NDArray, NDArray]:
    t = np.asarray(times_s, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or t.shape != (T.shape[0],):
        raise InputError(f"need times_s (N,) and T_world_cam (N, 4, 4), got {t.shape} and {T.shape}")
    if T.shape[0] < 3:
        raise InputError(f"need at least 3 poses, got {T.shape[0]}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(T))):
        raise NonFiniteInputError("times_s or T_world_cam holds NaN or Inf")
    if np.any(np.diff(t) <= 0):
        raise TimestampError("times_s must increase strictly")
    return t, T


def resample_poses(times_s: ArrayLike, T_world_cam: ArrayLike, rate_hz: float) -> tuple[NDArray, NDArray]:
    """Poses on a uniform grid at ``rate_hz`` over the recorded span (linear positions, slerp)."""
    t, T = _check(times_s, T_world_cam)
    if not rate_hz > 0:
        raise InputError(f"rate_hz must be > 0, got {rate_hz}")
    grid = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * rate_hz + 1e-9)) + 1) / rate_hz
    grid = grid[grid <= t[-1]]
    pos = np.stack([np.interp(grid, t, T[:, k, 3]) for k in range(3)], axis=-1)
    rot = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))(grid).as_matrix()
    return grid, se3_from_rt(rot, pos)


def body_velocities(
    times_s: ArrayLike, T_world_cam: ArrayLike, velocity_frame: VelocityFrame | str = VelocityFrame.WORLD
) -> MotionSignals:
    """Angular (body frame) and linear (world or body frame) velocity over each interval."""
    t, T = _check(times_s, T_world_cam)
    dt = np.diff(t)
    R = T[:, :3, :3]
    omega = so3_log(np.swapaxes(R[:-1], -1, -2) @ R[1:]) / dt[:, None]
    dp = np.diff(T[:, :3, 3], axis=0)
    if VelocityFrame(velocity_frame) is VelocityFrame.BODY:
        dp = np.einsum("nji,nj->ni", R[:-1], dp)  # R_i^T dp
    return MotionSignals(t[:-1], omega, dp / dt[:, None], float(1.0 / np.median(dt)))


def normalise_axes(x: ArrayLike) -> NDArray[np.float64]:
    """Each column to zero mean, unit variance (a constant column becomes zeros)."""
    x = np.asarray(x, dtype=np.float64)
    sd = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(sd > 0, sd, 1.0)


def energy_fraction_below(freqs_hz: ArrayLike, psd: ArrayLike, cutoff_hz: float) -> float:
    """Share of PSD power (summed over the axes, columns of ``psd``) at frequencies < cutoff."""
    f = np.asarray(freqs_hz, dtype=np.float64)
    p = np.asarray(psd, dtype=np.float64).reshape(f.shape[0], -1)
    total = float(np.sum(p))
    if total <= 0:
        raise InputError("signal has no energy (constant motion)")
    return float(np.sum(p[f < cutoff_hz]) / total)


def autocorrelation(x: ArrayLike, max_lag: int) -> NDArray[np.float64]:
    """Normalised (biased) autocorrelation of each column, lags ``0..max_lag``, via FFT."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    n = x.shape[0]
    xc = x - x.mean(axis=0)
    nfft = 1 << int(np.ceil(np.log2(2 * n - 1)))
    spec = np.fft.rfft(xc, nfft, axis=0)
    acov = np.fft.irfft(spec * np.conj(spec), nfft, axis=0)[: min(max_lag, n - 1) + 1]
    var = acov[0]
    return acov / np.where(var > 0, var, 1.0)


def first_lag_below(acf: ArrayLike, dt_s: float, threshold: float = ACF_THRESHOLD) -> float | None:
    """Lag (s) where ``acf`` first drops below ``threshold``, interpolated; None if never."""
    a = np.asarray(acf, dtype=np.float64)
    below = np.flatnonzero(a < threshold)
    if below.size == 0:
        return None
    k = int(below[0])
    if k == 0:
        return 0.0
    frac = (a[k - 1] - threshold) / (a[k - 1] - a[k])
    return float((k - 1 + frac) * dt_s)


def _mean_acf(x: NDArray[np.float64], max_lag: int) -> NDArray[np.float64]:
    """ACF averaged over the axes that move (a constant axis has no correlation to speak of)."""
    active = x.std(axis=0) > 0
    if not np.any(active):
        raise InputError("no axis varies: the motion is constant")
    return autocorrelation(x[:, active], max_lag).mean(axis=1)


def motion_dynamics(
    times_s: ArrayLike,
    T_world_cam: ArrayLike,
    rate_hz: float | None = None,
    cutoff_hz: float = CUTOFF_HZ,
    window_s: float = ACF_WINDOW_S,
    welch_segment_s: float = WELCH_SEGMENT_S,
    velocity_frame: VelocityFrame | str = VelocityFrame.WORLD,
) -> MotionDynamics:
    """PSD energy split and ACF memory of rotation vs translation (the paper's Fig. / Sec.).

    ``rate_hz=None`` analyses the poses at their own (median) rate; the velocities are
    treated as uniformly sampled at that rate (resample first if they are not).
    """
    if rate_hz is not None:
        times_s, T_world_cam = resample_poses(times_s, T_world_cam, rate_hz)
    sig = body_velocities(times_s, T_world_cam, velocity_frame)
    fs = sig.rate_hz
    rot = normalise_axes(sig.angular_velocity_rad_s)
    trans = normalise_axes(sig.linear_velocity_m_s)
    nperseg = min(rot.shape[0], max(8, int(round(welch_segment_s * fs))))
    freqs, rot_psd = welch(rot, fs=fs, nperseg=nperseg, axis=0)
    _, trans_psd = welch(trans, fs=fs, nperseg=nperseg, axis=0)
    max_lag = int(round(window_s * fs))
    rot_acf = _mean_acf(rot, max_lag)
    trans_acf = _mean_acf(trans, max_lag)
    return MotionDynamics(
        rate_hz=fs,
        cutoff_hz=float(cutoff_hz),
        window_s=float(window_s),
        rot_energy_below_cutoff=energy_fraction_below(freqs, rot_psd, cutoff_hz),
        trans_energy_below_cutoff=energy_fraction_below(freqs, trans_psd, cutoff_hz),
        rot_acf_lag_s=first_lag_below(rot_acf, 1.0 / fs),
        trans_acf_lag_s=first_lag_below(trans_acf, 1.0 / fs),
        freqs_hz=freqs,
        rot_psd=rot_psd,
        trans_psd=trans_psd,
        lags_s=np.arange(rot_acf.shape[0]) / fs,
        rot_acf=rot_acf,
        trans_acf=trans_acf,
    )
