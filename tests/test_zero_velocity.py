"""Standing still (issue 17): the zero-velocity detector and the odometer's use of it.

The IMU alone cannot tell rest from constant velocity, and the image alone is unsure when the
scene is far or noisy: a step is still only when both agree (dbvio_runtime.zero_velocity).
"""

from __future__ import annotations

import numpy as np
import pytest

from dbvio_runtime import InputError, OdometerOptions, StepStatus
from dbvio_runtime.imu import GRAVITY_M_S2
from dbvio_runtime.zero_velocity import (StillRun, corner_disparity_px, detect_still, imu_statistics, imu_still, is_still,
                                         track_image)

OPTS = OdometerOptions()


def _imu(n: int = 11, gyro=(0.0, 0.0, 0.0), acc=(0.0, 0.0, GRAVITY_M_S2), noise: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 0.1, n)
    g = np.tile(gyro, (n, 1)) + rng.normal(0, noise * 0.1, (n, 3))
    a = np.tile(acc, (n, 1)) + rng.normal(0, noise, (n, 3))
    return np.column_stack([t, g, a])


def _texture(h: int = 64, w: int = 128, seed: int = 0) -> np.ndarray:
    """A smooth random texture as a pre-processed frame (3, h, w) = x/255 - 0.5, with room to shift."""
    import cv2

    rng = np.random.default_rng(seed)
    base = rng.random((h // 4 + 2, (w + 16) // 4 + 2)).astype(np.float32)
    img = cv2.resize(base, (w + 16, h), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / np.ptp(img) - 0.5
    return np.repeat(img[None], 3, axis=0).astype(np.float32)


def test_imu_at_rest_passes_and_rotation_or_acceleration_does_not():
    assert imu_still(_imu(noise=0.01), OPTS)
    assert imu_still(_imu(acc=(0.09, -0.09, GRAVITY_M_S2 + 0.09)), OPTS)  # a MEMS unit's turn-on bias
    tilted = GRAVITY_M_S2 * np.array([0.3, -0.2, np.sqrt(1 - 0.13)])  # at rest on a slope: any attitude
    assert imu_still(_imu(acc=tilted), OPTS)
    assert not imu_still(_imu(gyro=(0.0, 0.0, 0.1)), OPTS)  # turning in place
    assert not imu_still(_imu(acc=(0.0, 0.0, GRAVITY_M_S2 + 0.3)), OPTS)  # accelerating along gravity
    assert not imu_still(_imu(acc=(2.5, 0.0, GRAVITY_M_S2)), OPTS)  # ... or across it, if hard enough:
    assert imu_still(_imu(acc=(0.5, 0.0, GRAVITY_M_S2)), OPTS)  # the norm grows as a^2 / 2g, the image test decides
    assert not imu_still(_imu(n=1), OPTS)  # one sample says nothing about the interval
    # constant velocity reads exactly like rest: the IMU test alone would zero a cruising car
    assert imu_still(_imu(), OPTS)


def test_vibration_averages_out_of_the_gyro_test_and_a_slow_turn_does_not():
    """A hovering MAV: rotor vibration (here 0.06 rad/s amplitude at 50 Hz, zero-mean over the
    interval) plus a 0.014 rad/s bias passes; the mean of the norms (the first version) did not. A slow
    constant turn of 0.05 rad/s, under the vibration's size, still fails."""
    rows = _imu(n=21)
    t = rows[:, 0]
    vib = 0.06 * np.sin(2 * np.pi * 50.0 * t)[:, None] * np.array([1.0, -0.7, 0.4])
    rows[:, 1:4] = vib + np.array([0.01, -0.01, 0.0])
    assert np.linalg.norm(rows[:, 1:4], axis=1).mean() > OPTS.zupt_max_gyro_rad_s  # the old statistic fails
    assert imu_still(rows, OPTS)
    turning = rows.copy()
    turning[:, 3] += 0.05
    assert not imu_still(turning, OPTS)


def test_corner_disparity_measures_image_motion_in_pixels():
    img = _texture()
    frame = img[:, :, :128]
    assert corner_disparity_px(frame, frame.copy()) == pytest.approx(0.0, abs=1e-3)
    shifted = img[:, :, 3:131]  # the scene moved 3 px to the left
    assert corner_disparity_px(frame, shifted) == pytest.approx(3.0, abs=0.3)
    flat = np.zeros_like(frame)
    assert corner_disparity_px(flat, flat) is None  # nothing to track: the image cannot confirm rest


def test_the_image_test_measures_pixels_at_the_tracking_width_at_every_input_size():
    """A 256 x 512 network input is tracked shrunk to 128 px wide: a 4 px shift there is the 1 px of the
    64 x 128 frame (the same angle, so the thresholds tuned at 64 x 128 mean the same), and the
    full-resolution search, which costs ~40x more, is not what decides."""
    import cv2

    from dbvio_runtime.zero_velocity import TRACK_WIDTH_PX, corner_tracks

    img = _texture(256, 512, seed=3)
    frame, shifted = img[:, :, :512], img[:, :, 4:516]
    assert corner_disparity_px(frame, shifted) == pytest.approx(4.0 * TRACK_WIDTH_PX / 512, abs=0.15)
    assert corner_disparity_px(frame, shifted, track_width_px=None) == pytest.approx(4.0, abs=0.4)
    small = np.stack([cv2.resize(c, (128, 64), interpolation=cv2.INTER_AREA) for c in frame])
    p, _ = corner_tracks(frame, frame.copy())
    assert p[:, 0].max() < 128 and p[:, 1].max() < 64  # corners live in the tracking frame
    # the decision on the large frames is the one on the same view at 64 x 128
    rest = _imu(noise=0.005)
    for b in (frame.copy(), shifted):
        b_small = np.stack([cv2.resize(c, (128, 64), interpolation=cv2.INTER_AREA) for c in b])
        assert is_still(rest, frame, b, OPTS) == is_still(rest, small, b_small, OPTS)
    assert is_still(rest, frame, frame.copy(), OPTS) and not is_still(rest, frame, shifted, OPTS)


def test_still_needs_imu_and_image_to_agree():
    img = _texture()
    frame, moved = img[:, :, :128], img[:, :, 2:130]
    rest = _imu(noise=0.005)
    assert is_still(rest, frame, frame.copy(), OPTS)
    assert not is_still(rest, frame, moved, OPTS)  # constant velocity: the IMU says rest, the image does not
    assert not is_still(_imu(gyro=(0.0, 0.2, 0.0)), frame, frame.copy(), OPTS)
    assert not is_still(rest, None, frame, OPTS)  # no previous frame
    assert not is_still(rest, frame, frame.copy(), OdometerOptions(zero_velocity=False))
    # the thresholds are the options': a looser disparity accepts the 2 px motion
    assert is_still(rest, frame, moved, OdometerOptions(zupt_max_disparity_px=5.0))


def _shifted(img: np.ndarray, dx_px: float) -> np.ndarray:
    """The (3, h, w + 16) texture seen ``dx_px`` further right (sub-pixel), cropped to (3, h, 128)."""
    import cv2

    M = np.float32([[1, 0, dx_px], [0, 1, 0]])
    return np.stack([cv2.warpAffine(c, M, (c.shape[1], c.shape[0]), flags=cv2.INTER_CUBIC,
                                    borderMode=cv2.BORDER_REFLECT)[:, 8:136] for c in img])


def _detect_run(frames: list[np.ndarray], opts: OdometerOptions = OPTS) -> tuple[list[bool], list[StillRun]]:
    flags, runs, run = [], [], StillRun()
    for prev, cur in zip(frames, frames[1:]):
        still, run = detect_still(_imu(noise=0.005), prev, cur, run, opts)
        flags.append(still)
        runs.append(run)
    return flags, runs


N_ANCHOR = OPTS.zupt_anchor_min_frames  # the long test's first interval


def test_the_long_baseline_catches_a_jittering_sensor_at_rest():
    """A sensor whose corners jitter 0.3 px between frames (noise, not motion) fails the one-frame
    test (0.2 px) every time; from the long test's first interval on, the jitter measured against the
    run's first frame stays <= 0.3 px, below its 0.5 px, and the interval is still."""
    assert OPTS.zupt_max_disparity_px < 0.3 < OPTS.zupt_max_anchor_disparity_px
    img = _texture()
    frames = [_shifted(img, 0.15 * (-1) ** i) for i in range(N_ANCHOR + 5)]
    assert corner_disparity_px(frames[0], frames[1]) > OPTS.zupt_max_disparity_px
    assert not any(is_still(_imu(noise=0.005), a, b, OPTS) for a, b in zip(frames, frames[1:]))
    flags, runs = _detect_run(frames)
    assert flags == [False] * (N_ANCHOR - 1) + [True] * 5
    assert [r.frames for r in runs] == list(range(1, N_ANCHOR + 5))
    assert all(np.array_equal(r.anchor, track_image(frames[0])) for r in runs)
    assert all(np.array_equal(r.last, track_image(f)) for r, f in zip(runs, frames[1:]))
    # off: the one-frame test alone
    assert not any(_detect_run(frames, OdometerOptions(zupt_anchor_min_frames=0))[0])


def test_each_frame_is_converted_once_and_the_cache_changes_nothing(monkeypatch):
    """Along a still run (one-frame and long tests both running), ``detect_still`` converts each frame
    to its track image once -- the previous frame's comes from the run, the anchor's too -- and flags
    exactly what it flags when the run carries no cached image (every image recomputed)."""
    import dbvio_runtime.zero_velocity as zv

    img = _texture()
    frames = [_shifted(img, 0.15 * (-1) ** i) for i in range(N_ANCHOR + 5)]
    calls = []
    real = zv.track_image
    monkeypatch.setattr(zv, "track_image", lambda rgb, *a: calls.append(1) or real(rgb, *a))
    flags, runs = _detect_run(frames)
    assert len(calls) == len(frames)  # the first frame as the previous one, then each current frame once
    uncached, run = [], StillRun()
    for prev, cur in zip(frames, frames[1:]):
        still, run = detect_still(_imu(noise=0.005), prev, cur, StillRun(run.anchor, run.frames), OPTS)
        uncached.append(still)
    assert uncached == flags and any(flags) and not all(flags)
    assert all(not r.last.flags.writeable and not r.anchor.flags.writeable for r in runs)


def test_the_long_baseline_does_not_zero_slow_constant_motion():
    """0.3 px per frame (a car creeping at ~0.5 m/s in the wide world's scenes) fails the one-frame
    test, and over the long test's frames it has moved >= 1.2 px: never still; the anchor restarts
    at every failure."""
    img = _texture()
    frames = [_shifted(img, 0.3 * i) for i in range(3 * (N_ANCHOR - 1) + 1)]
    flags, runs = _detect_run(frames)
    assert not any(flags)
    assert [r.frames for r in runs] == list(range(1, N_ANCHOR)) * 3
    # restarted at the previous frame of the failed interval
    assert np.array_equal(runs[N_ANCHOR - 1].anchor, track_image(frames[N_ANCHOR - 1]))


def test_the_statistic_experiment_replays_the_shipped_detector():
    """benchmarks/zupt_motion_fit.py swaps the image statistic inside a replay of detect_still: with the
    shipped statistic and thresholds the replay flags exactly what detect_still flags (jitter at rest,
    then creep), and a fitted similarity recovers an exact similarity's displacement."""
    from benchmarks.zupt_motion_fit import _fit_displacement, simulate, statistic
    from dbvio_runtime.zero_velocity import corner_tracks

    img = _texture()
    frames = [_shifted(img, 0.15 * (-1) ** i) for i in range(N_ANCHOR + 4)]
    frames += [_shifted(img, 0.15 + 0.3 * i) for i in range(1, 2 * N_ANCHOR)]
    flags, _ = _detect_run(frames)
    p90 = lambda i, j: statistic(corner_tracks(frames[i], frames[j]), "p90")  # noqa: E731
    replay = simulate(np.ones(len(frames) - 1, bool), p90, OPTS.zupt_max_disparity_px,
                      OPTS.zupt_max_anchor_disparity_px, OPTS.zupt_anchor_min_frames)
    assert replay.tolist() == flags and any(flags) and not all(flags)
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 100, (40, 2))
    a, b, t = 1.01 * np.cos(0.02), 1.01 * np.sin(0.02), np.array([0.5, -0.3])
    q = p @ np.array([[a, b], [-b, a]]) + t
    for model in ("similarity", "affine"):
        np.testing.assert_allclose(_fit_displacement(p, q, model), np.linalg.norm(q - p, axis=1), atol=1e-9)


def test_a_moving_imu_ends_the_run():
    img = _texture()
    frame = img[:, :, :128]
    anchor = track_image(frame)
    still, run = detect_still(_imu(noise=0.005), frame, frame.copy(), StillRun(anchor, 7), OPTS)
    assert still and run.frames == 8 and run.anchor is anchor
    still, run = detect_still(_imu(gyro=(0.0, 0.2, 0.0)), frame, frame.copy(), StillRun(anchor, 7), OPTS)
    assert not still and run == StillRun()


def test_imu_statistics_are_the_imu_tests():
    gyro, acc = imu_statistics(_imu(gyro=(0.0, 0.0, 0.02), acc=(0.0, 0.3, GRAVITY_M_S2)))
    assert gyro == pytest.approx(0.02) and acc == pytest.approx(np.hypot(0.3, GRAVITY_M_S2) - GRAVITY_M_S2)
    assert imu_statistics(_imu(n=1)) == (float("inf"), float("inf"))


@pytest.mark.parametrize("field,value", [("zero_velocity", 1), ("zupt_max_gyro_rad_s", 0.0),
                                         ("zupt_max_acc_deviation_m_s2", -1.0),
                                         ("zupt_max_disparity_px", float("inf")), ("zupt_max_disparity_px", True),
                                         ("zupt_anchor_min_frames", 1), ("zupt_anchor_min_frames", -2),
                                         ("zupt_anchor_min_frames", 4.0), ("zupt_max_anchor_disparity_px", 0.0)])
def test_options_are_validated(field, value):
    with pytest.raises(InputError, match=field):
        OdometerOptions(**{field: value})


# ---------------------------------------------------------------- the odometer
def _static_stream(n: int, hw=(40, 72), moving_px: float = 0.0, seed: int = 0, jitter_px: float = 0.0):
    """A camera at rest (or gliding at constant velocity, ``moving_px`` per frame) over a textured
    scene, with an IMU at rest (the two are indistinguishable to it), 20 Hz frames, 200 Hz IMU.
    ``jitter_px``: every other frame is shifted by that much (sub-pixel), a noisy sensor's corners."""
    import cv2

    rng = np.random.default_rng(seed)
    H, W = hw
    base = rng.random((H // 3 + 4, (W + 8 * n) // 3 + 4, 3)).astype(np.float32)
    tex = cv2.resize(base, (W + 8 * n + 8, H + 8), interpolation=cv2.INTER_CUBIC)
    tex = np.clip((tex - tex.min()) / np.ptp(tex) * 255, 0, 255).astype(np.uint8)
    frames = [tex[4:4 + H, int(round(i * moving_px)):int(round(i * moving_px)) + W].copy() for i in range(n)]
    if jitter_px:
        M = np.float32([[1, 0, jitter_px], [0, 1, 0]])
        frames = [cv2.warpAffine(f, M, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT) if i % 2 else f
                  for i, f in enumerate(frames)]
    depth = np.full((H, W), 5.0, np.float32)
    times = 100.0 + np.arange(n) / 20.0
    blocks, t_prev = [], times[0] - 0.05
    for t in times:
        ts = np.arange(t_prev + 0.005, t + 1e-9, 0.005)
        blocks.append(np.column_stack([ts, rng.normal(0, 1e-3, (ts.size, 3)),
                                       np.tile([0.0, 0.0, GRAVITY_M_S2], (ts.size, 1)) + rng.normal(0, 0.01, (ts.size, 3))]))
        t_prev = ts[-1]
    return frames, depth, times, blocks


def _run(odo, stream):
    frames, depth, times, blocks = stream
    odo.reset(R_world_cam0=np.eye(3))
    return [odo.step(f, b, timestamp=float(t), depth=depth) for f, b, t in zip(frames, blocks, times)]


def test_odometer_holds_the_pose_while_standing_still(full):
    pytest.importorskip("torch")
    from dbvio_runtime import Odometer

    stream = _static_stream(8)
    held = _run(Odometer.from_dir(full[1], options=OdometerOptions(threads=1)), stream)
    assert all(r.status & StepStatus.ZERO_VELOCITY for r in held[1:])
    assert not held[0].status & StepStatus.ZERO_VELOCITY  # the first frame has no interval
    for r in held:
        np.testing.assert_array_equal(r.T_world_cam, np.eye(4))
        np.testing.assert_array_equal(r.trans, np.zeros(3))
    if held[-1].pose_covariance is not None:  # a known zero motion adds no uncertainty
        np.testing.assert_array_equal(held[-1].pose_covariance, held[0].pose_covariance)
    # the same stream without the detector: the (untrained) network's own motion, no flag
    raw = _run(Odometer.from_dir(full[1], options=OdometerOptions(threads=1, zero_velocity=False)), stream)
    assert not any(r.status & StepStatus.ZERO_VELOCITY for r in raw)
    assert np.linalg.norm(raw[-1].T_world_cam[:3, 3]) > 1e-4


def test_constant_velocity_is_not_mistaken_for_rest(full):
    """The IMU at rest while the image glides 2 px per frame (constant velocity): never flagged."""
    pytest.importorskip("torch")
    from dbvio_runtime import Odometer

    res = _run(Odometer.from_dir(full[1], options=OdometerOptions(threads=1)), _static_stream(8, moving_px=2.0))
    assert not any(r.status & StepStatus.ZERO_VELOCITY for r in res)


def test_odometer_holds_a_jittering_sensor_still_and_its_snapshot_carries_the_run(full):
    """Frames at rest whose corners jitter more than the one-frame test allows: held from the
    long test's first interval on; a snapshot taken mid-run resumes it exactly, and a snapshot
    whose run does not fit the model is refused."""
    pytest.importorskip("torch")
    import dataclasses

    from dbvio_runtime import Odometer, StateError
    from dbvio_runtime.zero_velocity import StillRun

    # the model's input is 32 x 64: 0.4 px at 40 x 72 is ~0.36 px there, above 0.2 and below 0.5
    frames, depth, times, blocks = _static_stream(N_ANCHOR + 4, jitter_px=0.4)
    odo = Odometer.from_dir(full[1], options=OdometerOptions(threads=1))
    res = _run(odo, (frames, depth, times, blocks))
    flags = [bool(r.status & StepStatus.ZERO_VELOCITY) for r in res[1:]]
    assert flags[:N_ANCHOR - 1] == [False] * (N_ANCHOR - 1) and all(flags[N_ANCHOR - 1:]), flags
    one_frame = _run(Odometer.from_dir(full[1], options=OdometerOptions(threads=1, zupt_anchor_min_frames=0)),
                     (frames, depth, times, blocks))
    assert not any(r.status & StepStatus.ZERO_VELOCITY for r in one_frame)
    # a snapshot mid-run carries the anchor: the resumed stream flags exactly what the first did
    odo.reset(R_world_cam0=np.eye(3))
    cut = N_ANCHOR  # the snapshot's run has N_ANCHOR - 1 intervals: the next one is the long test's first
    for i in range(cut):
        odo.step(frames[i], blocks[i], timestamp=float(times[i]), depth=depth)
    snap = odo.state()
    assert snap.still_run.frames == cut - 1 and snap.still_run.anchor is not None
    other = Odometer.from_dir(full[1], options=OdometerOptions(threads=1))
    other.load_state(snap)
    rest = [other.step(frames[i], blocks[i], timestamp=float(times[i]), depth=depth) for i in range(cut, len(frames))]
    assert [bool(r.status & StepStatus.ZERO_VELOCITY) for r in rest] == flags[cut - 1:] == [True] * len(rest)
    # ... and it is the carried run that does it: the same snapshot without it starts a new run
    other.load_state(dataclasses.replace(snap, still_run=StillRun()))
    again = [other.step(frames[i], blocks[i], timestamp=float(times[i]), depth=depth) for i in range(cut, len(frames))]
    assert not any(r.status & StepStatus.ZERO_VELOCITY for r in again)
    with pytest.raises(StateError, match="zero-velocity run"):
        odo.load_state(dataclasses.replace(snap, still_run=StillRun(np.zeros((3, 8, 8), np.float32), 2)))
    with pytest.raises(StateError, match="zero-velocity run"):
        odo.load_state(dataclasses.replace(snap, still_run=StillRun(None, -1)))
    with pytest.raises(StateError, match="zero-velocity run"):
        odo.load_state(dataclasses.replace(snap, still_run=StillRun(None, 2, np.zeros((8, 8), np.uint8))))
