"""Paired per-step differences of two estimates of the same frames, with a moving-block bootstrap interval.

Why: a demo's transfer gap (OOD minus in-distribution t_rel on the same trajectories) moved between -3 and +4
points from run to run. t_rel over 100-800 m segments of two trajectories rests on a handful of independent
stretches: neighbouring segments overlap, and a drift shared by a whole segment enters every segment over it. A
bootstrap over those segments cannot be calibrated (tried: with blocks as long as a median segment, a 95 %
interval covered a true zero gap in half the draws). The per-step (1-frame RPE) errors of the two estimates are
paired too -- the same frames -- and correlated over tens of steps only (measured on a recorded car demo's
held-out runs: the paired differences' autocorrelation is 0.76 at lag 1, 0.3 at lag 20 and crosses 0 near
lag 40 of 600), so a circular moving-block bootstrap over steps (Politis & Romano 1992) with blocks longer than
that correlation, chosen from the data (Politis & White 2004, with Patton, Politis & White 2009's correction),
gives an interval that covers.

It asks a narrower question than t_rel: does the other imaging make the network measure each step worse? A
difference in scale bias that accumulates over a drive shows in t_rel, and here only as its per-step share.
The interval covers this model on these frames; training's run-to-run spread (another seed, another model) is
not in it: only repeated runs measure that.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError

from .ate_rpe import relative_pose_error

__all__ = ["AUTO", "PairedGap", "optimal_block_length", "paired_step_gap", "per_step_transfer_gap"]

#: ``block_steps="auto"``: each sequence's block length from its own differences (:func:`optimal_block_length`),
#: at most a third of its steps (a resample needs several blocks)
AUTO = "auto"


def _flat_top(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Politis & Romano's flat-top lag window: 1 to |t| = 1/2, then linearly to 0 at |t| = 1."""
    a = np.abs(t)
    return np.where(a <= 0.5, 1.0, np.where(a <= 1.0, 2.0 * (1.0 - a), 0.0))


def optimal_block_length(x: NDArray[np.floating]) -> int:
    """Block length of a circular block bootstrap of the mean of ``x`` (Politis & White 2004; the
    circular-bootstrap constant as corrected by Patton, Politis & White 2009), rounded up.

    The tuning follows Patton's MATLAB program as ``arch.bootstrap.optimal_block_length`` does: the
    bandwidth is ``2 m``, ``m`` the first lag after which ``K = max(5, int(log10 n))`` autocorrelations in a
    row stay inside ``+-2 sqrt(log10 n / n)`` (at most ``ceil(sqrt n) + K``); the block at most
    ``min(3 sqrt n, n / 3)``."""
    x = np.asarray(x, np.float64)
    n = x.size
    e = x - x.mean()
    if n < 11 or float(e @ e) == 0.0:
        return 1
    K = max(5, int(np.log10(n)))
    m_max = int(np.ceil(np.sqrt(n))) + K
    band = 2.0 * np.sqrt(np.log10(n) / n)
    acov = np.array([float(e[k:] @ e[: n - k]) / n for k in range(m_max + 1)])
    acorr = np.array([abs(float(e[k:] @ e[: n - k])) / np.sqrt(float(e[k:] @ e[k:]) * float(e[: n - k] @ e[: n - k]))
                      for k in range(m_max + 1)])
    found = next((i - K for i in range(K, m_max + 1) if np.all(acorr[i - K: i] < band)), None)
    M = min(2 * max(found, 1), m_max) if found is not None else m_max
    k = np.arange(1, M + 1)
    lam = _flat_top(k / M)
    G = float(np.sum(2.0 * lam * k * acov[1: M + 1]))
    g0 = float(acov[0] + np.sum(2.0 * lam * acov[1: M + 1]))
    if g0 == 0.0:
        return 1
    b = (2.0 * G * G / ((4.0 / 3.0) * g0 * g0)) ** (1.0 / 3.0) * n ** (1.0 / 3.0)
    return int(max(1, np.ceil(min(b, np.ceil(min(3.0 * np.sqrt(n), n / 3.0))))))


@dataclass(frozen=True)
class PairedGap:
    """Mean of ``b - a`` over every step of every sequence, and its bootstrap 95 % interval."""

    metric: str
    gap: float
    mean_a: float
    mean_b: float
    ci95: tuple[float, float]
    num_sequences: int
    num_steps: int
    #: per sequence, the steps of one resampled block
    block_steps: tuple[int, ...]
    n_boot: int

    @property
    def excludes_zero(self) -> bool:
        """Whether the 95 % interval lies wholly on one side of zero."""
        return self.ci95[0] > 0 or self.ci95[1] < 0

    def to_dict(self) -> dict[str, Any]:
        return {"metric": self.metric, "gap": self.gap, "mean_a": self.mean_a, "mean_b": self.mean_b,
                "ci95": list(self.ci95), "excludes_zero": self.excludes_zero, "num_sequences": self.num_sequences,
                "num_steps": self.num_steps, "block_steps": list(self.block_steps), "n_boot": self.n_boot,
                "resampling": "circular moving blocks of steps, within each sequence"}


def interval_text(gap: Mapping[str, Any], fmt: str = "+.2f") -> str:
    """A recorded gap's (:meth:`StepGap.to_dict`) 95 % interval as ``+2.33 to +6.37``."""
    lo, hi = gap["ci95"]
    return f"{lo:{fmt}} to {hi:{fmt}}"


def gap_text(gap: Mapping[str, Any], fmt: str = "+.2f", unit: str = "") -> str:
    """A recorded gap with its interval, ``+4.46 cm (+2.33 to +6.37)``: how the benchmarks print one."""
    u = f" {unit}" if unit else ""
    return f"{gap['gap']:{fmt}}{u} ({interval_text(gap, fmt)})"


def paired_step_gap(pairs: Sequence[tuple[NDArray[np.floating], NDArray[np.floating]]], metric: str = "",
                    block_steps: int | str = AUTO, n_boot: int = 2000, seed: int = 0) -> PairedGap:
    """The mean of ``b - a`` over the steps of all sequences (``pairs``: one ``(a, b)`` per sequence, per-step
    errors of the same frames), with the 2.5 / 97.5 percentiles of ``n_boot`` block resamples.

    Each sequence is resampled within itself (its steps in ``ceil(n / block)`` blocks that wrap around its
    end), so a resample keeps every sequence's length and the pooled mean weighs steps as the point estimate
    does.  ``block_steps``: ``"auto"`` (:func:`optimal_block_length` of each sequence's differences) or a
    fixed number of steps."""
    if not pairs:
        raise InputError("paired_step_gap needs at least one sequence")
    if n_boot < 100:
        raise InputError(f"n_boot must be >= 100 for a 95 % interval, got {n_boot}")
    if block_steps != AUTO and (isinstance(block_steps, bool) or not isinstance(block_steps, int) or block_steps < 1):
        raise InputError(f"block_steps must be a positive int or {AUTO!r}, got {block_steps!r}")
    rng = np.random.default_rng(seed)
    sums = np.zeros(n_boot)
    total = 0
    a_all, d_all, blocks = [], [], []
    for i, (a, b) in enumerate(pairs):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        if a.ndim != 1 or a.shape != b.shape or a.size == 0:
            raise InputError(f"sequence {i}: expected two equal-length 1-D per-step error arrays, got "
                             f"{a.shape} and {b.shape}")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise InputError(f"sequence {i}: per-step errors hold NaN or Inf")
        d = b - a
        n = d.size
        block = optimal_block_length(d) if block_steps == AUTO else min(int(block_steps), n)
        starts = rng.integers(0, n, size=(n_boot, int(np.ceil(n / block))))
        idx = ((starts[:, :, None] + np.arange(block)) % n).reshape(n_boot, -1)[:, :n]
        sums += d[idx].sum(axis=1)
        total += n
        a_all.append(a)
        d_all.append(d)
        blocks.append(block)
    a_cat, d_cat = np.concatenate(a_all), np.concatenate(d_all)
    lo, hi = np.percentile(sums / total, [2.5, 97.5])
    return PairedGap(metric, float(d_cat.mean()), float(a_cat.mean()), float((a_cat + d_cat).mean()),
                     (float(lo), float(hi)), len(pairs), int(total), tuple(blocks), int(n_boot))


def per_step_transfer_gap(gt: Mapping[str, NDArray[np.float64]], est_a: Mapping[str, NDArray[np.float64]],
                          est_b: Mapping[str, NDArray[np.float64]], **kw: Any) -> dict[str, PairedGap]:
    """``b - a`` of the 1-frame RPE of two estimates of the same sequences (camera-to-world poses of the same
    frames), for translation (cm) and rotation (deg); ``kw`` go to :func:`paired_step_gap`."""
    missing = sorted(set(gt) - (set(est_a) & set(est_b)))
    if missing:
        raise InputError(f"per-step transfer gap: no estimate for the sequences {missing}")
    rpe = {n: (relative_pose_error(T, est_a[n], delta=1), relative_pose_error(T, est_b[n], delta=1))
           for n, T in gt.items()}
    return {"trans_cm": paired_step_gap([(100 * a.trans_errors_m, 100 * b.trans_errors_m) for a, b in rpe.values()],
                                        "rpe_1frame_trans_cm", **kw),
            "rot_deg": paired_step_gap([(a.rot_errors_deg, b.rot_errors_deg) for a, b in rpe.values()],
                                       "rpe_1frame_rot_deg", **kw)}
