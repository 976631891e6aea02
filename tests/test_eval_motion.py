"""Motion-dynamics analysis: analytic signals, then the paper's comparison on KITTI 00 and EuRoC V1_02."""

from __future__ import annotations


import numpy as np
import pytest

from dbvio_runtime.errors import InputError, TimestampError
from dbvio_runtime.geometry import se3_from_rt, so3_exp
from dbvio_runtime.trajectory_io import read_euroc_groundtruth, read_kitti, read_times
from dbvio_train.eval.motion import (
    autocorrelation,
    body_velocities,
    first_lag_below,
    motion_dynamics,
    resample_poses,
)
from conftest import SHARED_DATA

DATA = SHARED_DATA  # ../shared/data beside the repo (tests/conftest.py)
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is absent")


def _synthetic(rate_hz=50.0, duration_s=200.0, f_rot_hz=2.0, f_trans_hz=0.05):
    """Yaw oscillating at f_rot (fast), position oscillating at f_trans (slow)."""
    t = np.arange(0, duration_s, 1 / rate_hz)
    yaw = 0.2 * np.sin(2 * np.pi * f_rot_hz * t)
    R = so3_exp(np.stack([np.zeros_like(t), np.zeros_like(t), yaw], -1))
    p = np.stack([10 * np.sin(2 * np.pi * f_trans_hz * t), 5 * np.cos(2 * np.pi * f_trans_hz * t), np.zeros_like(t)], -1)
    return t, se3_from_rt(R, p)


def test_velocities_are_body_rates_and_world_velocity():
    t, T = _synthetic()
    sig = body_velocities(t, T)
    mid = t[:-1] + 0.5 * np.diff(t)
    np.testing.assert_allclose(sig.angular_velocity_rad_s[:, 2], 0.2 * 2 * np.pi * 2.0 * np.cos(2 * np.pi * 2.0 * mid), atol=0.05)
    np.testing.assert_allclose(sig.angular_velocity_rad_s[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(sig.linear_velocity_m_s[:, 0], 10 * 2 * np.pi * 0.05 * np.cos(2 * np.pi * 0.05 * mid), atol=1e-3)
    body = body_velocities(t, T, "body")
    np.testing.assert_allclose(np.linalg.norm(body.linear_velocity_m_s, axis=1), np.linalg.norm(sig.linear_velocity_m_s, axis=1))


def test_sinusoids_give_analytic_energy_and_lags():
    t, T = _synthetic()
    m = motion_dynamics(t, T, window_s=30.0)
    assert m.rot_energy_below_cutoff < 0.01  # 2 Hz: all energy above 0.5 Hz
    assert m.trans_energy_below_cutoff > 0.99  # 0.05 Hz
    # ACF of a sinusoid is cos(2 pi f tau) (times 1 - tau/T): below 0.5 after ~1 / (6 f)
    assert m.rot_acf_lag_s == pytest.approx(1 / 12, abs=0.01)
    assert m.trans_acf_lag_s == pytest.approx(1 / 0.3, rel=0.03)
    short = motion_dynamics(t, T, window_s=2.0)
    assert short.trans_acf_lag_s is None and short.to_dict()["trans_acf_lag_s"] is None


def test_acf_helpers():
    x = np.random.default_rng(0).normal(size=(4000, 2))
    acf = autocorrelation(x, 10)
    assert acf[0] == pytest.approx([1.0, 1.0]) and np.all(np.abs(acf[1:]) < 0.1)
    assert first_lag_below([1.0, 0.8, 0.4], dt_s=0.5) == pytest.approx(1.75 * 0.5)  # 1 + 0.3 / 0.4 samples
    assert first_lag_below([1.0, 0.9], 0.1) is None


def test_resampling_and_errors():
    t, T = _synthetic(rate_hz=200.0, duration_s=20.0)
    grid, T10 = resample_poses(t, T, 10.0)
    assert grid.size == 200 and np.allclose(np.diff(grid), 0.1)
    np.testing.assert_allclose(T10[:, :3, 3], T[::20, :3, 3], atol=1e-9)
    with pytest.raises(TimestampError):
        motion_dynamics(t[::-1], T)
    with pytest.raises(InputError, match="at least 3"):
        motion_dynamics(t[:2], T[:2])


@needs_data
def test_kitti_00_matches_the_paper():
    """Paper (KITTI): 42.2 % vs 91.4 % energy below 0.5 Hz; ACF < 0.5 at 0.17 s vs 7.57 s."""
    T = read_kitti(DATA / "KITTI_00_gt.txt").T_world_cam
    t = read_times(DATA / "KITTI_00_gt_times.txt")
    m = motion_dynamics(t, T)
    assert m.rot_energy_below_cutoff == pytest.approx(0.422, abs=0.03)
    assert m.rot_acf_lag_s == pytest.approx(0.17, abs=0.02)
    assert m.trans_energy_below_cutoff > 0.9
    assert 5.0 < m.trans_acf_lag_s < 10.0
    # the body-frame variant keeps the ordering (rotation forgets much faster)
    b = motion_dynamics(t, T, velocity_frame="body")
    assert b.rot_acf_lag_s < b.trans_acf_lag_s and b.rot_energy_below_cutoff < b.trans_energy_below_cutoff


@needs_data
def test_euroc_v102_rotation_forgets_faster():
    gt = read_euroc_groundtruth(DATA / "V102_groundtruth.csv")
    m = motion_dynamics(gt.times_s, gt.T_world_cam)
    assert m.rate_hz == pytest.approx(200.0, rel=1e-3)
    assert m.rot_acf_lag_s < m.trans_acf_lag_s
    assert m.rot_energy_below_cutoff < m.trans_energy_below_cutoff
