"""Per-step covariances from the uncertainty heads and their first-order propagation to the pose.

Models exported with ``ModelConfig.predict_uncertainty`` have branch graphs that also output the
log-variance of each pose output (the manifest's ``uncertainty.logvar_outputs``).  One
definition serves the runtime, the training side's evaluation and the demo (NumPy only).

Conventions
-----------
* **Step covariance** ``C`` (6x6): of the network outputs ``[rotvec (rad), trans (m)]`` of frame t
  in camera frame t-1, rotation first; diagonal ``exp(logvar) * variance_scale`` (the manifest's
  calibrated ``(rot, trans)`` factors).  This is ``StepResult.covariance``.
* **Pose covariance** ``P`` (6x6): of the right perturbation ``xi = [omega, v]`` (rotation first) of
  the accumulated pose, ``T_true = T_est Exp(xi)``, i.e. expressed in the *current* camera frame
  (the convention of ROS' ``PoseWithCovariance`` with the blocks swapped: rotation first here).
  With ``T_t = T_{t-1} delta_t`` and ``delta_true = delta Exp(xi_d)``, to first order
  ``xi_t = Ad(delta^-1) xi_{t-1} + xi_d``, so ``P_t = Ad(delta^-1) P_{t-1} Ad(delta^-1)^T + C_xi``,
  where ``C_xi = J C J^T`` maps the output covariance into ``xi_d``:
  ``J = blockdiag(Jr(rotvec), R^T)`` (``exp(r + e) = exp(r) exp(Jr(r) e)``; ``t + e_t = t + R v``).
  The first frame of a stream is the origin by definition (``P_0 = 0``); steps are treated as
  independent (the LSTM's errors are correlated in time, which makes P optimistic over long
  horizons -- use it for fusion weights, not as a guarantee).
* **NEES** of a step: ``e^T C^-1 e`` per 3-dof block with ``e = label - output``; a consistent
  estimator averages 3 per block.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .geometry import hat, so3_exp

__all__ = ["calibration_scale", "nees", "position_covariance_world", "propagate_pose_covariance",
           "se3_adjoint", "so3_right_jacobian", "step_covariance", "step_variances"]


def step_variances(logvar: ArrayLike, variance_scale: tuple[float, float] = (1.0, 1.0)) -> NDArray[np.float64]:
    """``(..., 6)`` log-variances -> variances ``exp(logvar) * [s_rot]*3 + [s_trans]*3`` (float64)."""
    lv = np.asarray(logvar, dtype=np.float64)
    if lv.shape[-1:] != (6,):
        raise ValueError(f"logvar: expected (..., 6), got {lv.shape}")
    s_r, s_t = (float(v) for v in variance_scale)
    return np.exp(lv) * np.array([s_r, s_r, s_r, s_t, s_t, s_t])


def step_covariance(logvar: ArrayLike, variance_scale: tuple[float, float] = (1.0, 1.0)) -> NDArray[np.float64]:
    """The 6x6 diagonal step covariance of ``[rotvec, trans]`` (module docstring)."""
    return np.diag(step_variances(np.reshape(logvar, 6), variance_scale))


def _hat3(x: float, y: float, z: float) -> NDArray[np.float64]:
    """One 3x3 skew matrix from three floats (the per-step path: ``geometry.hat`` is the batched one)."""
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_right_jacobian(rotvec: ArrayLike) -> NDArray[np.float64]:
    """``Jr(r)`` with ``exp(r + e) ~= exp(r) exp(Jr(r) e)`` (series near 0)."""
    x, y, z = (float(v) for v in np.asarray(rotvec, dtype=np.float64).reshape(3))
    th = math.sqrt(x * x + y * y + z * z)
    K = _hat3(x, y, z)
    if th < 1e-5:
        a, b = 0.5, 1.0 / 6.0
    else:
        a, b = (1.0 - math.cos(th)) / th**2, (th - math.sin(th)) / th**3
    out = b * (K @ K) - a * K
    out[0, 0] += 1.0
    out[1, 1] += 1.0
    out[2, 2] += 1.0
    return out


def se3_adjoint(T: ArrayLike) -> NDArray[np.float64]:
    """Adjoint of a 4x4 rigid transform for rotation-first twists ``[omega, v]``: ``[[R, 0], [p^ R, R]]``."""
    T = np.asarray(T, dtype=np.float64)
    R, p = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = hat(p) @ R
    return A


def propagate_pose_covariance(P_prev: ArrayLike, rotvec: ArrayLike, trans: ArrayLike, step_cov: ArrayLike,
                              R: ArrayLike | None = None) -> NDArray[np.float64]:
    """``P_t`` from ``P_{t-1}``, the step's outputs and their covariance (module docstring); symmetric.

    ``R``: ``exp(rotvec)`` when the caller has it already (the odometer's delta), else computed.
    ``Ad(delta^-1) = [[R^T, 0], [-R^T t^, R^T]]`` is built directly (no 4x4 inverse).
    """
    r = np.asarray(rotvec, dtype=np.float64).reshape(3)
    t = np.asarray(trans, dtype=np.float64).reshape(3)
    Rt = (so3_exp(r) if R is None else np.asarray(R, dtype=np.float64)).T
    A = np.zeros((6, 6))
    A[:3, :3] = Rt
    A[3:, 3:] = Rt
    A[3:, :3] = -Rt @ _hat3(t[0], t[1], t[2])
    J = np.zeros((6, 6))
    J[:3, :3] = so3_right_jacobian(r)
    J[3:, 3:] = Rt
    C = np.asarray(step_cov, dtype=np.float64)
    P = A @ np.asarray(P_prev, dtype=np.float64) @ A.T + J @ C @ J.T
    return 0.5 * (P + P.T)


def position_covariance_world(pose: ArrayLike, P: ArrayLike) -> NDArray[np.float64]:
    """3x3 covariance of the camera position in the world frame (``p = p_est + R v``): ``R P_vv R^T``."""
    R = np.asarray(pose, dtype=np.float64)[:3, :3]
    C = R @ np.asarray(P, dtype=np.float64)[3:, 3:] @ R.T
    return 0.5 * (C + C.T)


def nees(err: ArrayLike, var: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-step NEES ``(rot (N,), trans (N,))`` of errors ``(N, 6)`` under diagonal variances ``(N, 6)``."""
    e, v = np.asarray(err, dtype=np.float64), np.asarray(var, dtype=np.float64)
    if e.shape != v.shape or e.shape[-1] != 6:
        raise ValueError(f"nees: err and var must both be (N, 6), got {e.shape} and {v.shape}")
    q = e**2 / v
    return q[..., :3].sum(-1), q[..., 3:].sum(-1)


def calibration_scale(err: ArrayLike, var: ArrayLike) -> tuple[float, float]:
    """The global ``(rot, trans)`` variance factors that bring the average NEES to 3 per block.

    Scaling every variance of a block by ``c`` divides its NEES by ``c``, so ``c = mean NEES / 3``.
    """
    n_r, n_t = nees(err, var)
    return float(n_r.mean() / 3.0), float(n_t.mean() / 3.0)
