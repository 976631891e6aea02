"""Frame to frame: has an estimate learned the motion of one step, or a typical one?

t_rel over 100-800 m and ATE integrate per-step errors; they cannot tell an estimate that measures
each step's motion from one that outputs a typical step (the rotation of straight driving, a
usual speed) and lets the errors average out, which in a room bounded by its size can even score
well.  Here, pooled over several sequences:

* rotation: the RPE (1 frame) rotation error, beside predicting no rotation at all (the ground
  truth's own step rotation);
* translation: the RPE (1 frame) translation error, the estimated path over the true path, and
  the correlation of the estimated step lengths with the true ones (near 0: a typical speed, not
  a measured one), beside predicting no translation.

Step lengths come from relative poses, so nothing depends on the estimate's world frame.
``gt`` / ``est`` map sequence names to ``(N, 4, 4)`` camera-to-world poses of the same frames.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError

from .ate_rpe import error_statistics, relative_pose_error

Poses = Mapping[str, NDArray[np.float64]]


def step_lengths_m(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N, 4, 4)`` poses -> ``(N-1,)`` length (m) of each frame-to-frame relative translation."""
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    return np.linalg.norm(rel[:, :3, 3], axis=1)


def _pooled(gt: Poses, est: Poses, field: str) -> NDArray[np.float64]:
    missing = sorted(set(gt) - set(est))
    if missing:
        raise InputError(f"per-step statistics: no estimate for the sequences {missing}")
    return np.concatenate([getattr(relative_pose_error(T, est[n], delta=1), field) for n, T in gt.items()])


def rotation_per_step(gt: Poses, est: Poses) -> dict[str, float]:
    """``{"median_deg", "rmse_deg", "steps"}`` of the frame-to-frame rotation error of ``est``."""
    st = error_statistics(_pooled(gt, est, "rot_errors_deg"))
    return {"median_deg": st.median, "rmse_deg": st.rmse, "steps": st.num}


def no_rotation_reference(gt: Poses) -> dict[str, float]:
    """:func:`rotation_per_step` of an estimate that never rotates (it moves as the ground truth does)."""
    still = {}
    for n, T in gt.items():
        T0 = np.array(T, dtype=np.float64, copy=True)
        T0[:, :3, :3] = np.eye(3)
        still[n] = T0
    return rotation_per_step(gt, still)


def translation_per_step(gt: Poses, est: Poses) -> dict[str, float | None]:
    """``{"median_error_m", "path_ratio", "speed_correlation", "steps"}`` of ``est``'s frame-to-frame
    translation (``speed_correlation``: Pearson's, of the step lengths; None when either is constant)."""
    errors = _pooled(gt, est, "trans_errors_m")
    true_steps = np.concatenate([step_lengths_m(T) for T in gt.values()])
    steps = np.concatenate([step_lengths_m(est[n]) for n in gt])
    scale = max(float(true_steps.mean()), float(steps.mean()), 1e-12)  # a rounding-noise floor shared by both
    varies = all(x.std() > 1e-9 * scale for x in (steps, true_steps))
    corr = float(np.corrcoef(steps, true_steps)[0, 1]) if varies else None
    return {"median_error_m": float(np.median(errors)), "path_ratio": float(steps.sum() / true_steps.sum()),
            "speed_correlation": corr, "steps": int(steps.size)}


def no_translation_reference(gt: Poses) -> dict[str, float | None]:
    """:func:`translation_per_step` of an estimate that never moves: its error is each true step."""
    true_steps = np.concatenate([step_lengths_m(T) for T in gt.values()])
    return {"median_error_m": float(np.median(true_steps)), "path_ratio": 0.0, "speed_correlation": None,
            "steps": int(true_steps.size)}


def per_step_table(references: Mapping[str, Mapping], rows: Mapping[str, Mapping]) -> str:
    """Markdown: one line per row label, rotation and translation per step side by side.
    ``references`` = ``{"rotation": no_rotation_reference(..), "translation": no_translation_reference(..)}``,
    ``rows`` = ``{label: {"rotation": .., "translation": ..}}``."""

    def line(label: str, rot: Mapping, tr: Mapping) -> str:
        corr = "–" if tr["speed_correlation"] is None else f"{tr['speed_correlation']:.3f}"
        return (f"| {label} | {rot['median_deg']:.4f} | {rot['rmse_deg']:.4f} | {tr['median_error_m']:.4f} | "
                f"{tr['path_ratio']:.3f} | {corr} |")

    out = ["| Method | rotation median (deg) | rotation RMSE (deg) | translation median error (m) | "
           "path est / true | speed correlation |", "|---|---:|---:|---:|---:|---:|",
           line("predicting no rotation / no translation (reference)", references["rotation"],
                references["translation"])]
    out += [line(label, r["rotation"], r["translation"]) for label, r in rows.items()]
    return "\n".join(out) + "\n"
