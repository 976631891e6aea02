"""Consistency of the predicted uncertainty: per-step NEES against ground truth, and its calibration.

The protocol (the demo runs it): the exported model's variances are calibrated by one
global factor per block (rotation, translation) found on **training** sequences
(:func:`calibrate_on_sequences` -> :func:`dbvio_export.uncertainty.set_variance_scale`), then judged
on held-out ones: the average NEES per step of each 3-dof block should lie within
:data:`NEES_TARGET` (0.5 x to 2 x its 3 degrees of freedom).  The NEES and scale definitions are
the runtime's (:mod:`dbvio_runtime.uncertainty`); errors are ``label - output`` in the network's
own ``[rotvec, trans]`` space (frame t in camera frame t-1), where the variances live.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence as TypingSequence

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import se3_relative, se3_to_rotvec_trans
from dbvio_runtime.uncertainty import calibration_scale, nees

#: the accepted range of the average NEES per step of one 3-dof block
NEES_TARGET = (1.5, 6.0)


def step_errors(T_world_cam_gt: NDArray[np.float64], outputs: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N-1, 6)`` errors ``label - output`` of the steps of a run over ``N`` ground-truth poses."""
    labels = se3_to_rotvec_trans(se3_relative(T_world_cam_gt[:-1], T_world_cam_gt[1:]))
    out = np.asarray(outputs, dtype=np.float64)
    if out.shape != labels.shape:
        raise InputError(f"outputs {out.shape} do not match the {labels.shape[0]} ground-truth steps")
    return labels - out


def summary(err: NDArray[np.float64], var: NDArray[np.float64]) -> dict[str, Any]:
    """Average (and median) NEES per step of each block, the steps, and whether each average is in target."""
    n_r, n_t = nees(err, var)
    lo, hi = NEES_TARGET
    return {"nees_rot": float(n_r.mean()), "nees_trans": float(n_t.mean()),
            "nees_rot_median": float(np.median(n_r)), "nees_trans_median": float(np.median(n_t)),
            "steps": int(len(n_r)), "target": [lo, hi],
            "in_target": bool(lo <= n_r.mean() <= hi and lo <= n_t.mean() <= hi)}


def run_in_process(model_dir: str | Path, sequence: Any, threads: int | None = 1) -> tuple[NDArray, NDArray]:
    """``(outputs (N-1, 6), variances (N-1, 6))`` of the runtime streaming a training-side ``Sequence``.

    The IMU is cut into the blocks a driver would deliver (the samples up to the first one at or
    after each frame time), the AGE start is the sequence's gravity alignment, depth its own.
    """
    from dbvio_runtime import Odometer, OdometerOptions

    # the network's own outputs and variances: a zero-velocity step replaces both (zero motion, zero variance)
    odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=threads, zero_velocity=False))
    if not odo.manifest.logvar_outputs:
        raise InputError(f"{model_dir}: the model has no uncertainty heads")
    imu, times = sequence.imu, sequence.times_s
    start, outs, var = 0, [], []
    odo.reset(R_world_cam0=sequence.initial_attitude)
    for i, t in enumerate(times):
        end = int(np.searchsorted(imu[:, 0], t, side="left")) + 1
        depth = sequence.load_depth(i) if odo.manifest.depth_required else None
        r = odo.step(sequence.load_rgb(i), imu[start:end], timestamp=float(t), depth=depth)
        start = end
        if i:
            outs.append(np.concatenate([r.rotvec, r.trans]))
            var.append(np.diag(r.covariance))
    return np.array(outs), np.array(var)


def calibrate_on_sequences(model_dir: str | Path, sequences: TypingSequence[Any]) -> dict[str, Any]:
    """The global ``(rot, trans)`` variance factors that bring the average NEES on ``sequences`` to 3.

    The model folder's current scale is divided out first, so calling it twice gives the same
    answer.  Returns ``{"rot", "trans", "steps", "sequences", "nees_before": {...}}``.
    """
    from dbvio_runtime.manifest import Manifest

    old = np.repeat(np.asarray(Manifest.load(model_dir, verify=False).variance_scale), 3)
    errs, vars_ = [], []
    for seq in sequences:
        out, var = run_in_process(model_dir, seq)
        errs.append(step_errors(seq.T_world_cam, out))
        vars_.append(var / old)
    err, var = np.concatenate(errs), np.concatenate(vars_)
    s_r, s_t = calibration_scale(err, var)
    return {"rot": s_r, "trans": s_t, "steps": int(len(err)), "sequences": [getattr(s, "name", "?") for s in sequences],
            "nees_before": summary(err, var), "method": "average NEES per step / 3 on training sequences (runtime)"}
