"""SO(3) / SE(3) in torch: the differentiable mirror of :mod:`dbvio_runtime.geometry`.

Same names, same conventions (rotation vectors ``(..., 3)``, rotations ``(..., 3, 3)``,
quaternions **wxyz** Hamilton ``(..., 4)``, poses ``T_a_b (..., 4, 4)``), batched over
leading dimensions, on the device and dtype of the input.

Why a separate file: the losses compose poses inside the autograd graph.  Every ratio
that is 0/0 at zero rotation (``sin(x)/x``, ``x/sin(x)``) is computed with
``torch.where`` on a *safe* denominator, so the branch that is not selected never
produces an Inf/NaN gradient (``0 * inf``); the values agree with the NumPy version to
float64 round-off (see ``tests/test_geometry_torch.py``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from dbvio_runtime.geometry import NEAR_PI_RAD, SMALL_ANGLE_RAD

__all__ = [
    "hat",
    "vee",
    "so3_exp",
    "so3_log",
    "quat_wxyz_to_matrix",
    "matrix_to_quat_wxyz",
    "quat_wxyz_multiply",
    "rotvec_to_quat_wxyz",
    "se3_from_rt",
    "se3_inverse",
    "se3_compose",
    "se3_relative",
    "se3_exp_rt",
    "se3_to_rotvec_trans",
    "accumulate_poses",
]


def _t(x) -> Tensor:
    """Tensor view of ``x``; integer input becomes float64 like the NumPy side."""
    t = torch.as_tensor(x)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t


def _safe_norm(v: Tensor, dim: int = -1, keepdim: bool = False) -> Tensor:
    """Euclidean norm whose gradient is finite at 0 (used only where the value is > 0)."""
    tiny = torch.finfo(v.dtype).tiny
    return torch.sqrt(torch.clamp((v * v).sum(dim, keepdim=keepdim), min=tiny))


def hat(v: Tensor) -> Tensor:
    """``(..., 3) -> (..., 3, 3)`` skew-symmetric matrix, ``hat(a) @ b == cross(a, b)``."""
    v = _t(v)
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


def vee(m: Tensor) -> Tensor:
    """Inverse of :func:`hat`; antisymmetrises first, so it is safe on near-skew input."""
    m = _t(m)
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )


def so3_exp(rotvec: Tensor) -> Tensor:
    """Rodrigues' formula, ``(..., 3) -> (..., 3, 3)``; Taylor series below ``SMALL_ANGLE_RAD``."""
    w = _t(rotvec)
    theta2 = (w * w).sum(-1)
    small = theta2 < SMALL_ANGLE_RAD**2
    safe = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - torch.cos(safe)) / safe**2)
    k = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rot: Tensor) -> Tensor:
    """``(..., 3, 3) -> (..., 3)`` rotation vector with angle in [0, pi].

    Angle from ``atan2(|sin|, cos)``; Taylor series near 0; near pi the axis comes from the
    symmetric part, evaluated on a *substituted* input (a fixed half-turn) wherever the
    branch is not selected, so its gradient there is exactly zero instead of NaN.
    """
    r = _t(rot)
    s = vee(r)  # sin(theta) * axis
    s2 = (s * s).sum(-1)
    pos = s2 > 0
    sin_t = torch.where(pos, torch.sqrt(torch.where(pos, s2, torch.ones_like(s2))), torch.zeros_like(s2))
    cos_t = torch.clamp((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5, -1.0, 1.0)
    theta = torch.atan2(sin_t, cos_t)

    small = theta < SMALL_ANGLE_RAD
    near_pi = (math.pi - theta) < NEAR_PI_RAD
    safe_sin = torch.where(small | near_pi, torch.ones_like(sin_t), sin_t)
    ratio = torch.where(small, 1.0 + theta**2 / 6.0 + 7.0 * theta**4 / 360.0, theta / safe_sin)
    out = ratio[..., None] * s

    # near-pi branch on a well-conditioned stand-in where it is not used
    half_turn = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=r.dtype, device=r.device))
    r_pi = torch.where(near_pi[..., None, None], r, half_turn.expand(r.shape))
    cos_pi = torch.clamp((r_pi.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5, -1.0, 1.0)
    sym = 0.5 * (r_pi + r_pi.transpose(-1, -2))
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    one_m_cos = torch.clamp(1.0 - cos_pi, min=1e-12)
    aat = (sym - cos_pi[..., None, None] * eye) / one_m_cos[..., None, None]
    diag = aat.diagonal(dim1=-2, dim2=-1)
    col = torch.argmax(diag, dim=-1)
    row = torch.gather(aat, -2, col[..., None, None].expand(*col.shape, 1, 3))[..., 0, :]
    dcol = torch.gather(diag, -1, col[..., None])
    axis = row / torch.sqrt(torch.clamp(dcol, min=torch.finfo(r.dtype).tiny))
    axis = axis / _safe_norm(axis, keepdim=True)
    sign = torch.where((axis * s).sum(-1) < 0.0, -torch.ones_like(theta), torch.ones_like(theta))
    pi_branch = (sign * theta)[..., None] * axis
    return torch.where(near_pi[..., None], pi_branch, out)


def quat_wxyz_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion (w, x, y, z) to rotation matrix; normalises its input."""
    q = _t(q)
    q = q / _safe_norm(q, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_wxyz(rot: Tensor) -> Tensor:
    """Rotation matrix to unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = _t(rot)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    s = torch.stack
    cands = s(
        [
            s([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
            s([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            s([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
            s([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    pick = torch.argmax(s([tr, m00, m11, m22], -1), dim=-1)
    q = torch.gather(cands, -2, pick[..., None, None].expand(*pick.shape, 1, 4))[..., 0, :]
    q = q / _safe_norm(q, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_wxyz_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` (rotation ``a`` after ``b``), wxyz."""
    a, b = _t(a), _t(b)
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def rotvec_to_quat_wxyz(rotvec: Tensor) -> Tensor:
    """``(..., 3) -> (..., 4)`` wxyz, ``[cos(t/2), sin(t/2)/t * w]``; w >= 0 for angles <= pi.

    Differentiable at 0 (Taylor series), which the accumulation loss needs for static windows.
    """
    w = _t(rotvec)
    theta2 = (w * w).sum(-1)
    small = theta2 < SMALL_ANGLE_RAD**2
    safe = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    half_sinc = torch.where(small, 0.5 - theta2 / 48.0 + theta2**2 / 3840.0, torch.sin(0.5 * safe) / safe)
    cos_half = torch.where(small, 1.0 - theta2 / 8.0 + theta2**2 / 384.0, torch.cos(0.5 * safe))
    return torch.cat([cos_half[..., None], half_sinc[..., None] * w], -1)


def se3_from_rt(rot: Tensor, trans: Tensor) -> Tensor:
    """Assemble ``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``t (..., 3)`` (broadcast)."""
    rot, trans = _t(rot), _t(trans)
    dtype = torch.promote_types(rot.dtype, trans.dtype)
    shape = torch.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
    rot = rot.to(dtype).expand(*shape, 3, 3)
    trans = trans.to(dtype).expand(*shape, 3)
    top = torch.cat([rot, trans[..., None]], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype, device=rot.device).expand(*shape, 1, 4)
    return torch.cat([top, bottom], -2)


def se3_inverse(T: Tensor) -> Tensor:
    """Closed-form inverse ``(R^T, -R^T t)``."""
    T = _t(T)
    rt = T[..., :3, :3].transpose(-1, -2)
    return se3_from_rt(rt, -(rt @ T[..., :3, 3:4])[..., 0])


def se3_compose(T_a_b: Tensor, T_b_c: Tensor) -> Tensor:
    """``T_a_c = T_a_b @ T_b_c``."""
    return _t(T_a_b) @ _t(T_b_c)


def se3_relative(T_w_a: Tensor, T_w_b: Tensor) -> Tensor:
    """Pose of *b* in frame *a*: ``inv(T_w_a) @ T_w_b``."""
    return se3_inverse(T_w_a) @ _t(T_w_b)


def se3_exp_rt(rotvec_trans: Tensor) -> Tensor:
    """``[rotvec(3), trans(3)] -> (..., 4, 4)``: rotation by so(3) exp, translation as is.

    The paper's (phi, varphi) parametrisation, not the SE(3) exponential.
    """
    v = _t(rotvec_trans)
    return se3_from_rt(so3_exp(v[..., :3]), v[..., 3:6])


def se3_to_rotvec_trans(T: Tensor) -> Tensor:
    """``(..., 4, 4) -> [rotvec(3), trans(3)]``, the relative-pose label format."""
    T = _t(T)
    return torch.cat([so3_log(T[..., :3, :3]), T[..., :3, 3]], -1)


def accumulate_poses(deltas: Tensor, T_w_0: Tensor | None = None) -> Tensor:
    """Chain relative poses ``(..., N, 4, 4)`` into ``(..., N + 1, 4, 4)`` from ``T_w_0``.

    Batched over the leading dimensions (unlike the NumPy version, which takes ``(N, 4, 4)``).
    """
    deltas = _t(deltas)
    if T_w_0 is None:
        first = torch.eye(4, dtype=deltas.dtype, device=deltas.device).expand(*deltas.shape[:-3], 4, 4)
    else:
        first = _t(T_w_0).to(deltas.dtype).expand(*deltas.shape[:-3], 4, 4)
    out = [first]
    for i in range(deltas.shape[-3]):
        out.append(out[-1] @ deltas[..., i, :, :])
    return torch.stack(out, -3)
