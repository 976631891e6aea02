"""Smooth body (IMU) trajectories with analytic derivatives: car, MAV, and replays of real motion.

A trajectory is a quintic B-spline of the body position and of its ZYX Euler angles
``[roll, pitch, yaw]`` in a gravity-aligned world (z up).  Quintic splines have continuous
acceleration and jerk, so the IMU synthesised from their analytic derivatives is smooth and
exactly consistent with the poses.  Body frame: x forward, y left, z up (vehicle / IMU).
Euler angles are singular only at pitch = +-90 deg, which none of the presets reaches
(real replays are re-expressed in this body frame first; EuRoC's tilt stays < 40 deg).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline, make_interp_spline, make_lsq_spline
from scipy.ndimage import gaussian_filter1d

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import euler_zyx_to_matrix, matrix_to_euler_zyx, quat_wxyz_to_matrix, se3_from_rt

#: rotation camera -> body for a forward camera on an x-forward / z-up body (cam z = body x)
R_BODY_CAM_NOMINAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: rotation EuRoC body (x up, z along the camera) -> dbvio synthetic body (x forward, z up), columns
R_EUROC_BODY_SYNTH_BODY = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class SplineTrajectory:
    """Body pose ``T_world_body(t)`` as quintic splines of position and ZYX Euler angles."""

    position: BSpline  # t -> (3,) metres, world
    euler_rpy: BSpline  # t -> (3,) rad [roll, pitch, yaw], yaw unwrapped
    t_start_s: float
    t_end_s: float

    def _check(self, t_s: ArrayLike) -> NDArray[np.float64]:
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        tol = 1e-9 * max(1.0, abs(self.t_end_s))
        if t.min() < self.t_start_s - tol or t.max() > self.t_end_s + tol:
            raise InputError(f"times [{t.min()}, {t.max()}] outside the trajectory [{self.t_start_s}, {self.t_end_s}] s")
        return t

    def position_m(self, t_s: ArrayLike) -> NDArray[np.float64]:
        return self.position(self._check(t_s))

    def velocity_m_s(self, t_s: ArrayLike) -> NDArray[np.float64]:
        return self.position(self._check(t_s), 1)

    def acceleration_m_s2(self, t_s: ArrayLike) -> NDArray[np.float64]:
        return self.position(self._check(t_s), 2)

    def R_world_body(self, t_s: ArrayLike) -> NDArray[np.float64]:
        return euler_zyx_to_matrix(self.euler_rpy(self._check(t_s)))

    def T_world_body(self, t_s: ArrayLike) -> NDArray[np.float64]:
        return se3_from_rt(self.R_world_body(t_s), self.position_m(t_s))

    def angular_velocity_body_rad_s(self, t_s: ArrayLike) -> NDArray[np.float64]:
        """Body-frame rate ``w`` with ``dR/dt = R hat(w)``, from the Euler rates (ZYX kinematics)."""
        t = self._check(t_s)
        roll, pitch, _ = self.euler_rpy(t).T
        dr, dp, dy = self.euler_rpy(t, 1).T
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        return np.stack([dr - dy * sp, dp * cr + dy * sr * cp, -dp * sr + dy * cr * cp], -1)


def _interp_trajectory(t: NDArray, pos: NDArray, rpy: NDArray) -> SplineTrajectory:
    rpy = rpy.copy()
    rpy[:, 2] = np.unwrap(rpy[:, 2])
    return SplineTrajectory(make_interp_spline(t, pos, k=5), make_interp_spline(t, rpy, k=5), float(t[0]), float(t[-1]))


def _lsq_trajectory(t: NDArray, pos: NDArray, rpy: NDArray, knot_dt_s: float) -> SplineTrajectory:
    """Least-squares quintic fit (smooths the jitter of real GT without losing its motion)."""
    rpy = rpy.copy()
    rpy[:, 2] = np.unwrap(rpy[:, 2])
    k = 5
    n_int = max(int(round((t[-1] - t[0]) / knot_dt_s)), 1)
    inner = np.linspace(t[0], t[-1], n_int + 1)[1:-1]
    knots = np.r_[[t[0]] * (k + 1), inner, [t[-1]] * (k + 1)]
    return SplineTrajectory(make_lsq_spline(t, pos, knots, k=k), make_lsq_spline(t, rpy, knots, k=k), float(t[0]), float(t[-1]))


def _smooth_noise(rng: np.random.Generator, t: NDArray, amplitude: float, periods_s: tuple[float, float], n: int = 3) -> NDArray:
    """Sum of ``n`` random sinusoids: a smooth band-limited random signal."""
    out = np.zeros_like(t)
    for _ in range(n):
        period = rng.uniform(*periods_s)
        out += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    return amplitude * out / n


def car_trajectory(seconds: float, seed: int, max_speed_m_s: float = 15.0, body_height_m: float = 1.0) -> SplineTrajectory:
    """KITTI-like drive: 0..15 m/s, yaw dominant (turn events + gentle curves), small pitch/roll."""
    rng = np.random.default_rng(seed)
    dt = 0.01
    t = np.arange(0.0, seconds + 2.0 + dt / 2, dt)  # 1 s margin each side, shifted below
    # turn events: raised-cosine yaw-rate bumps of +-(45..100) deg over 3..7 s
    yaw_rate = _smooth_noise(rng, t, 0.08, (8.0, 30.0))
    turn_level = np.zeros_like(t)
    t_ev = rng.uniform(2.0, 12.0)
    while t_ev < t[-1]:
        dur = rng.uniform(3.0, 7.0)
        angle = rng.choice([-1, 1]) * np.radians(rng.uniform(45, 100))
        m = (t >= t_ev) & (t <= t_ev + dur)
        bump = 0.5 * (1 - np.cos(2 * np.pi * (t[m] - t_ev) / dur))
        yaw_rate[m] += angle / (0.5 * dur) * bump
        turn_level[m] = np.maximum(turn_level[m], bump)
        t_ev += dur + rng.uniform(6.0, 20.0)
    base = rng.uniform(0.35, 0.7) * max_speed_m_s + _smooth_noise(rng, t, 0.5 * max_speed_m_s, (10.0, 40.0))
    speed = np.clip(base * (1.0 - 0.55 * turn_level), 0.0, max_speed_m_s)
    speed = np.clip(gaussian_filter1d(speed, 0.8 / dt), 0.0, max_speed_m_s)
    yaw = rng.uniform(-np.pi, np.pi) + np.cumsum(yaw_rate) * dt
    xy = np.cumsum(speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1), 0) * dt
    pitch = _smooth_noise(rng, t, 0.02, (3.0, 15.0)) - 0.002 * gaussian_filter1d(np.gradient(speed, dt), 50)
    roll = _smooth_noise(rng, t, 0.015, (2.0, 10.0)) - 0.01 * speed * yaw_rate / 9.81  # body leans out of turns
    z = body_height_m + _smooth_noise(rng, t, 0.03, (1.0, 5.0))
    sel = slice(0, None, 10)  # knots at 10 Hz through the smooth process
    tk = t[sel] - 1.0
    pos = np.c_[xy, z][sel]
    return _interp_trajectory(tk, pos, np.c_[roll, pitch, yaw][sel])


def mav_trajectory(seconds: float, seed: int, room_half_size_m: tuple[float, float] = (3.0, 2.5)) -> SplineTrajectory:
    """EuRoC-like flight: full 6-DoF in a room, fast yaw, +-15 deg roll/pitch, 0.3..2 m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(-1.0, seconds + 1.0 + 0.025, 0.05)
    x = _smooth_noise(rng, t, 2.0 * room_half_size_m[0], (6.0, 18.0))
    y = _smooth_noise(rng, t, 2.0 * room_half_size_m[1], (6.0, 18.0))
    z = 1.4 + _smooth_noise(rng, t, 1.2, (4.0, 12.0))
    vel = np.gradient(np.c_[x, y], t, axis=0)
    heading = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0] + 1e-9))
    yaw = gaussian_filter1d(heading, 20) + _smooth_noise(rng, t, 1.6, (3.0, 9.0))
    roll = _smooth_noise(rng, t, 0.45, (2.0, 6.0))
    pitch = _smooth_noise(rng, t, 0.45, (2.0, 6.0))
    return _interp_trajectory(t, np.c_[x, y, z], np.c_[roll, pitch, yaw])


def load_kitti_poses_txt(path: str | Path) -> NDArray[np.float64]:
    """KITTI odometry pose file (12 numbers a row, top 3x4 of T_world_cam) -> (N, 4, 4)."""
    from ..formats import read_number_rows

    rows = read_number_rows(Path(path), num_cols=12)
    T = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    return T


def kitti_replay_trajectory(
    gt_path: str | Path, times_path: str | Path, seconds: float, start_s: float | None, seed: int, T_body_cam: NDArray,
    time_scale: float = 1.0,
) -> tuple[SplineTrajectory, float]:
    """Replay a window of KITTI ground truth: the body follows the real camera's motion.

    The KITTI world is the first camera (y down); it is rotated to z up, and the body pose
    is ``T_world_cam @ inv(T_body_cam)`` so the synthetic camera retraces the real one.
    ``time_scale`` > 1 replays it faster (``seconds`` of output cover ``seconds * time_scale``
    of the recording).  Returns the trajectory (time from 0) and the start time used in the
    KITTI file.
    """
    from ..formats import read_number_rows

    T_wc = load_kitti_poses_txt(gt_path)
    times = read_number_rows(Path(times_path), num_cols=1)[:, 0]
    if times.shape[0] != T_wc.shape[0]:
        raise InputError(f"{times_path}: {times.shape[0]} times but {T_wc.shape[0]} poses in {gt_path}")
    fix = np.eye(4)
    fix[:3, :3] = R_BODY_CAM_NOMINAL  # camera-like world (x right, y down, z fwd) -> (x fwd, y left, z up)
    T_world_body = fix @ T_wc @ np.linalg.inv(T_body_cam)
    return _replay(times, T_world_body, seconds, start_s, seed, knot_dt_s=0.5, time_scale=time_scale)


def euroc_replay_trajectory(
    gt_csv: str | Path, seconds: float, start_s: float | None, seed: int, T_body_cam: NDArray,
    time_scale: float = 1.0,
) -> tuple[SplineTrajectory, float]:
    """Replay a window of EuRoC ground truth (body = IMU frame, world z up).

    The EuRoC body (x up, z along the camera) is re-expressed in the synthetic body frame
    (x forward, z up), so the synthetic forward camera looks where the real one looked.
    """
    from ..formats import read_number_rows

    rows = read_number_rows(Path(gt_csv), num_cols=8, delimiter=",", min_cols=True)
    times = (rows[:, 0] - rows[0, 0]) * 1e-9
    T_wb = se3_from_rt(quat_wxyz_to_matrix(rows[:, 4:8]), rows[:, 1:4])
    fix = np.eye(4)
    fix[:3, :3] = R_EUROC_BODY_SYNTH_BODY
    return _replay(times, T_wb @ fix, seconds, start_s, seed, knot_dt_s=0.1, time_scale=time_scale)


def _time_scaled(traj: SplineTrajectory, scale: float) -> SplineTrajectory:
    """``traj`` played ``scale`` times as fast: ``new(t) = traj(scale * t)`` (knots divided by scale)."""

    def faster(b: BSpline) -> BSpline:
        return BSpline(b.t / scale, b.c, b.k, extrapolate=b.extrapolate)

    return SplineTrajectory(faster(traj.position), faster(traj.euler_rpy), traj.t_start_s / scale, traj.t_end_s / scale)


def _replay(
    times: NDArray, T_world_body: NDArray, seconds: float, start_s: float | None, seed: int, knot_dt_s: float,
    time_scale: float = 1.0,
) -> tuple[SplineTrajectory, float]:
    """Fit a window (1 s margin each side) of real body poses; time 0 = ``start_s`` of the recording.

    With ``time_scale`` s the window covers ``seconds * s`` of the recording, played s times as
    fast (recording time ``start_s + s * t``).
    """
    if not time_scale > 0:
        raise InputError(f"time_scale must be > 0, got {time_scale}")
    if time_scale != 1.0:
        traj, start = _replay(times, T_world_body, seconds * time_scale, start_s, seed, knot_dt_s, 1.0)
        return _time_scaled(traj, time_scale), start
    t_rel = times - times[0]
    duration = float(t_rel[-1])
    if seconds > duration - 2.0:
        raise InputError(f"asked for {seconds} s of replay but the recording has {duration:.1f} s (2 s margin needed)")
    if start_s is None:
        start_s = float(np.random.default_rng(seed).uniform(1.0, duration - seconds - 1.0))
    if start_s < 1.0 or start_s + seconds > duration - 1.0:
        raise InputError(f"replay window [{start_s}, {start_s + seconds}] s must lie in [1, {duration - 1.0:.1f}] s")
    m = (t_rel >= start_s - 1.0) & (t_rel <= start_s + seconds + 1.0)
    T = T_world_body[m].copy()
    T[:, :3, 3] -= T[0, :3, 3]  # start near the origin: keeps the scene's float32 maths precise
    traj = _lsq_trajectory(t_rel[m] - start_s, T[:, :3, 3], matrix_to_euler_zyx(T[:, :3, :3]), knot_dt_s)
    return traj, float(start_s)
