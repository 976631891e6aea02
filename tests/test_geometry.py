"""NumPy geometry: round trips, the edges near 0 and pi, and agreement with scipy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from dbvio_runtime import geometry as g

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
unit_vectors = arrays(np.float64, 3, elements=finite).filter(lambda v: np.linalg.norm(v) > 1e-3).map(
    lambda v: v / np.linalg.norm(v)
)
# angles across the whole range, with the two hard edges sampled densely
angles = st.one_of(
    st.floats(0.0, np.pi),
    st.floats(0.0, 1e-8),
    st.floats(np.pi - 1e-6, np.pi),
)


def _is_rotation(R: np.ndarray, tol: float = 1e-9) -> bool:
    return np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol


@settings(max_examples=300, deadline=None)
@given(axis=unit_vectors, angle=angles)
def test_exp_log_round_trip_including_near_zero_and_pi(axis, angle):
    R = g.so3_exp(axis * angle)
    assert _is_rotation(R)
    R2 = g.so3_exp(g.so3_log(R))
    np.testing.assert_allclose(R2, R, atol=1e-9)
    w = g.so3_log(R)
    assert np.linalg.norm(w) <= np.pi + 1e-12
    if angle < np.pi - 1e-6:  # away from the sign ambiguity at exactly pi the vector itself round-trips
        np.testing.assert_allclose(w, axis * angle, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(axis=unit_vectors, angle=angles)
def test_log_exp_agree_with_scipy(axis, angle):
    rv = axis * angle
    np.testing.assert_allclose(g.so3_exp(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    R = Rotation.from_rotvec(rv).as_matrix()
    ours, ref = g.so3_log(R), Rotation.from_matrix(R).as_rotvec()
    if angle > np.pi - 1e-6:  # at pi, +axis and -axis are the same rotation
        np.testing.assert_allclose(g.so3_exp(ours), g.so3_exp(ref), atol=1e-9)
    else:
        np.testing.assert_allclose(ours, ref, atol=1e-9)


def test_vectorised_over_batches_matches_loop():
    rng = np.random.default_rng(0)
    rv = rng.normal(size=(4, 5, 3)) * 1.5
    R = g.so3_exp(rv)
    assert R.shape == (4, 5, 3, 3)
    for i in range(4):
        for j in range(5):
            np.testing.assert_allclose(R[i, j], g.so3_exp(rv[i, j]), atol=1e-14)
    np.testing.assert_allclose(g.so3_exp(g.so3_log(R)), R, atol=1e-10)


def test_hat_vee_and_cross_product():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", g.hat(a), b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(g.vee(g.hat(a)), a, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(q=arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-2))
def test_quaternion_round_trip_and_scipy_order(q):
    q = q / np.linalg.norm(q)
    R = g.quat_wxyz_to_matrix(q)
    assert _is_rotation(R)
    np.testing.assert_allclose(R, Rotation.from_quat(g.quat_wxyz_to_xyzw(q)).as_matrix(), atol=1e-12)
    q2 = g.matrix_to_quat_wxyz(R)
    assert q2[0] >= 0
    # q and -q are the same rotation; with w = 0 either may come back
    assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9
    np.testing.assert_allclose(g.quat_xyzw_to_wxyz(g.quat_wxyz_to_xyzw(q)), q)


def test_quaternion_product_is_matrix_product():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(2, 20, 4))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    np.testing.assert_allclose(
        g.quat_wxyz_to_matrix(g.quat_wxyz_multiply(a, b)), g.quat_wxyz_to_matrix(a) @ g.quat_wxyz_to_matrix(b), atol=1e-12
    )


def _random_poses(rng, n):
    return g.se3_from_rt(g.so3_exp(rng.normal(size=(n, 3))), rng.normal(size=(n, 3)) * 10)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_se3_inverse_compose_identities(seed):
    rng = np.random.default_rng(seed)
    A, B, C = _random_poses(rng, 3)
    np.testing.assert_allclose(g.se3_compose(A, g.se3_inverse(A)), np.eye(4), atol=1e-10)
    np.testing.assert_allclose(g.se3_inverse(g.se3_inverse(A)), A, atol=1e-12)
    np.testing.assert_allclose(g.se3_compose(g.se3_compose(A, B), C), g.se3_compose(A, g.se3_compose(B, C)), atol=1e-9)
    np.testing.assert_allclose(g.se3_inverse(A @ B), g.se3_inverse(B) @ g.se3_inverse(A), atol=1e-10)
    np.testing.assert_allclose(A @ g.se3_relative(A, B), B, atol=1e-9)
    np.testing.assert_allclose(g.se3_exp_rt(g.se3_to_rotvec_trans(A)), A, atol=1e-10)


def test_accumulate_poses_reproduces_absolute_trajectory():
    rng = np.random.default_rng(3)
    T = _random_poses(rng, 6)
    deltas = g.se3_relative(T[:-1], T[1:])
    np.testing.assert_allclose(g.accumulate_poses(deltas, T[0]), T, atol=1e-9)


def test_euler_zyx_matches_scipy_and_round_trips():
    rng = np.random.default_rng(4)
    rpy = rng.uniform([-np.pi, -np.pi / 2 + 1e-3, -np.pi], [np.pi, np.pi / 2 - 1e-3, np.pi], size=(50, 3))
    R = g.euler_zyx_to_matrix(rpy)
    ref = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_matrix()  # intrinsic yaw-pitch-roll
    np.testing.assert_allclose(R, ref, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_euler_zyx(R), rpy, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 1e-3, 1.0, np.pi - 1e-4, np.pi])
def test_rotation_angle(angle):
    R = g.so3_exp(np.array([0.0, 0.6, 0.8]) * angle)
    assert abs(g.rotation_angle(R) - angle) < 1e-9
