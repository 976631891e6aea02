"""The demo's standing-still check: held-out runs that stop, with and without the runtime's
zero-velocity detector (:mod:`dbvio_runtime.zero_velocity`).

Why a set of its own: the default world's held-out drives never stop, so the static metric of
issue 17 (:mod:`dbvio_train.eval.static`) had nothing to measure there, and the main table must
stay comparable with earlier runs.  Each preset adds ``DemoPlan.static_held_out`` held-out
sequences of its stopping motion (car: ``car_stops``, starts at rest, stops and waits; MAV:
``mav_flight``, takes off from the ground and hovers), in the demo's world, scored three ways on
the same frames: the runtime as shipped (detector on), the network alone (``--no-zero-velocity``),
and dead reckoning restarted from the true state at each static segment (the target's baseline).
The detector's own quality is scored against the ground truth: which still intervals it caught,
and how much true motion it zeroed on the intervals it flagged wrongly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dbvio_train.eval.static import STATIC_SPEED_M_S

#: the stopping motion of each demo preset (dbvio_train.data.synthetic.world.PRESETS)
STATIC_PRESETS = {"car": "car_stops", "mav": "mav_flight"}
#: seeds of the static-check sequences: disjoint from the training (1..) and held-out (1001.., 2001..) ones
STATIC_SEED_OFFSET = 3001


def static_check_specs(preset: str, n: int, seconds: float, seed: int = 0) -> list[dict[str, Any]]:
    """``make_sequence`` kwargs of the ``n`` static-check sequences of ``preset`` (world not applied)."""
    return [dict(preset=STATIC_PRESETS[preset], seed=seed + STATIC_SEED_OFFSET + i, seconds=seconds)
            for i in range(n)]


def zero_velocity_flags(steps_csv: str | Path) -> np.ndarray:
    """Per frame interval (from the second frame on): did the runtime flag it ZERO_VELOCITY."""
    from dbvio_runtime.health import StepStatus
    from dbvio_runtime.steplog import read_steps

    status = read_steps(steps_csv)["status"]
    return (status[1:] & int(StepStatus.ZERO_VELOCITY)) != 0


def detector_quality(times_s: np.ndarray, T_gt: np.ndarray, flags: np.ndarray) -> dict[str, Any]:
    """The flags against the ground truth: still intervals (true speed < 1 cm/s) caught, and the
    true motion (m) of the intervals flagged while the platform moved."""
    dt = np.diff(times_s)
    step_m = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1)
    if len(flags) != len(dt):
        raise ValueError(f"{len(flags)} flags for {len(dt)} frame intervals")
    still = step_m / dt < STATIC_SPEED_M_S
    wrong = flags & ~still
    caught = int((flags & still).sum())
    return {"still_intervals": int(still.sum()), "flagged_intervals": int(flags.sum()), "caught_intervals": caught,
            "caught_fraction": caught / int(still.sum()) if still.any() else None,
            "false_flag_intervals": int(wrong.sum()), "true_motion_zeroed_m": float(step_m[wrong].sum()),
            "fastest_false_flag_m_s": float((step_m / dt)[wrong].max()) if wrong.any() else None}


def pooled_quality(per_seq: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """:func:`detector_quality` summed over sequences."""
    still = sum(q["still_intervals"] for q in per_seq.values())
    caught = sum(q["caught_intervals"] for q in per_seq.values())
    fastest = [q["fastest_false_flag_m_s"] for q in per_seq.values() if q["fastest_false_flag_m_s"] is not None]
    return {"still_intervals": still, "flagged_intervals": sum(q["flagged_intervals"] for q in per_seq.values()),
            "caught_intervals": caught, "caught_fraction": caught / still if still else None,
            "false_flag_intervals": sum(q["false_flag_intervals"] for q in per_seq.values()),
            "true_motion_zeroed_m": sum(q["true_motion_zeroed_m"] for q in per_seq.values()),
            "fastest_false_flag_m_s": max(fastest) if fastest else None}
