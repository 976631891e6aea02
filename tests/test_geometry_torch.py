"""Torch geometry: agreement with the NumPy definition, batching, and finite gradients at the edges."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dbvio_runtime import geometry as g
from dbvio_train import geometry_torch as gt

TOL = 1e-6  # float64 agreement required by the issue; in practice it is ~1e-15


def _rotvecs(rng: np.random.Generator, n: int = 64) -> np.ndarray:
    """Random rotation vectors with the hard cases: exactly 0, tiny, and within 1e-5 of pi."""
    w = rng.normal(size=(n, 3))
    w[:8] *= 1e-7
    w[8] = 0.0
    axes = w[9:16] / np.linalg.norm(w[9:16], axis=-1, keepdims=True)
    w[9:16] = axes * (np.pi - rng.uniform(0, 1e-5, size=(7, 1)))
    big = np.linalg.norm(w, axis=-1) > np.pi
    w[big] = w[big] / np.linalg.norm(w[big], axis=-1, keepdims=True) * rng.uniform(0, np.pi, size=(big.sum(), 1))
    return w


def _np(fn, *args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the NumPy near-pi branch divides on unused rows
        return fn(*args)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(4)


def test_so3_functions_match_numpy(rng):
    w = _rotvecs(rng)
    R = g.so3_exp(w)
    np.testing.assert_allclose(gt.so3_exp(torch.from_numpy(w)).numpy(), R, atol=TOL)
    np.testing.assert_allclose(gt.so3_log(torch.from_numpy(R)).numpy(), _np(g.so3_log, R), atol=TOL)
    np.testing.assert_allclose(gt.hat(torch.from_numpy(w)).numpy(), g.hat(w), atol=TOL)
    m = rng.normal(size=(10, 3, 3))
    np.testing.assert_allclose(gt.vee(torch.from_numpy(m)).numpy(), g.vee(m), atol=TOL)


def test_quaternion_functions_match_numpy(rng):
    w = _rotvecs(rng)
    R = g.so3_exp(w)
    q = g.matrix_to_quat_wxyz(R)
    np.testing.assert_allclose(gt.matrix_to_quat_wxyz(torch.from_numpy(R)).numpy(), q, atol=TOL)
    qr = rng.normal(size=(20, 4))
    np.testing.assert_allclose(gt.quat_wxyz_to_matrix(torch.from_numpy(qr)).numpy(), g.quat_wxyz_to_matrix(qr), atol=TOL)
    a, b = rng.normal(size=(2, 20, 4))
    np.testing.assert_allclose(
        gt.quat_wxyz_multiply(torch.from_numpy(a), torch.from_numpy(b)).numpy(), g.quat_wxyz_multiply(a, b), atol=TOL
    )
    # rotvec -> quat has no NumPy twin: it must equal the matrix route up to the quaternion sign
    qt = gt.rotvec_to_quat_wxyz(torch.from_numpy(w)).numpy()
    sign = np.where(np.sum(qt * q, -1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(qt * sign, q, atol=TOL)
    np.testing.assert_allclose(np.linalg.norm(qt, axis=-1), 1.0, atol=1e-12)


def test_se3_functions_match_numpy(rng):
    w = _rotvecs(rng, 16)
    t = rng.normal(size=(16, 3))
    v = np.concatenate([w, t], -1)
    T = g.se3_exp_rt(v)
    Tt = gt.se3_exp_rt(torch.from_numpy(v))
    np.testing.assert_allclose(Tt.numpy(), T, atol=TOL)
    np.testing.assert_allclose(gt.se3_from_rt(torch.from_numpy(T[:, :3, :3]), torch.from_numpy(t)).numpy(), T, atol=TOL)
    np.testing.assert_allclose(gt.se3_inverse(Tt).numpy(), g.se3_inverse(T), atol=TOL)
    np.testing.assert_allclose(gt.se3_compose(Tt[:8], Tt[8:]).numpy(), g.se3_compose(T[:8], T[8:]), atol=TOL)
    np.testing.assert_allclose(gt.se3_relative(Tt[:8], Tt[8:]).numpy(), g.se3_relative(T[:8], T[8:]), atol=TOL)
    np.testing.assert_allclose(gt.se3_to_rotvec_trans(Tt).numpy(), _np(g.se3_to_rotvec_trans, T), atol=TOL)
    np.testing.assert_allclose(gt.accumulate_poses(Tt[:5]).numpy(), g.accumulate_poses(T[:5]), atol=TOL)


def test_leading_dims_broadcast_and_dtype_follow_input(rng):
    w = torch.from_numpy(rng.normal(size=(2, 3, 5, 3)) * 0.5).float()
    R = gt.so3_exp(w)
    assert R.shape == (2, 3, 5, 3, 3) and R.dtype == torch.float32
    assert gt.so3_log(R).shape == (2, 3, 5, 3)
    assert gt.rotvec_to_quat_wxyz(w).shape == (2, 3, 5, 4)
    T = gt.se3_from_rt(R, torch.zeros(3))  # translation broadcast over the batch
    assert T.shape == (2, 3, 5, 4, 4) and T.dtype == torch.float32
    torch.testing.assert_close(gt.so3_log(R), w, atol=1e-5, rtol=0)


@settings(max_examples=100, deadline=None)
@given(w=arrays(np.float64, 3, elements=st.floats(-3.0, 3.0)))
def test_exp_log_round_trip_property(w):
    if np.linalg.norm(w) >= np.pi - 1e-3:
        w = w / np.linalg.norm(w) * 3.0
    wt = torch.from_numpy(w)
    np.testing.assert_allclose(gt.so3_log(gt.so3_exp(wt)).numpy(), w, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gradients_finite_at_zero_rotation(dtype):
    zero = torch.zeros(4, 3, dtype=dtype, requires_grad=True)
    for fn in (gt.so3_exp, gt.rotvec_to_quat_wxyz, lambda x: gt.so3_log(gt.so3_exp(x)),
               lambda x: gt.matrix_to_quat_wxyz(gt.so3_exp(x)), lambda x: gt.se3_to_rotvec_trans(
                   gt.se3_exp_rt(torch.cat([x, x], -1)))):
        zero.grad = None
        fn(zero).sum().backward()
        assert torch.isfinite(zero.grad).all(), fn
    # log at the identity: d log(I + hat(x)) / dx = identity
    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda v: gt.so3_log(gt.so3_exp(v)), x)
    torch.testing.assert_close(jac, torch.eye(3, dtype=torch.float64))


def test_gradients_finite_near_pi_and_match_finite_differences():
    w = torch.tensor([[0.3, -0.2, 0.1], [0.0, 0.0, np.pi - 1e-4], [1e-6, 0.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    gt.so3_log(gt.so3_exp(w)).sum().backward()
    assert torch.isfinite(w.grad).all()
    assert torch.autograd.gradcheck(gt.so3_exp, (w.detach()[:1].clone().requires_grad_(),))
    assert torch.autograd.gradcheck(gt.rotvec_to_quat_wxyz, (w.detach()[:1].clone().requires_grad_(),))
    assert torch.autograd.gradcheck(lambda v: gt.so3_log(gt.so3_exp(v)), (w.detach()[:1].clone().requires_grad_(),))
