"""Bad input never corrupts state: every bad call raises a specific error and changes nothing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("torch")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from dbvio_runtime import Odometer  # noqa: E402
from dbvio_runtime.errors import (  # noqa: E402
    DbvioRuntimeError,
    ImuWindowError,
    InputError,
    NonFiniteInputError,
    StateError,
    TimestampError,
)
from dbvio_runtime.odometer import OdometerOptions  # noqa: E402
from runtime_streams import assert_same_state, make_stream  # noqa: E402

R0 = np.eye(3)
N_WARM = 6
#: some bad calls pass R_world_cam0 to step (deprecated, warns): its checks must still refuse
pytestmark = pytest.mark.filterwarnings(r"ignore:Odometer\.step\(R_world_cam0=\):DeprecationWarning")


@pytest.fixture(scope="module")
def stream():
    return make_stream(40, seed=11)


@pytest.fixture()
def warm(full, stream):
    """An odometer after N_WARM frames, and the stream."""
    odo = Odometer.from_dir(full[1], options=OdometerOptions(threads=1, max_gap_s=0.5))
    odo.reset(R_world_cam0=R0)
    for i in range(N_WARM):
        odo.step(stream.frames[i], stream.blocks[i], float(stream.frame_times_s[i]), stream.depths[i])
    return odo


def good_args(stream, i):
    return dict(frame=stream.frames[i], imu=stream.blocks[i], timestamp=float(stream.frame_times_s[i]),
                depth=stream.depths[i])


def bad_calls(stream):
    """(label, kwargs, expected error) for frame N_WARM."""
    i = N_WARM
    g = good_args(stream, i)
    blk, f = g["imu"], g["frame"]
    t_prev = float(stream.frame_times_s[i - 1])
    nan_imu = blk.copy()
    nan_imu[1, 3] = np.nan
    inf_imu = blk.copy()
    inf_imu[-1, 0] = np.inf
    dup_imu = blk.copy()
    dup_imu[2, 0] = dup_imu[1, 0]
    huge = blk.copy()
    huge[:, 4] = 1e30
    nan_depth = g["depth"].copy()
    return [
        ("frame float", dict(g, frame=f.astype(np.float32)), InputError),
        # grey uint8 (H, W) is accepted (replicated to RGB); grey of another dtype is not
        ("frame gray float", dict(g, frame=f[..., 0].astype(np.float32)), InputError),
        ("frame 4 channels", dict(g, frame=np.concatenate([f, f[..., :1]], -1)), InputError),
        ("frame other size", dict(g, frame=np.ascontiguousarray(f[:-2])), InputError),
        ("frame tiny", dict(g, frame=f[:4, :4]), InputError),
        ("frame as list", dict(g, frame=[[1, 2, 3]]), InputError),
        ("frame ragged", dict(g, frame=[[1, 2, 3], [4]]), InputError),
        ("imu ragged", dict(g, imu=[[1.0] * 7, [2.0] * 6]), InputError),
        ("imu None", dict(g, imu=None), InputError),
        ("imu wrong columns", dict(g, imu=blk[:, :6]), InputError),
        ("imu 1-D", dict(g, imu=blk[0]), InputError),
        ("imu strings", dict(g, imu=np.array([["a"] * 7])), InputError),
        ("imu complex", dict(g, imu=blk.astype(np.complex128)), InputError),
        ("imu NaN", dict(g, imu=nan_imu), NonFiniteInputError),
        ("imu Inf time", dict(g, imu=inf_imu), NonFiniteInputError),
        ("imu empty", dict(g, imu=np.empty((0, 7))), ImuWindowError),
        ("imu short", dict(g, imu=blk[:1]), ImuWindowError),
        ("imu duplicated stamps", dict(g, imu=dup_imu), TimestampError),
        ("imu backwards", dict(g, imu=blk[::-1].copy()), TimestampError),
        ("imu overlaps previous block", dict(g, imu=np.concatenate([stream.blocks[i - 1][-1:], blk])), TimestampError),
        ("imu absurd acc", dict(g, imu=huge), InputError),
        ("timestamp backwards", dict(g, timestamp=t_prev - 0.01), TimestampError),
        ("timestamp duplicated", dict(g, timestamp=t_prev), TimestampError),
        ("timestamp jump", dict(g, timestamp=t_prev + 5.0), TimestampError),
        ("timestamp NaN", dict(g, timestamp=float("nan")), NonFiniteInputError),
        ("timestamp string", dict(g, timestamp="1.0"), InputError),
        ("timestamp bool", dict(g, timestamp=True), InputError),
        ("frame out of order", dict(g, frame=stream.frames[i - 2], timestamp=float(stream.frame_times_s[i - 2]),
                                    imu=stream.blocks[i - 2]), TimestampError),
        ("depth missing", dict(g, depth=None), InputError),
        ("depth int", dict(g, depth=nan_depth.astype(np.int32)), InputError),
        ("depth wrong size", dict(g, depth=nan_depth[:-3]), InputError),
        ("R0 after start", dict(g, R_world_cam0=np.eye(3)), InputError),
    ]


@pytest.mark.parametrize("k", range(32))
def test_bad_call_raises_specific_error_and_keeps_state(warm, stream, full, k):
    calls = bad_calls(stream)
    assert len(calls) == 32
    label, kwargs, err = calls[k]
    before = warm.state()
    with pytest.raises(err):
        warm.step(**kwargs)
    assert_same_state(before, warm.state())
    # the next good step gives exactly what it gives without the bad call
    clean = Odometer.from_dir(full[1], options=OdometerOptions(threads=1, max_gap_s=0.5))
    clean.load_state(before)
    a = warm.step(**good_args(stream, N_WARM))
    b = clean.step(**good_args(stream, N_WARM))
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.attitude, b.attitude)


def test_imu_dropout_inside_the_interval_is_refused(full, stream):
    odo = Odometer.from_dir(full[1], options=OdometerOptions(threads=1, max_imu_gap_s=0.02))
    odo.reset(R_world_cam0=R0)
    for i in range(3):
        odo.step(**good_args(stream, i))
    before = odo.state()
    g = good_args(stream, 3)
    with pytest.raises(ImuWindowError, match="gap"):
        odo.step(**dict(g, imu=g["imu"][-2:]))  # ~40 ms without samples
    assert_same_state(before, odo.state())
    odo.step(**g)


def test_first_step_errors(full, stream):
    odo = Odometer.from_dir(full[1], options=OdometerOptions(threads=1))
    before = odo.state()
    for kwargs, err in [
        (dict(imu=np.empty((0, 7))), ImuWindowError),  # no time, no gravity
        (dict(imu=np.empty((0, 7)), timestamp=1.0), ImuWindowError),  # no gravity to align with
        (dict(imu=stream.blocks[0], R_world_cam0=np.ones((3, 3))), InputError),
        (dict(imu=stream.blocks[0], R_world_cam0=np.diag([1.0, 1.0, -1.0])), InputError),
        (dict(imu=np.column_stack([stream.blocks[0][:, :4], np.zeros((len(stream.blocks[0]), 3))])), InputError),
    ]:
        with pytest.raises(err):
            odo.step(stream.frames[0], depth=stream.depths[0], **kwargs)
        assert_same_state(before, odo.state())


def test_options_are_validated():
    for bad in (dict(max_gap_s=0), dict(max_gap_s=float("nan")), dict(edge_tolerance_s=-1.0),
                dict(max_imu_samples=1), dict(max_imu_gap_s=True)):
        with pytest.raises(InputError):
            OdometerOptions(**bad)


def test_load_state_refuses_foreign_or_malformed(warm, full):
    snap = warm.state()
    with pytest.raises(StateError):
        warm.load_state({"not": "a state"})
    with pytest.raises(StateError):
        warm.load_state(dataclasses.replace(snap, model_id="other"))
    bad_hidden = {k: v[:, :, :3] for k, v in snap.hidden.items()}
    with pytest.raises(StateError):
        warm.load_state(dataclasses.replace(snap, hidden=bad_hidden))
    assert_same_state(snap, warm.state())


# ------------------------------------------------------------------ property-based fuzzing
finite = st.floats(-1e6, 1e6, allow_nan=False)
weird_float = st.one_of(finite, st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.just(1e308))


@st.composite
def bad_step(draw, stream):
    """A (kwargs) for frame N_WARM with one or more random corruptions."""
    g = good_args(stream, N_WARM)
    kind = draw(st.sampled_from(["frame_shape", "frame_dtype", "imu_shape", "imu_values", "imu_rows",
                                 "imu_times", "timestamp", "depth", "garbage"]))
    if kind == "frame_shape":
        shape = draw(st.tuples(st.integers(0, 50), st.integers(0, 80), st.integers(0, 5)))
        if shape == g["frame"].shape:
            shape = (1, 1, 1)
        g["frame"] = np.zeros(shape, dtype=np.uint8)
    elif kind == "frame_dtype":
        dt = draw(st.sampled_from([np.float32, np.float64, np.int16, np.uint16, np.int64, bool]))
        g["frame"] = g["frame"].astype(dt)
    elif kind == "imu_shape":
        shape = draw(st.tuples(st.integers(0, 30), st.integers(0, 10)).filter(lambda s: s[1] != 7))
        g["imu"] = np.zeros(shape)
    elif kind == "imu_values":
        a = g["imu"].copy()
        r = draw(st.integers(0, a.shape[0] - 1))
        c = draw(st.integers(0, 6))
        v = draw(st.one_of(st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.just(1e300)))
        a[r, c] = v
        g["imu"] = a
    elif kind == "imu_rows":
        n = draw(st.integers(0, 1))
        g["imu"] = g["imu"][:n]
        # a single sample at the frame time cannot span the interval either way
    elif kind == "imu_times":
        a = g["imu"].copy()
        shift = draw(st.sampled_from(["shuffle", "duplicate", "late_start", "early_end"]))
        if shift == "shuffle":
            a = a[::-1].copy()
        elif shift == "duplicate":
            a[-1, 0] = a[-2, 0]
        elif shift == "late_start":
            a[:, 0] += draw(st.floats(0.2, 10.0))  # dropout > max_imu_gap_s
        else:
            a = a[: max(2, a.shape[0] // 3)]
            g["timestamp"] = float(g["timestamp"])
        g["imu"] = a
    elif kind == "timestamp":
        g["timestamp"] = draw(st.one_of(
            st.just(float(stream.frame_times_s[N_WARM - 1])),
            st.floats(-1e9, float(stream.frame_times_s[N_WARM - 1])),
            st.floats(float(stream.frame_times_s[N_WARM - 1]) + 0.6, 1e12),
            st.just(np.nan), st.just(np.inf), st.just(None) if False else st.just("t"),
        ))
    elif kind == "garbage":
        arg = draw(st.sampled_from(["frame", "imu", "depth", "timestamp"]))
        g[arg] = draw(st.sampled_from(["x", {}, [[1.0], [1.0, 2.0]], object(), b"\x00" * 7, 3 + 4j]))
    else:
        d = draw(st.sampled_from(["none", "int", "shape"]))
        g["depth"] = None if d == "none" else (g["depth"].astype(np.int64) if d == "int" else g["depth"][:5])
    return kind, g


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_bad_steps_leave_state_untouched(warm, stream, data):
    before = warm.state()
    try:
        n_bad = data.draw(st.integers(1, 3))
        for _ in range(n_bad):
            kind, kwargs = data.draw(bad_step(stream))
            with pytest.raises(DbvioRuntimeError):
                warm.step(**kwargs)
            assert_same_state(before, warm.state())
        # interleaved valid step: identical to a clean continuation
        r = warm.step(**good_args(stream, N_WARM))
        warm.load_state(before)
        r2 = warm.step(**good_args(stream, N_WARM))
        np.testing.assert_array_equal(r.pose, r2.pose)
    finally:
        warm.load_state(before)  # hypothesis reuses the fixture across examples
