"""DB-VIO training losses (paper, "Loss Function"): per-step pose loss + trajectory accumulation.

Poses are ``(..., 6) = [rotvec phi (rad), trans varphi (m)]`` relative poses, frame t+1 in
camera frame t.  The accumulation losses chain a window's relative poses from its start
(identity), in torch so they backpropagate:

    p_t = p_{t-1} + R_{t-1} varphi_t,   R_t = R_{t-1} exp(phi_t),   q_t = q_{t-1} * q(phi_t)  (wxyz)

    L_acc^t = sum_t |p^_t - p*_t|^2 / (sum_t |varphi*_t| + eps_m)
    L_acc^r = sum_t min(|q^_t - q*_t|^2, |q^_t + q*_t|^2) / (sum_t |phi*_t| + eps_rad)

per window, then the mean over the batch.  The ``min`` over +-q* removes the quaternion
sign ambiguity; the normalisers (path and rotation length) are ground truth and carry no
gradient; ``eps`` keeps static windows finite.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dbvio_runtime.errors import InputError

from .geometry_torch import quat_wxyz_multiply, rotvec_to_quat_wxyz, so3_exp

#: default guard of the path-length normaliser (m) and of the rotation-length one (rad)
ACC_EPS_M = 1e-3
ACC_EPS_RAD = 1e-3


def _check_pair(pred: Tensor, gt: Tensor, name: str, ndim: int | None = None) -> None:
    if pred.shape != gt.shape or pred.shape[-1] != 6:
        raise InputError(f"{name}: pred and gt must have the same shape (..., 6), got {tuple(pred.shape)} "
                         f"and {tuple(gt.shape)}")
    if ndim is not None and pred.ndim != ndim:
        raise InputError(f"{name}: expected (B, L-1, 6), got {tuple(pred.shape)}")


def pose_loss(pred: Tensor, gt: Tensor, alpha: float = 100.0) -> Tensor:
    """``mean_t(alpha |phi - phi*|^2 + |varphi - varphi*|^2)`` over all steps and windows."""
    _check_pair(pred, gt, "pose_loss")
    d = pred - gt
    return (alpha * (d[..., :3] ** 2).sum(-1) + (d[..., 3:] ** 2).sum(-1)).mean()


def accumulate_window(rel: Tensor) -> tuple[Tensor, Tensor]:
    """Chain relative poses ``(B, N, 6)`` from identity -> positions ``(B, N, 3)``, quats wxyz ``(B, N, 4)``.

    Entry t is the pose after ``t + 1`` steps (the start pose, identity, is left out).
    """
    rot_step = so3_exp(rel[..., :3])  # (B, N, 3, 3)
    q_step = rotvec_to_quat_wxyz(rel[..., :3])
    b, n = rel.shape[0], rel.shape[1]
    R = torch.eye(3, dtype=rel.dtype, device=rel.device).expand(b, 3, 3)
    p = rel.new_zeros(b, 3)
    q = rel.new_tensor([1.0, 0.0, 0.0, 0.0]).expand(b, 4)
    ps, qs = [], []
    for t in range(n):
        p = p + (R @ rel[:, t, 3:, None])[..., 0]
        R = R @ rot_step[:, t]
        q = quat_wxyz_multiply(q, q_step[:, t])
        ps.append(p)
        qs.append(q)
    return torch.stack(ps, 1), torch.stack(qs, 1)


def accumulation_losses(
    pred: Tensor, gt: Tensor, eps_m: float = ACC_EPS_M, eps_rad: float = ACC_EPS_RAD
) -> tuple[Tensor, Tensor]:
    """``(L_acc_t, L_acc_r)`` for windows ``pred, gt (B, L-1, 6)``; see the module docstring."""
    _check_pair(pred, gt, "accumulation_losses", ndim=3)
    p_hat, q_hat = accumulate_window(pred)
    p_gt, q_gt = accumulate_window(gt)
    err_t = ((p_hat - p_gt) ** 2).sum(-1).sum(-1)  # (B,)
    dq_minus = ((q_hat - q_gt) ** 2).sum(-1)
    dq_plus = ((q_hat + q_gt) ** 2).sum(-1)
    err_r = torch.minimum(dq_minus, dq_plus).sum(-1)
    g = gt.detach()
    path_m = torch.linalg.vector_norm(g[..., 3:], dim=-1).sum(-1)
    angle_rad = torch.linalg.vector_norm(g[..., :3], dim=-1).sum(-1)
    return (err_t / (path_m + eps_m)).mean(), (err_r / (angle_rad + eps_rad)).mean()


def gaussian_nll(pred: Tensor, logvar: Tensor, gt: Tensor) -> Tensor:
    """Gaussian negative log-likelihood of ``gt`` under ``N(pred, diag(exp(logvar)))``, up to a constant:
    ``mean_t sum_i 0.5 (logvar_i + (gt_i - pred_i)^2 exp(-logvar_i))``.

    Trains the uncertainty heads (``ModelConfig.predict_uncertainty``) beside :class:`DBVIOLoss`.
    ``pred`` is detached: the NLL learns the spread of the errors the paper's loss leaves and
    never trades pose accuracy for a likelihood (a large variance would otherwise damp the
    pose gradient of hard steps).  Computed in float32.
    """
    _check_pair(pred, gt, "gaussian_nll")
    if logvar.shape != pred.shape:
        raise InputError(f"gaussian_nll: logvar shape {tuple(logvar.shape)} differs from pred {tuple(pred.shape)}")
    lv = logvar.float()
    err2 = (gt.float() - pred.detach().float()) ** 2
    return (0.5 * (lv + err2 * torch.exp(-lv))).sum(-1).mean()


class DBVIOLoss(nn.Module):
    """``L = L_pose + lambda1 L_acc^t + lambda2 L_acc^r`` (paper: alpha 100, lambda1 0.2, lambda2 16).

    ``forward(pred, gt) -> (total, parts)`` with ``parts`` = detached ``pose``, ``acc_t``,
    ``acc_r`` and ``total`` for logging.
    """

    def __init__(self, alpha: float = 100.0, lambda1: float = 0.2, lambda2: float = 16.0,
                 eps_m: float = ACC_EPS_M, eps_rad: float = ACC_EPS_RAD):
        super().__init__()
        self.alpha = float(alpha)
        self.lambda1 = float(lambda1)
        self.lambda2 = float(lambda2)
        self.eps_m = float(eps_m)
        self.eps_rad = float(eps_rad)

    def forward(self, pred: Tensor, gt: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        l_pose = pose_loss(pred, gt, self.alpha)
        l_t, l_r = accumulation_losses(pred, gt, self.eps_m, self.eps_rad)
        total = l_pose + self.lambda1 * l_t + self.lambda2 * l_r
        parts = {"pose": l_pose.detach(), "acc_t": l_t.detach(), "acc_r": l_r.detach(), "total": total.detach()}
        return total, parts
