"""Paired per-step gaps of two estimates of the same frames (the demo's transfer gap) and their interval."""

from __future__ import annotations

import numpy as np
import pytest

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import accumulate_poses, se3_from_rt, so3_exp
from dbvio_train.eval.ate_rpe import relative_pose_error
from dbvio_train.eval.paired import gap_text, interval_text, paired_step_gap, per_step_transfer_gap


def _ar1(n: int, phi: float, rng: np.random.Generator) -> np.ndarray:
    """Per-step errors correlated over ~1 / (1 - phi) steps, like a recurrent network's (positive, cm-sized)."""
    e = np.empty(n)
    e[0] = rng.standard_normal()
    for i in range(1, n):
        e[i] = phi * e[i - 1] + np.sqrt(1 - phi * phi) * rng.standard_normal()
    return 3.0 + e


def test_the_interval_covers_a_zero_gap_between_equally_good_estimates_and_blocks_matter():
    """Two estimates with the same error model (independent, autocorrelated draws): the true gap is 0. The block
    interval covers it in about 95 % of draws; resampling single steps ignores the correlation and covers less."""
    draws, covered, covered_iid = 60, 0, 0
    for s in range(draws):
        rng = np.random.default_rng(s)
        pairs = [(_ar1(n, 0.8, rng), _ar1(n, 0.8, rng)) for n in (400, 250)]
        covered += not paired_step_gap(pairs, n_boot=500, seed=s).excludes_zero
        covered_iid += not paired_step_gap(pairs, block_steps=1, n_boot=500, seed=s).excludes_zero
    assert covered / draws >= 0.85
    assert covered_iid < covered


def test_a_real_difference_is_found_and_the_point_estimate_is_the_pooled_mean():
    rng = np.random.default_rng(3)
    a = [_ar1(n, 0.8, rng) for n in (300, 200)]
    b = [x + 0.8 + 0.3 * rng.standard_normal(x.size) for x in a]  # 0.8 cm worse per step
    gap = paired_step_gap(list(zip(a, b)), "trans_cm")
    assert gap.gap == pytest.approx(float(np.mean(np.concatenate(b) - np.concatenate(a))))
    assert gap.mean_b - gap.mean_a == pytest.approx(gap.gap)
    assert gap.excludes_zero and gap.ci95[0] < gap.gap < gap.ci95[1] and 0.6 < gap.gap < 1.0
    assert (gap.num_sequences, gap.num_steps) == (2, 500)
    assert all(1 <= b <= n // 3 for b, n in zip(gap.block_steps, (300, 200)))
    d = gap.to_dict()
    assert d["ci95"] == list(gap.ci95) and d["excludes_zero"] is True
    lo, hi = gap.ci95
    assert interval_text(d) == f"{lo:+.2f} to {hi:+.2f}"
    assert gap_text(d, unit="cm") == f"{gap.gap:+.2f} cm ({lo:+.2f} to {hi:+.2f})"
    assert gap_text(d, "+.3g") == f"{gap.gap:+.3g} ({lo:+.3g} to {hi:+.3g})"
    same = paired_step_gap([(a[0], a[0])])
    assert same.gap == 0.0 and same.ci95 == (0.0, 0.0) and not same.excludes_zero


def _drive(n: int = 300) -> np.ndarray:
    yaw = 0.02 * np.sin(np.arange(n) / 30.0)
    d = se3_from_rt(so3_exp(np.stack([np.zeros(n), yaw, np.zeros(n)], 1)), np.tile([0.0, 0.0, 1.0], (n, 1)))
    return accumulate_poses(d)


def _jittered(T: np.ndarray, sigma_m: float, seed: int) -> np.ndarray:
    d = np.linalg.inv(T[:-1]) @ T[1:]
    d[:, :3, 3] += sigma_m * np.random.default_rng(seed).standard_normal((len(d), 3))
    return accumulate_poses(d)


def test_the_transfer_gap_of_two_trajectory_estimates_reads_their_1_frame_rpe():
    gt = {"a": _drive(300), "b": _drive(200)}
    id_ = {k: _jittered(T, 0.02, i) for i, (k, T) in enumerate(gt.items())}
    ood = {k: _jittered(T, 0.05, 10 + i) for i, (k, T) in enumerate(gt.items())}
    g = per_step_transfer_gap(gt, id_, ood)
    want = np.mean(np.concatenate([100 * (relative_pose_error(T, ood[k], 1).trans_errors_m
                                          - relative_pose_error(T, id_[k], 1).trans_errors_m) for k, T in gt.items()]))
    assert g["trans_cm"].gap == pytest.approx(want) and g["trans_cm"].excludes_zero and g["trans_cm"].gap > 0
    assert g["trans_cm"].num_steps == 500 and g["rot_deg"].metric == "rpe_1frame_rot_deg"
    with pytest.raises(InputError, match="no estimate"):
        per_step_transfer_gap(gt, id_, {"a": ood["a"]})


def test_bad_inputs_are_refused():
    x = np.ones(10)
    with pytest.raises(InputError, match="at least one"):
        paired_step_gap([])
    with pytest.raises(InputError, match="equal-length"):
        paired_step_gap([(x, np.ones(9))])
    with pytest.raises(InputError, match="NaN"):
        paired_step_gap([(x, np.r_[np.ones(9), np.nan])])
    with pytest.raises(InputError, match="block_steps"):
        paired_step_gap([(x, x)], block_steps=0)
    with pytest.raises(InputError, match="n_boot"):
        paired_step_gap([(x, x)], n_boot=10)


def test_the_block_length_grows_with_the_errors_correlation_and_stays_a_third_of_the_steps():
    """Politis & White's block length on AR(1) series (cross-checked once against arch 9.0's
    ``optimal_block_length``: equal, rounded up, in 200 of 202 series of 50-2000 steps)."""
    from dbvio_train.eval.paired import optimal_block_length

    rng = np.random.default_rng(0)
    med = {}
    for phi in (0.0, 0.5, 0.8, 0.95):
        med[phi] = np.median([optimal_block_length(_ar1(600, phi, rng)) for _ in range(5)])
    assert med[0.0] <= 3 and med[0.0] < med[0.5] < med[0.8] < med[0.95] <= 200
    assert 15 <= med[0.8] <= 40  # arch: 22.6-31.7 on the same kind of series
    assert optimal_block_length(np.ones(50)) == 1 and optimal_block_length(np.arange(5.0)) == 1
    assert optimal_block_length(np.cumsum(rng.standard_normal(90))) <= 30  # a random walk: capped at n / 3
