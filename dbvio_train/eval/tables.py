"""Markdown results tables in the format of the paper's Tables (KITTI: per sequence + Ave.; EuRoC: Ave.).

Columns per sequence: ``t_rel (%)``, ``r_rel (°/km)`` and, where given, ``ATE (m)`` (unaligned, from the
common start pose) and ``ATE SE(3) (m)`` (after evo's ``--align``: Umeyama rotation + translation, no scale).  The
"Ave." column is the mean of the per-sequence values, as the paper's tables compute it
(e.g. ORB-SLAM2 on KITTI: (9.12 + 10.34 + 4.04) / 3 = 7.83) -- not the devkit's
all-segment average.  Missing values print as "–".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from dbvio_runtime.errors import InputError

from .kitti_metric import KittiMetricResult

__all__ = ["SequenceScores", "scores_from_metric", "mean_or_none", "results_table_markdown"]


@dataclass(frozen=True)
class SequenceScores:
    """One method's numbers on one sequence (units in the names)."""

    t_rel_pct: float | None = None
    r_rel_deg_per_km: float | None = None
    ate_m: float | None = None
    ate_se3_m: float | None = None  # ATE after SE(3) Umeyama alignment (evo's --align)


def scores_from_metric(kitti: KittiMetricResult | None = None, ate_m: float | None = None,
                       ate_se3_m: float | None = None) -> SequenceScores:
    """Table cell values from a :class:`KittiMetricResult` and ATE RMSEs (m: unaligned, SE(3)-aligned)."""
    return SequenceScores(
        None if kitti is None else kitti.t_rel_pct, None if kitti is None else kitti.r_rel_deg_per_km, ate_m,
        ate_se3_m,
    )


def _fmt(v: float | None, digits: int) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def mean_or_none(vals: Sequence[float | None]) -> float | None:
    """Mean of the values (the "Ave." of a metric over sequences, or of a run's metric over its
    sequences); None if there are none or any is missing (a sequence where the metric is undefined)."""
    if not vals or any(v is None for v in vals):
        return None
    return float(np.mean(vals))


def results_table_markdown(
    results: Mapping[str, Mapping[str, SequenceScores]],
    sequences: Sequence[str] | None = None,
    with_ate: bool | None = None,
    average: bool = True,
    digits: tuple[int, int, int] = (2, 1, 2),
    with_ate_se3: bool | None = None,
) -> str:
    """``results[method][sequence] -> SequenceScores`` to a Markdown table.

    ``sequences`` fixes the column order (default: first-seen order); ``with_ate`` /
    ``with_ate_se3`` add the unaligned / SE(3)-aligned ATE columns (default: when any method has
    one); the average needs every sequence.
    """
    if not results:
        raise InputError("no results to tabulate")
    if sequences is None:
        sequences = list(dict.fromkeys(s for per_seq in results.values() for s in per_seq))
    if with_ate is None:
        with_ate = any(sc.ate_m is not None for per_seq in results.values() for sc in per_seq.values())
    if with_ate_se3 is None:
        with_ate_se3 = any(sc.ate_se3_m is not None for per_seq in results.values() for sc in per_seq.values())
    metrics = ["t_rel (%)", "r_rel (°/km)"] + (["ATE (m)"] if with_ate else []) + \
        (["ATE SE(3) (m)"] if with_ate_se3 else [])
    digits = tuple(digits) + (digits[2],) * (len(metrics) - len(digits))
    groups = list(sequences) + (["Ave."] if average else [])
    header = ["Method"] + [f"{g} {m}" for g in groups for m in metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [" ---: "] * (len(header) - 1)) + "|"]
    for method, per_seq in results.items():
        cols: list[list[float | None]] = []
        for s in sequences:
            sc = per_seq.get(s, SequenceScores())
            cols.append([sc.t_rel_pct, sc.r_rel_deg_per_km] + ([sc.ate_m] if with_ate else [])
                        + ([sc.ate_se3_m] if with_ate_se3 else []))
        if average:
            cols.append([mean_or_none([c[k] for c in cols]) for k in range(len(metrics))])
        cells = [_fmt(v, digits[k]) for c in cols for k, v in enumerate(c)]
        lines.append("| " + " | ".join([method] + cells) + " |")
    return "\n".join(lines) + "\n"
