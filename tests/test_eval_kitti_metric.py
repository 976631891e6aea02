"""The KITTI devkit metric: a literal port of the devkit's loops as reference, and known drifts on KITTI 00."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import accumulate_poses, se3_from_rt, se3_relative, so3_exp
from dbvio_runtime.trajectory_io import read_kitti
from dbvio_train.eval.kitti_metric import (
    EUROC_LENGTHS_M,
    KITTI_LENGTHS_M,
    combine_segment_errors,
    kitti_metric,
    kitti_segment_errors,
    summarise_segments,
    trajectory_distances_m,
)
from conftest import SHARED_DATA

DATA = SHARED_DATA  # ../shared/data beside the repo (tests/conftest.py)
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is absent")


def devkit_reference(poses_gt, poses_result, lengths, step_size=10):
    """evaluate_odometry.cpp's calcSequenceErrors, line by line (loops, general inverses)."""
    dist = [0.0]
    for i in range(1, len(poses_gt)):
        d = poses_gt[i - 1][:3, 3] - poses_gt[i][:3, 3]
        dist.append(dist[i - 1] + math.sqrt(float(d @ d)))
    err = []
    for first_frame in range(0, len(poses_gt), step_size):
        for length in lengths:
            last_frame = -1
            for i in range(first_frame, len(dist)):
                if dist[i] > dist[first_frame] + length:
                    last_frame = i
                    break
            if last_frame == -1:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            a, b, c = pose_error[0, 0], pose_error[1, 1], pose_error[2, 2]
            r_err = math.acos(max(min(0.5 * (a + b + c - 1.0), 1.0), -1.0))
            t_err = float(np.linalg.norm(pose_error[:3, 3]))
            err.append((first_frame, last_frame, length, t_err / length, r_err / length))
    return err


@pytest.fixture(scope="module")
def kitti_gt():
    if not DATA.is_dir():
        pytest.skip(f"real data folder {DATA} is absent")
    return read_kitti(DATA / "KITTI_00_gt.txt").T_world_cam


def _noisy(T, seed, rot_sigma=0.002, trans_sigma=0.02):
    """Accumulate the GT's relative poses with noise: a drifting odometry-like estimate."""
    rng = np.random.default_rng(seed)
    deltas = se3_relative(T[:-1], T[1:])
    noise = se3_from_rt(so3_exp(rng.normal(0, rot_sigma, (len(deltas), 3))), rng.normal(0, trans_sigma, (len(deltas), 3)))
    return accumulate_poses(deltas @ noise, T[0])


@needs_data
@pytest.mark.parametrize("lengths, n", [(KITTI_LENGTHS_M, 1400), (EUROC_LENGTHS_M, 400)])
def test_matches_literal_devkit_port(kitti_gt, lengths, n):
    gt = kitti_gt[:n]
    est = _noisy(gt, seed=3)
    seg = kitti_segment_errors(gt, est, lengths)
    ref = devkit_reference(list(gt), list(est), lengths)
    assert seg.num_segments == len(ref) > 0
    ref = np.array(ref)
    np.testing.assert_array_equal(seg.first_frame, ref[:, 0])
    np.testing.assert_array_equal(seg.last_frame, ref[:, 1])
    np.testing.assert_array_equal(seg.length_m, ref[:, 2])
    np.testing.assert_allclose(seg.t_err_ratio, ref[:, 3], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(seg.r_err_rad_per_m, ref[:, 4], rtol=1e-8, atol=1e-13)
    res = summarise_segments(seg, lengths)
    assert res.t_rel_pct == pytest.approx(100 * ref[:, 3].mean(), rel=1e-10)
    assert res.r_rel_deg_per_100m == pytest.approx(100 * np.degrees(ref[:, 4].mean()), rel=1e-8)
    assert res.r_rel_deg_per_km == pytest.approx(10 * res.r_rel_deg_per_100m, rel=1e-12)


@needs_data
def test_scaled_translation_gives_two_percent(kitti_gt):
    # every per-frame translation x1.02 with the GT rotations: p_i -> p_0 + 1.02 (p_i - p_0)
    est = kitti_gt.copy()
    est[:, :3, 3] = kitti_gt[0, :3, 3] + 1.02 * (kitti_gt[:, :3, 3] - kitti_gt[0, :3, 3])
    t0 = time.perf_counter()
    res = kitti_metric(kitti_gt, est)
    elapsed = time.perf_counter() - t0
    seg = res.segments
    # same rotations, translations x1.02: |t(pose_error)| = 0.02 * |p_last - p_first| exactly
    chord = np.linalg.norm(kitti_gt[seg.last_frame, :3, 3] - kitti_gt[seg.first_frame, :3, 3], axis=1)
    assert res.t_rel_pct == pytest.approx(100 * np.mean(0.02 * chord / seg.length_m), rel=1e-7)
    # 2 % of the chord, not of the path: straight segments give 2 %, curved ones (00 loops) less
    # (the last frame overshoots L by up to one frame step, ~1.4 m: hence the 2 % band)
    dist = trajectory_distances_m(kitti_gt)
    path = dist[seg.last_frame] - dist[seg.first_frame]
    straight = chord / path > 0.999
    assert np.count_nonzero(straight) > 50
    np.testing.assert_allclose(seg.t_err_ratio[straight], 0.02, rtol=0.02)
    assert np.all(seg.t_err_ratio <= 0.02 * path / seg.length_m * (1 + 1e-9)) and 1.0 < res.t_rel_pct < 2.0
    assert res.r_rel_deg_per_100m < 1e-5
    assert res.num_segments == sum(p.num_segments for p in res.per_length)
    assert [p.length_m for p in res.per_length] == list(KITTI_LENGTHS_M)
    assert elapsed < 1.0  # vectorised: 4541 frames, 3283 segments


@needs_data
@pytest.mark.parametrize("drift_deg_per_m", [0.01, 0.05])
def test_yaw_drift_gives_expected_r_rel(kitti_gt, drift_deg_per_m):
    dist = trajectory_distances_m(kitti_gt)
    theta = np.radians(drift_deg_per_m) * dist
    yaw = so3_exp(np.stack([np.zeros_like(theta), theta, np.zeros_like(theta)], -1))  # about the vertical (y down)
    est = kitti_gt.copy()
    est[:, :3, :3] = yaw @ kitti_gt[:, :3, :3]
    res = kitti_metric(kitti_gt, est)
    seg = res.segments
    # a world-frame rotation of theta conjugates to an error of exactly |theta_last - theta_first|
    expected = np.mean(drift_deg_per_m * (dist[seg.last_frame] - dist[seg.first_frame]) / seg.length_m)
    assert res.r_rel_deg_per_100m == pytest.approx(100 * expected, rel=1e-6)
    assert res.r_rel_deg_per_100m == pytest.approx(100 * drift_deg_per_m, rel=0.01)
    assert res.r_rel_deg_per_km == pytest.approx(1000 * drift_deg_per_m, rel=0.01)


@needs_data
def test_combining_sequences_averages_all_segments(kitti_gt):
    a, b = kitti_gt[:1500], kitti_gt[1500:3500]
    ea, eb = _noisy(a, 1), _noisy(b, 2)
    sa, sb = kitti_segment_errors(a, ea), kitti_segment_errors(b, eb)
    both = summarise_segments(combine_segment_errors([sa, sb]))
    allseg = np.concatenate([sa.t_err_ratio, sb.t_err_ratio])
    assert both.num_segments == sa.num_segments + sb.num_segments
    assert both.t_rel_pct == pytest.approx(100 * allseg.mean(), rel=1e-12)


def test_errors():
    T = np.repeat(np.eye(4)[None], 20, axis=0)
    T[:, 0, 3] = np.arange(20.0)  # 19 m: shorter than every KITTI length
    with pytest.raises(InputError, match="shorter than the shortest"):
        kitti_metric(T, T)
    with pytest.raises(InputError, match="poses"):
        kitti_metric(T, T[:-1])
    with pytest.raises(InputError, match="lengths_m"):
        kitti_metric(T, T, lengths_m=[-5.0])
    res = kitti_metric(T, T, lengths_m=[5.0, 100.0], step_frames=1)
    assert res.per_length[1].num_segments == 0 and res.per_length[1].t_rel_pct is None
    assert res.num_segments == res.per_length[0].num_segments == 14  # first frames 0..13 reach > 5 m
