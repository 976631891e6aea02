"""IMU core: window resampling and Attitude-Guided Encoding (AGE) on real motion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbvio_runtime import geometry as g
from dbvio_runtime.errors import ImuWindowError, InputError, NonFiniteInputError, TimestampError
from dbvio_runtime.imu import (
    GRAVITY_M_S2,
    AttitudeIntegrator,
    gravity_alignment,
    integrate_attitude,
    resample_imu,
    validate_imu,
)


def _load_v102(shared_data):
    raw = np.loadtxt(shared_data / "V102_groundtruth.csv", delimiter=",", comments="#")
    t_s = (raw[:, 0].astype(np.int64) - int(raw[0, 0])) * 1e-9
    R_world_body = g.quat_wxyz_to_matrix(raw[:, 4:8])
    return t_s, R_world_body


def test_age_reproduces_real_euroc_attitude_over_whole_sequence(shared_data):
    """Body rates derived from V1_02's 200 Hz Vicon attitude, integrated back in 11-sample windows.

    The rate of each interval is defined as log(R_i^T R_{i+1}) / dt_i, the constant rate that
    moves R_i to R_{i+1}; AGE holds sample i's rate over [t_i, t_{i+1}], so integration must
    return the recorded attitudes up to float64 round-off.  16 700 chained products of
    unit-norm matrices accumulate ~1e-16 per product, i.e. ~1e-12 rad; the re-orthonormalised
    carry keeps it there.  The bound 1e-8 rad (2e-6 deg) leaves four orders of margin and still
    catches any real mistake: a frame swap, a wrong Delta-t, or an off-by-one in the window rule
    are all > 1e-3 rad within a second.
    """
    t_s, R_wb = _load_v102(shared_data)
    assert 83.0 < t_s[-1] < 84.0  # the reference file's documented ~83.5 s
    dt = np.diff(t_s)
    gyro_b = g.so3_log(np.swapaxes(R_wb[:-1], -1, -2) @ R_wb[1:]) / dt[:, None]
    gyro_b = np.vstack([gyro_b, gyro_b[-1:]])  # last sample's rate is never integrated over

    # a non-identity camera extrinsic: the attitude integrated is the camera's, R_wc = R_wb R_bc
    R_bc = g.so3_exp(np.array([-1.2, 1.2, -1.2]) / np.sqrt(3) * 2.1)
    imu = np.column_stack([t_s, gyro_b, np.zeros_like(gyro_b)])
    k = 10
    n_windows = (len(t_s) - 1) // k
    integ = AttitudeIntegrator(R_bc=R_bc, R_world_cam0=R_wb[0] @ R_bc)
    worst = 0.0
    for i in range(n_windows):
        window = imu[i * k : (i + 1) * k + 1]
        phi = integ.step(window)
        truth = R_wb[i * k : (i + 1) * k + 1] @ R_bc
        err = g.rotation_angle(np.swapaxes(truth, -1, -2) @ g.so3_exp(phi))
        worst = max(worst, float(err.max()))
    assert n_windows * k / 200.0 > 83.0
    print(f"AGE worst attitude error over {n_windows * k / 200.0:.1f} s: {worst:.3e} rad")
    assert worst < 1e-8, worst
    final = g.rotation_angle(integ.attitude.T @ (R_wb[n_windows * k] @ R_bc))
    assert final < 1e-8


def test_age_phi_is_log_of_attitude_per_sample():
    rng = np.random.default_rng(0)
    gyro = rng.normal(size=(11, 3))
    t = np.linspace(0, 0.1, 11)
    out = integrate_attitude(np.eye(3), gyro, t)
    assert out.phi.shape == (11, 3)
    np.testing.assert_allclose(out.phi[0], 0.0, atol=1e-15)
    expect = np.eye(3)
    for j in range(10):
        expect = expect @ g.so3_exp(gyro[j] * (t[j + 1] - t[j]))
    np.testing.assert_allclose(g.so3_exp(out.phi[-1]), expect, atol=1e-12)
    np.testing.assert_allclose(out.R_end, expect, atol=1e-12)


def test_integrator_peek_does_not_advance():
    integ = AttitudeIntegrator()
    w = np.column_stack([np.linspace(0, 0.1, 11), np.ones((11, 3)), np.zeros((11, 3))])
    a = integ.peek(w).phi
    np.testing.assert_array_equal(integ.attitude, np.eye(3))
    np.testing.assert_array_equal(integ.step(w), a)
    assert not np.allclose(integ.attitude, np.eye(3))


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 60),
    k=st.integers(1, 20),
)
def test_resampling_is_exact_for_linear_signals(seed, n, k):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 1.0, size=n))
    t[0], t[-1] = 0.0, 1.0
    t = np.unique(t)
    if t.size < 2:
        return
    slope, offset = rng.normal(size=(2, 6))
    imu = np.column_stack([t, offset + slope * t[:, None]])
    t0, t1 = sorted(rng.uniform(0.0, 1.0, size=2))
    if t1 - t0 < 1e-6:
        return
    out = resample_imu(imu, t0, t1, k + 1)
    grid = np.linspace(t0, t1, k + 1)
    np.testing.assert_allclose(out[:, 0], grid)
    np.testing.assert_allclose(out[:, 1:], offset + slope * grid[:, None], atol=1e-12)


def test_resample_window_rule_shares_end_sample():
    t = np.arange(0, 21) * 0.01  # 100 Hz, frames at 0, 0.1, 0.2
    imu = np.column_stack([t, np.arange(21)[:, None] * np.ones((1, 6))])
    a = resample_imu(imu, 0.0, 0.1, 11)
    b = resample_imu(imu, 0.1, 0.2, 11)
    np.testing.assert_allclose(a[:, 1], np.arange(0, 11))
    np.testing.assert_allclose(b[:, 1], np.arange(10, 21))
    np.testing.assert_array_equal(a[-1], b[0])


def test_resample_rejects_bad_windows():
    t = np.linspace(0.0, 0.1, 11)
    good = np.column_stack([t, np.zeros((11, 6))])
    with pytest.raises(TimestampError, match="strictly increasing"):
        bad = good.copy()
        bad[5, 0] = bad[4, 0]
        resample_imu(bad, 0.0, 0.1, 11)
    with pytest.raises(TimestampError):
        bad = good.copy()
        bad[[3, 4], 0] = bad[[4, 3], 0]
        resample_imu(bad, 0.0, 0.1, 11)
    with pytest.raises(ImuWindowError, match="at least 2"):
        resample_imu(good[:1], 0.0, 0.1, 11)
    with pytest.raises(ImuWindowError, match="covers"):
        resample_imu(good[:6], 0.0, 0.1, 11)
    with pytest.raises(NonFiniteInputError, match="row 2"):
        bad = good.copy()
        bad[2, 4] = np.nan
        resample_imu(bad, 0.0, 0.1, 11)
    with pytest.raises(InputError, match=r"\(n, 7\)"):
        resample_imu(good[:, :6], 0.0, 0.1, 11)
    with pytest.raises(TimestampError, match="t_start < t_end"):
        resample_imu(good, 0.1, 0.0, 11)
    with pytest.raises(InputError, match="dtype"):
        validate_imu(good.astype(str))


@settings(max_examples=100, deadline=None)
@given(roll=st.floats(-1.4, 1.4), pitch=st.floats(-1.4, 1.4), yaw=st.floats(-3.1, 3.1))
def test_gravity_alignment_recovers_roll_and_pitch(roll, pitch, yaw):
    R_wb = g.euler_zyx_to_matrix(np.array([roll, pitch, yaw]))
    f_b = R_wb.T @ np.array([0.0, 0.0, GRAVITY_M_S2])  # at rest: specific force points up
    R = gravity_alignment(np.tile(f_b, (20, 1)))
    np.testing.assert_allclose(R @ f_b, [0.0, 0.0, GRAVITY_M_S2], atol=1e-9)
    np.testing.assert_allclose(g.matrix_to_euler_zyx(R)[:2], [roll, pitch], atol=1e-9)
    assert abs(g.matrix_to_euler_zyx(R)[2]) < 1e-12


def test_gravity_alignment_rejects_free_fall_and_nan():
    with pytest.raises(InputError, match="far below gravity"):
        gravity_alignment(np.array([0.0, 0.1, 0.2]))
    with pytest.raises(InputError):
        gravity_alignment(np.array([0.0, np.nan, 9.8]))
