"""SO(3) / SE(3) in NumPy: the one definition of dbvio's geometry.

Conventions (the same in :mod:`dbvio_train.geometry_torch`, which mirrors these names):

* rotation vectors (axis-angle, the so(3) ``log``) are ``(..., 3)``; rotations ``(..., 3, 3)``;
* quaternions are **wxyz** (Hamilton, scalar first), ``(..., 4)``; TUM files convert at the edge;
* poses are SE(3) ``(..., 4, 4)`` float64, ``T_a_b`` maps points in frame *b* into frame *a*;
* ``se3_relative(T_w_a, T_w_b) = inv(T_w_a) @ T_w_b`` is frame *b* seen from frame *a*
  (the label convention: ``delta_t = inv(T_{t-1}) @ T_t``).

Everything is vectorised over leading dimensions and stable near 0 (Taylor branches) and
near pi (axis from the symmetric part).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: below this angle (rad) the Taylor series replace sin(x)/x-style ratios
SMALL_ANGLE_RAD = 1e-4
#: within this distance of pi the axis comes from the symmetric part of R
NEAR_PI_RAD = 1e-3


def _as_float(x: ArrayLike, dtype=np.float64) -> NDArray:
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(dtype)
    return a


def hat(v: ArrayLike) -> Array:
    """``(..., 3) -> (..., 3, 3)`` skew-symmetric matrix, ``hat(a) @ b == cross(a, b)``."""
    v = _as_float(v)
    z = np.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def vee(m: ArrayLike) -> Array:
    """Inverse of :func:`hat`; antisymmetrises first, so it is safe on near-skew input."""
    m = _as_float(m)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )


def so3_exp(rotvec: ArrayLike) -> Array:
    """Rodrigues' formula, ``(..., 3) -> (..., 3, 3)``."""
    w = _as_float(rotvec)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - np.cos(safe)) / safe**2)
    k = hat(w)
    eye = np.broadcast_to(np.eye(3, dtype=w.dtype), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rot: ArrayLike) -> Array:
    """``(..., 3, 3) -> (..., 3)`` rotation vector with angle in [0, pi].

    The angle comes from ``atan2(|sin|, cos)`` (well conditioned everywhere); near 0 a
    Taylor series, near pi the axis from ``(R + R^T)/2 - cos(theta) I = (1 - cos) a a^T``.
    """
    r = _as_float(rot)
    s = vee(r)  # = sin(theta) * axis
    sin_t = np.linalg.norm(s, axis=-1)
    cos_t = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arctan2(sin_t, cos_t)

    small = theta < SMALL_ANGLE_RAD
    near_pi = (np.pi - theta) < NEAR_PI_RAD
    # generic and small-angle branch: rotvec = theta / sin(theta) * s
    safe_sin = np.where(small | near_pi, 1.0, sin_t)
    ratio = np.where(small, 1.0 + theta**2 / 6.0 + 7.0 * theta**4 / 360.0, theta / safe_sin)
    out = ratio[..., None] * s

    if np.any(near_pi):
        sym = 0.5 * (r + np.swapaxes(r, -1, -2))
        eye = np.eye(3, dtype=r.dtype)
        one_m_cos = np.maximum(1.0 - cos_t, 1e-12)
        aat = (sym - cos_t[..., None, None] * eye) / one_m_cos[..., None, None]
        diag = np.diagonal(aat, axis1=-2, axis2=-1)
        col = np.argmax(diag, axis=-1)
        axis = np.take_along_axis(aat, col[..., None, None].repeat(3, -1), axis=-2)[..., 0, :]
        axis = axis / np.sqrt(np.maximum(np.take_along_axis(diag, col[..., None], -1), 1e-300))
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # the symmetric part fixes the axis up to sign; the skew part (sin > 0) picks it
        sign = np.where(np.sum(axis * s, axis=-1) < 0.0, -1.0, 1.0)
        pi_branch = (sign * theta)[..., None] * axis
        out = np.where(near_pi[..., None], pi_branch, out)
    return out


def quat_wxyz_to_matrix(q: ArrayLike) -> Array:
    """Unit quaternion (w, x, y, z) to rotation matrix; normalises its input."""
    q = _as_float(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_wxyz(rot: ArrayLike) -> Array:
    """Rotation matrix to unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = _as_float(rot)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack(
        [
            np.stack([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
            np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
            np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    pick = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cands, pick[..., None, None].repeat(4, -1), axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_wxyz_multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product ``a * b`` (rotation ``a`` after ``b``)."""
    a, b = _as_float(a), _as_float(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_wxyz_to_xyzw(q: ArrayLike) -> Array:
    """wxyz (dbvio, EuRoC) to xyzw (TUM files, scipy)."""
    q = _as_float(q)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def quat_xyzw_to_wxyz(q: ArrayLike) -> Array:
    """xyzw (TUM files, scipy) to wxyz (dbvio, EuRoC)."""
    q = _as_float(q)
    return np.concatenate([q[..., 3:], q[..., :3]], -1)


def se3_from_rt(rot: ArrayLike, trans: ArrayLike) -> Array:
    """Assemble ``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``t (..., 3)``."""
    rot, trans = _as_float(rot), _as_float(trans)
    shape = np.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
    out = np.zeros(shape + (4, 4), dtype=np.result_type(rot, trans))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def se3_inverse(T: ArrayLike) -> Array:
    """Closed-form inverse ``(R^T, -R^T t)``."""
    T = _as_float(T)
    rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return se3_from_rt(rt, -np.einsum("...ij,...j->...i", rt, T[..., :3, 3]))


def se3_compose(T_a_b: ArrayLike, T_b_c: ArrayLike) -> Array:
    """``T_a_c = T_a_b @ T_b_c``."""
    return _as_float(T_a_b) @ _as_float(T_b_c)


def se3_relative(T_w_a: ArrayLike, T_w_b: ArrayLike) -> Array:
    """Pose of *b* in frame *a*: ``inv(T_w_a) @ T_w_b``."""
    return se3_inverse(T_w_a) @ _as_float(T_w_b)


def se3_exp_rt(rotvec_trans: ArrayLike) -> Array:
    """``[rotvec(3), trans(3)] -> (..., 4, 4)``: rotation by so(3) exp, translation as is.

    This is the paper's pose parametrisation (phi, varphi) -- not the SE(3) exponential
    with its left Jacobian -- and the inverse of :func:`se3_to_rotvec_trans`.
    """
    v = _as_float(rotvec_trans)
    return se3_from_rt(so3_exp(v[..., :3]), v[..., 3:6])


def se3_to_rotvec_trans(T: ArrayLike) -> Array:
    """``(..., 4, 4) -> [rotvec(3), trans(3)]``, the relative-pose label format."""
    T = _as_float(T)
    return np.concatenate([so3_log(T[..., :3, :3]), T[..., :3, 3]], -1)


def accumulate_poses(deltas: ArrayLike, T_w_0: ArrayLike | None = None) -> Array:
    """Chain relative poses ``(N, 4, 4)`` into ``(N + 1, 4, 4)`` absolute poses from ``T_w_0``."""
    deltas = _as_float(deltas)
    out = np.empty((deltas.shape[0] + 1, 4, 4))
    out[0] = np.eye(4) if T_w_0 is None else _as_float(T_w_0)
    for i, d in enumerate(deltas):
        out[i + 1] = out[i] @ d
    return out


def _axis_rot(angle: Array, axis: int) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_zyx_to_matrix(rpy: ArrayLike) -> Array:
    """``[roll, pitch, yaw]`` (rad) to ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    rpy = _as_float(rpy)
    return _axis_rot(rpy[..., 2], 2) @ _axis_rot(rpy[..., 1], 1) @ _axis_rot(rpy[..., 0], 0)


def matrix_to_euler_zyx(rot: ArrayLike) -> Array:
    """Inverse of :func:`euler_zyx_to_matrix`: ``[roll, pitch, yaw]`` with pitch in [-pi/2, pi/2]."""
    r = _as_float(rot)
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def rotation_angle(rot: ArrayLike) -> Array:
    """Angle (rad, in [0, pi]) of a rotation matrix, well conditioned near 0 and pi."""
    return np.linalg.norm(so3_log(rot), axis=-1)
