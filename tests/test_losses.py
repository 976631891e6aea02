"""Pose and trajectory-accumulation losses: zero at the ground truth, closed-form values, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dbvio_runtime import geometry as g
from dbvio_runtime.errors import InputError
from dbvio_train.losses import ACC_EPS_M, ACC_EPS_RAD, DBVIOLoss, accumulate_window, accumulation_losses, pose_loss


def _random_rel(batch=3, steps=5, seed=0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    rel = torch.randn(batch, steps, 6, generator=gen, dtype=torch.float64)
    rel[..., :3] *= 0.3
    return rel


def test_zero_at_ground_truth():
    gt = _random_rel()
    total, parts = DBVIOLoss()(gt.clone(), gt)
    assert total.item() == pytest.approx(0.0, abs=1e-24)
    assert set(parts) == {"pose", "acc_t", "acc_r", "total"}
    assert all(v.item() == pytest.approx(0.0, abs=1e-24) for v in parts.values())


def test_accumulation_matches_numpy_pose_chaining():
    rel = _random_rel(batch=2, steps=4, seed=1)
    p, q = accumulate_window(rel)
    for b in range(2):
        T = g.accumulate_poses(g.se3_exp_rt(rel[b].numpy()))[1:]
        np.testing.assert_allclose(p[b].numpy(), T[:, :3, 3], atol=1e-12)
        q_np = g.matrix_to_quat_wxyz(T[:, :3, :3])
        sign = np.sign(np.sum(q_np * q[b].numpy(), -1, keepdims=True))
        np.testing.assert_allclose(q[b].numpy() * sign, q_np, atol=1e-12)


def test_three_step_example_by_hand():
    """Two 3-step windows with closed-form errors.

    Window 0: ground truth turns by a about z and drives 1 m along x each step; the prediction
    has the right rotation and 1 + e m per step, so the position error after t steps is
    e * sum_{j<t} (cos ja, sin ja, 0) and the orientation error is 0.
    Window 1: no translation; ground truth turns by a, the prediction by b each step, so
    |q^_t - q*_t|^2 = 2 - 2 cos(t (b - a) / 2) and the positions agree (both 0).
    """
    a, b, e, alpha, lam1, lam2 = 0.1, 0.13, 0.2, 100.0, 0.2, 16.0
    gt = torch.zeros(2, 3, 6, dtype=torch.float64)
    gt[0, :, 2], gt[0, :, 3] = a, 1.0
    gt[1, :, 2] = a
    pred = gt.clone()
    pred[0, :, 3] = 1.0 + e
    pred[1, :, 2] = b

    pos_err = 0.0
    for t in range(1, 4):
        cx = sum(math.cos(j * a) for j in range(t))
        cy = sum(math.sin(j * a) for j in range(t))
        pos_err += e**2 * (cx**2 + cy**2)
    acc_t = 0.5 * (pos_err / (3.0 + ACC_EPS_M) + 0.0 / (0.0 + ACC_EPS_M))
    rot_err = sum(2.0 - 2.0 * math.cos(t * (b - a) / 2.0) for t in range(1, 4))
    acc_r = 0.5 * (0.0 / (3 * a + ACC_EPS_RAD) + rot_err / (3 * a + ACC_EPS_RAD))
    pose = (3 * e**2 + 3 * alpha * (b - a) ** 2) / 6.0

    got_t, got_r = accumulation_losses(pred, gt)
    assert got_t.item() == pytest.approx(acc_t, rel=1e-12)
    assert got_r.item() == pytest.approx(acc_r, rel=1e-12)
    assert pose_loss(pred, gt, alpha).item() == pytest.approx(pose, rel=1e-12)
    total, parts = DBVIOLoss(alpha, lam1, lam2)(pred, gt)
    assert total.item() == pytest.approx(pose + lam1 * acc_t + lam2 * acc_r, rel=1e-12)
    assert parts["acc_r"].item() == pytest.approx(acc_r, rel=1e-12)


def test_quaternion_sign_ambiguity_is_ignored():
    """Rotations by pi - d and -(pi - d) about z differ by 2d; their quaternions by a sign flip."""
    d = 1e-3
    gt = torch.zeros(1, 1, 6, dtype=torch.float64)
    pred = gt.clone()
    gt[0, 0, 2] = -(math.pi - d)
    pred[0, 0, 2] = math.pi - d
    _, acc_r = accumulation_losses(pred, gt)
    expected = 4.0 * math.sin(d / 2.0) ** 2 / (math.pi - d + ACC_EPS_RAD)  # |q^ + q*|^2, not ~4
    assert acc_r.item() == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_finite_for_zero_motion(dtype):
    gt = torch.zeros(2, 4, 6, dtype=dtype)
    for pred0 in (torch.zeros(2, 4, 6, dtype=dtype), 1e-3 * torch.randn(2, 4, 6, dtype=dtype)):
        pred = pred0.clone().requires_grad_()
        total, _ = DBVIOLoss()(pred, gt)
        total.backward()
        assert torch.isfinite(total) and torch.isfinite(pred.grad).all()


def test_gradient_matches_finite_differences():
    gt = _random_rel(batch=2, steps=3, seed=2)
    pred = (gt + 0.05 * _random_rel(batch=2, steps=3, seed=3)).requires_grad_()
    assert torch.autograd.gradcheck(lambda p: DBVIOLoss()(p, gt)[0], (pred,))


def test_shape_errors():
    with pytest.raises(InputError, match="same shape"):
        pose_loss(torch.zeros(2, 3, 6), torch.zeros(2, 4, 6))
    with pytest.raises(InputError, match=r"\(B, L-1, 6\)"):
        accumulation_losses(torch.zeros(3, 6), torch.zeros(3, 6))
