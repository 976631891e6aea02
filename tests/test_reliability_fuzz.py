"""Property-based fuzzing of ``Odometer.step`` against a twin fed only the valid calls, and threads.

tests/test_odometer_bad_input.py fuzzes bad calls at one fixed frame.  Here hypothesis draws a
whole stream: before each valid frame, 0-3 bad calls built *relative to the current stream
position* (random shapes and dtypes, NaN/Inf anywhere, empty / huge IMU blocks, duplicated,
backwards or huge timestamps, IMU that misses the frame or has a dropout, garbage objects).
Every bad call must raise a :class:`DbvioRuntimeError` subclass and leave the state untouched;
every valid step must return **bit-identical** results to the twin's, which never saw a bad call.
"""

from __future__ import annotations

import copy
import threading

import numpy as np
import pytest

pytest.importorskip("torch")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from dbvio_runtime import Odometer  # noqa: E402
from dbvio_runtime.errors import DbvioRuntimeError  # noqa: E402
from dbvio_runtime.odometer import OdometerOptions  # noqa: E402
from runtime_streams import assert_same_state, make_stream  # noqa: E402

R0 = np.eye(3)
N_FRAMES = 14
#: the calls still pass R_world_cam0 to step (deprecated, warns): its checks are fuzzed too
pytestmark = pytest.mark.filterwarnings(r"ignore:Odometer\.step\(R_world_cam0=\):DeprecationWarning")
#: a dropout longer than this inside a frame interval is refused (the stream's own spacing is ~5 ms)
OPTIONS = OdometerOptions(threads=1, max_gap_s=0.5, max_imu_gap_s=0.02, max_imu_samples=5000)
COUNTS = {"examples": 0, "bad_calls": 0, "valid_steps": 0}
RESULT_FIELDS = ("index", "timestamp", "delta", "pose", "attitude", "rotvec", "trans")


@pytest.fixture(scope="module")
def stream():
    return make_stream(N_FRAMES, seed=21)


def valid_args(stream, i: int) -> dict:
    return dict(frame=stream.frames[i], imu=stream.blocks[i], timestamp=float(stream.frame_times_s[i]),
                depth=stream.depths[i], R_world_cam0=R0 if i == 0 else None)


@pytest.fixture(scope="module")
def base(full):
    """One loaded odometer; each example deep-copies it (sessions shared, state fresh)."""
    return Odometer.from_dir(full[1], options=OPTIONS)


@pytest.fixture(scope="module")
def twin(base, stream):
    """The reference: the valid calls only, in order (results and the final state)."""
    odo = copy.deepcopy(base)
    odo.reset()
    results = [odo.step(**valid_args(stream, i)) for i in range(N_FRAMES)]
    return results, odo.state()


def assert_same_result(a, b) -> None:
    for name in RESULT_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


# ------------------------------------------------------------------ bad-call strategies
_GARBAGE = st.sampled_from(["x", b"\x00" * 7, {}, set(), object(), 3 + 4j, [[1.0], [1.0, 2.0]], [[None] * 7]])


@st.composite
def bad_call(draw, stream, i: int):
    """``(kind, kwargs)``: a call for frame ``i`` that must be refused (valid ones never drawn)."""
    g = valid_args(stream, i)
    t = g["timestamp"]
    blk = g["imu"]
    first = i == 0
    t_prev = None if first else float(stream.frame_times_s[i - 1])
    kinds = ["frame_ndim", "frame_dtype", "imu_shape", "imu_dtype", "imu_nonfinite", "imu_huge_count",
             "imu_absurd", "imu_order", "time_nonfinite", "time_type", "garbage", "depth"]
    if not first:
        kinds += ["frame_size", "imu_empty", "imu_short", "imu_dropout", "imu_overlap", "time_not_after",
                  "time_jump", "time_huge", "r0_late", "frame_replay"]
    kind = draw(st.sampled_from(kinds))
    if kind == "frame_ndim":
        ndim = draw(st.sampled_from([0, 1, 2, 4]))
        g["frame"] = np.zeros(draw(st.tuples(*[st.integers(1, 9)] * ndim)), dtype=np.uint8)
    elif kind == "frame_dtype":
        dt = draw(st.sampled_from([np.int8, np.uint16, np.int32, np.float16, np.float32, np.float64, np.bool_,
                                   np.complex64, object]))
        g["frame"] = g["frame"].astype(dt)
    elif kind == "frame_size":  # the stream's size is fixed after the first frame
        h, w, _ = g["frame"].shape
        shape = draw(st.tuples(st.integers(0, 2 * h), st.integers(0, 2 * w)).filter(lambda s: s != (h, w)))
        g["frame"] = np.zeros(shape + (3,), dtype=np.uint8)
    elif kind == "imu_shape":
        shape = draw(st.one_of(st.tuples(st.integers(1, 20), st.integers(0, 12).filter(lambda c: c != 7)),
                               st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 7)),
                               st.tuples(st.integers(1, 8))))
        g["imu"] = np.zeros(shape)
    elif kind == "imu_dtype":
        dt = draw(st.sampled_from([np.bool_, np.complex128, object, "U3"]))
        g["imu"] = blk.astype(dt)
    elif kind == "imu_nonfinite":
        a = blk.copy()
        for _ in range(draw(st.integers(1, 3))):
            a[draw(st.integers(0, a.shape[0] - 1)), draw(st.integers(0, 6))] = draw(
                st.sampled_from([np.nan, np.inf, -np.inf]))
        g["imu"] = a
    elif kind == "imu_huge_count":  # more samples than max_imu_samples: a wedged driver
        n = OPTIONS.max_imu_samples + draw(st.integers(1, 3000))
        a = np.zeros((n, 7))
        a[:, 0] = np.linspace(t - 1.0, t, n)
        a[:, 6] = 9.81
        g["imu"] = a
    elif kind == "imu_absurd":
        a = blk.copy()
        col = draw(st.integers(1, 6))
        limit = OPTIONS.max_abs_gyro_rad_s if col <= 3 else OPTIONS.max_abs_acc_m_s2
        a[draw(st.integers(0, a.shape[0] - 1)), col] = draw(st.sampled_from([1, -1])) * draw(
            st.floats(limit * 1.01, 1e300))
        g["imu"] = a
    elif kind == "imu_order":
        a = blk.copy()
        how = draw(st.sampled_from(["reverse", "duplicate", "swap"]))
        if how == "reverse":
            a = a[::-1].copy()
        elif how == "duplicate":
            r = draw(st.integers(1, a.shape[0] - 1))
            a[r, 0] = a[r - 1, 0]
        else:
            r = draw(st.integers(1, a.shape[0] - 1))
            a[[r - 1, r]] = a[[r, r - 1]]
        g["imu"] = a
    elif kind == "imu_empty":
        g["imu"] = draw(st.sampled_from([np.empty((0, 7)), np.empty(0), []]))
    elif kind == "imu_short":  # the block stops well before the frame time
        n = draw(st.integers(1, max(1, blk.shape[0] // 3)))
        g["imu"] = blk[:n].copy()
    elif kind == "imu_dropout":  # samples missing inside the interval: a gap > max_imu_gap_s
        g["imu"] = np.concatenate([blk[:1], blk[-1:]]) if blk[-1, 0] - blk[0, 0] > OPTIONS.max_imu_gap_s \
            else blk[-1:]
    elif kind == "imu_overlap":  # re-delivers the previous block's last sample
        g["imu"] = np.concatenate([stream.blocks[i - 1][-draw(st.integers(1, 3)):], blk])
    elif kind == "time_nonfinite":
        g["timestamp"] = draw(st.sampled_from([np.nan, np.inf, -np.inf, np.float64(np.nan)]))
    elif kind == "time_type":
        g["timestamp"] = draw(st.sampled_from(["1.0", True, np.bool_(True), [t], np.array([t]), 1 + 0j, b"1"]))
    elif kind == "time_not_after":
        g["timestamp"] = draw(st.one_of(st.just(t_prev), st.floats(-1e18, t_prev)))
    elif kind == "time_jump":
        g["timestamp"] = t_prev + OPTIONS.max_gap_s + draw(st.floats(1e-6, 1e3))
    elif kind == "time_huge":
        g["timestamp"] = draw(st.floats(1e9, 1.7e308))
    elif kind == "r0_late":
        g["R_world_cam0"] = np.eye(3)
    elif kind == "frame_replay":  # the previous frame and block again (out of order)
        g.update(valid_args(stream, i - 1), R_world_cam0=None)
    elif kind == "garbage":
        g[draw(st.sampled_from(["frame", "imu", "timestamp", "depth"]))] = draw(_GARBAGE)
        if first and g["R_world_cam0"] is not None and draw(st.booleans()):
            g["R_world_cam0"] = draw(st.sampled_from([np.ones((3, 3)), np.diag([1.0, 1.0, -1.0]), "R", np.eye(4)]))
    else:  # depth (this model uses DGF)
        d = g["depth"]
        g["depth"] = draw(st.sampled_from([None, d.astype(np.int32), d[:-3], d[:4, :4], d[None], d.astype(bool)]))
    return kind, g


# ------------------------------------------------------------------ the property
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                    HealthCheck.too_slow])
@given(data=st.data())
def test_bad_calls_interleaved_with_valid_steps_match_a_twin_that_never_saw_them(base, twin, stream, data):
    ref_results, ref_state = twin
    odo = copy.deepcopy(base)
    odo.reset()
    n = data.draw(st.integers(2, N_FRAMES), label="frames")
    COUNTS["examples"] += 1
    for i in range(n):
        for _ in range(data.draw(st.integers(0, 3), label=f"bad calls before frame {i}")):
            kind, kwargs = data.draw(bad_call(stream, i), label="bad call")
            before = odo.state()
            with pytest.raises(DbvioRuntimeError):
                odo.step(**kwargs)
            assert_same_state(before, odo.state())
            COUNTS["bad_calls"] += 1
        assert_same_result(odo.step(**valid_args(stream, i)), ref_results[i])
        COUNTS["valid_steps"] += 1
    if n == N_FRAMES:
        assert_same_state(odo.state(), ref_state)


# ------------------------------------------------------------------ threads
def _run(odo, s):
    odo.reset(R_world_cam0=R0)
    out = []
    for i in range(len(s.frames)):
        out.append(odo.step(s.frames[i], s.blocks[i], float(s.frame_times_s[i]), s.depths[i]))
    return out


@pytest.mark.parametrize("share_sessions", [False, True], ids=["own_sessions", "shared_sessions"])
def test_four_odometers_in_four_threads_match_running_alone(full, base, share_sessions):
    """The documented contract: one Odometer per thread.  onnxruntime sessions may be shared
    (``copy.deepcopy`` of an odometer shares them, state is copied): results stay bit-identical."""
    streams = [make_stream(25, seed=s) for s in (31, 32, 33, 34)]
    alone = [_run(Odometer.from_dir(full[1], options=OPTIONS), s) for s in streams]

    def make():
        if share_sessions:
            o = copy.deepcopy(base)
            o.reset()
            return o
        return Odometer.from_dir(full[1], options=OPTIONS)

    odos = [make() for _ in streams]
    if share_sessions:
        assert all(o.sessions[n] is g for o in odos for n, g in base.sessions.items())
    out: dict[int, list] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(len(streams))

    def work(k: int) -> None:
        try:
            barrier.wait()
            res = []
            for rep in range(2):  # twice, with a reset: the second pass must repeat the first
                odos[k].reset()
                res.append(_run(odos[k], streams[k]))
            out[k] = res
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(streams))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    for k in range(len(streams)):
        for rep in range(2):
            for a, b in zip(out[k][rep], alone[k]):
                assert_same_result(a, b)


def test_distinct_streams_give_distinct_results(full, base):
    """The thread test is not vacuous: the four streams really give four different trajectories."""
    poses = [_run(Odometer.from_dir(full[1], options=OPTIONS), make_stream(25, seed=s))[-1].pose
             for s in (31, 32)]
    assert np.abs(poses[0] - poses[1]).max() > 1e-6


@pytest.fixture(autouse=True, scope="module")
def _print_counts():
    """Totals for the issue's closing note (shown with ``pytest -s``)."""
    yield
    print(f"\n[reliability] odometer fuzz: {COUNTS['examples']} streams, {COUNTS['bad_calls']} bad calls "
          f"refused with the state intact, {COUNTS['valid_steps']} valid steps bit-identical to the twin")
