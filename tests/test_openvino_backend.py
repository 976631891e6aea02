"""The OpenVINO backend (dbvio_runtime.openvino_backend): same outputs as onnxruntime, same checks.

Tolerances.  fp32: both backends compute in fp32 and differ only in summation order, FMA
contraction and kernel blocking; over the encoders' nine convolutions that is a few ulp of
the output scale (measured 8e-6 of outputs of magnitude 7 here, ~1e-6 relative).  The bound
``1e-5 + 1e-4 * max|ref|`` leaves two orders of magnitude for other CPUs and still fails bf16
(OpenVINO's default precision on bf16 CPUs: ~1e-2 relative), which the bf16 test checks.
int8: both run the same QDQ arithmetic (uint8 activations, per-channel int8 weights), but
kernels may round an intermediate differently by one quantisation step; the bound (5 % of the
output scale) is a quarter of the int8-vs-fp32 bound of tests/test_export.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import threading
import time

import numpy as np
import pytest

ov = pytest.importorskip("openvino")

from dbvio_runtime.errors import DbvioRuntimeError, ManifestError, ModelIntegrityError  # noqa: E402
from dbvio_runtime.manifest import Manifest, TensorSpec  # noqa: E402
from dbvio_runtime.openvino_backend import (  # noqa: E402
    PROVIDERS,
    OpenVinoNotInstalledError,
    OpenVinoSession,
    OpenVinoUnsupportedGraphError,
    load_openvino_sessions,
    open_openvino_graph,
)
from dbvio_runtime.options import OdometerOptions  # noqa: E402
from dbvio_runtime.sessions import GraphSession  # noqa: E402

PER_SESSION_ARENA = OdometerOptions(memory_arena="session")

FP32_RTOL, FP32_ATOL = 1e-4, 1e-5
INT8_RTOL = 0.05


def _chain_inputs(manifest: Manifest, seed: int = 0) -> list[tuple]:
    """Per graph, in order: (spec, feeds, onnxruntime outputs); later graphs read earlier outputs."""
    rng = np.random.default_rng(seed)
    env: dict[str, np.ndarray] = {}
    out = []
    for g in manifest.graphs:
        for t in g.inputs:
            if t.name not in env:
                shape = [1 if d == "batch" else d for d in t.shape]
                env[t.name] = (rng.standard_normal(shape) * 0.5).astype(np.float32)
        ref = GraphSession(g, manifest.verified_path(g), PER_SESSION_ARENA, threads=1).run(env)
        out.append((g, {t.name: env[t.name] for t in g.inputs}, ref))
        env.update(ref)
    return out


def _bound(ref: np.ndarray, rtol: float, atol: float) -> float:
    return atol + rtol * float(np.abs(ref).max())


@pytest.fixture(scope="module")
def fp32(full):
    return Manifest.load(full[1])


@pytest.fixture(scope="module")
def int8_qdq(full, tmp_path_factory):
    """The tiny model's int8 folder with every conv a QDQ Conv (what OpenVINO reads everywhere)."""
    from dbvio_export.quantize import export_int8

    root = full[1]
    dest = tmp_path_factory.mktemp("ov_int8") / "int8_qdq"
    export_int8(root, json.loads((root / "manifest.json").read_text()), conv_gemm=False, dest=dest)
    return Manifest.load(dest)


def test_every_fp32_graph_agrees_with_onnxruntime(fp32):
    for g, feeds, ref in _chain_inputs(fp32):
        s = open_openvino_graph(fp32, g, threads=1)
        assert s.spec is g and s.providers == PROVIDERS
        assert s.input_names == [t.name for t in g.inputs] and s.output_names == [t.name for t in g.outputs]
        got = s.run(feeds)
        assert list(got) == s.output_names
        for n, r in ref.items():
            assert got[n].dtype == np.float32 and got[n].shape == r.shape, (g.name, n)
            diff = float(np.abs(got[n] - r).max())
            assert diff <= _bound(r, FP32_RTOL, FP32_ATOL), (g.name, n, diff, float(np.abs(r).max()))


def test_fp32_tolerance_catches_bf16(fp32):
    """The fp32 bound is tight: the same graph compiled in bf16 (OpenVINO's default on bf16 CPUs) fails it."""
    import openvino.properties.hint as hints

    core = ov.Core()
    if "BF16" not in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        pytest.skip("this CPU has no bf16: OpenVINO's default is fp32 here")
    g, feeds, ref = _chain_inputs(fp32)[0]
    assert g.name == "rgb_encoder"
    model = core.read_model(str(fp32.verified_path(g)))
    model.reshape({p: ov.PartialShape([1, *list(p.get_partial_shape())[1:]]) for p in model.inputs})
    bf16 = core.compile_model(model, "CPU", {hints.inference_precision: ov.Type.bf16})
    out = bf16(feeds)[0]
    (name, r), = ref.items()
    assert float(np.abs(out - r).max()) > _bound(r, FP32_RTOL, FP32_ATOL)


def test_int8_qdq_folder_runs_and_is_close_to_onnxruntime_int8(int8_qdq):
    assert int8_qdq.precision == "int8"
    for g, feeds, ref in _chain_inputs(int8_qdq, seed=1):
        got = open_openvino_graph(int8_qdq, g, threads=1).run(feeds)
        for n, r in ref.items():
            diff = float(np.abs(got[n] - r).max())
            assert np.isfinite(got[n]).all() and diff <= _bound(r, INT8_RTOL, 1e-4), (g.name, n, diff)


def test_odometer_on_openvino_sessions_matches_onnxruntime(full):
    """The shipped step (state, schedule, two graphs side by side) over OpenVINO sessions."""
    from runtime_streams import make_stream, run_odometer

    from dbvio_runtime.odometer import Odometer, OdometerOptions, load_sessions

    m = Manifest.load(full[1])
    # the reference is onnxruntime on every graph (the default, "auto", may pick OpenVINO per graph)
    opts = OdometerOptions(threads=2, graph_cache=None, keep_trajectory=False, backend="onnxruntime")
    stream = make_stream(n_frames=12, hw=(m.input_height, m.input_width), seed=3)
    ort = Odometer(m, load_sessions(m, opts), opts)
    assert all(p != PROVIDERS for p in ort.providers.values())
    ref = run_odometer(ort, stream)
    ovs = load_openvino_sessions(m, opts)
    odo = Odometer(m, ovs, opts)
    assert set(odo.providers.values()) == {PROVIDERS}
    got = run_odometer(odo, stream)
    for a, b in zip(ref[1:], got[1:]):
        np.testing.assert_allclose(b.delta, a.delta, atol=1e-4)  # 11 recurrent steps: a few ulp each
    # the plan is onnxruntime's: the encoders share the two cores, the small graphs get one thread
    assert ovs["rgb_encoder"].threads == ovs["depth_encoder"].threads == 1 and ovs["branch_rot"].threads == 1
    # backends mixed graph by graph: OpenVINO encoders, onnxruntime for the rest
    mixed = {**load_sessions(m, opts), **load_openvino_sessions(m, opts, graphs=("rgb_encoder", "depth_encoder"))}
    odo = Odometer(m, mixed, opts)
    assert odo.providers["rgb_encoder"] == PROVIDERS and odo.providers["branch_rot"] != PROVIDERS
    for a, b in zip(ref[1:], run_odometer(odo, stream)[1:]):
        np.testing.assert_allclose(b.delta, a.delta, atol=1e-4)
    with pytest.raises(ManifestError, match="no_such_graph"):
        load_openvino_sessions(m, opts, graphs=("no_such_graph",))


def test_concurrent_calls_on_one_session_give_the_same_outputs(fp32):
    g, feeds, _ = _chain_inputs(fp32)[0]
    s = open_openvino_graph(fp32, g, threads=1)
    want = s.run(feeds)
    results: list = []
    errors: list = []

    def worker() -> None:
        try:
            for _ in range(20):
                results.append(s.run(feeds))
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == 60
    for r in results:
        for n in want:
            np.testing.assert_array_equal(r[n], want[n])
    r1, r2 = s.run(feeds), s.run(feeds)  # outputs are fresh arrays, not views of OpenVINO's buffers
    assert all(not np.shares_memory(r1[n], r2[n]) for n in r1)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="thread affinity is Linux-only")
def test_side_by_side_sessions_leave_the_calling_threads_free(fp32):
    """CPU pinning is off: a one-thread OpenVINO graph runs in the thread that calls it, and
    pinned, OpenVINO binds that thread, during the call, to a core it picks per model -- on the
    2-core VM both encoders' threads ran on core 0.  The threads' affinity is sampled *while*
    they run (OpenVINO restores it afterwards); with ``ENABLE_CPU_PINNING`` on, this sampler
    sees ``{0}`` (checked by hand)."""
    allowed = os.sched_getaffinity(0)
    chain = {g.name: feeds for g, feeds, _ in _chain_inputs(fp32)}
    sessions = {n: open_openvino_graph(fp32, fp32.graph(n), threads=1) for n in ("rgb_encoder", "depth_encoder")}
    tids: list[int] = []
    done = threading.Event()
    samples: list[set] = []

    def worker(name: str) -> None:
        tids.append(threading.get_native_id())
        for _ in range(100):
            sessions[name].run(chain[name])

    def sampler() -> None:
        while not done.is_set():
            for tid in list(tids):
                try:
                    samples.append(os.sched_getaffinity(tid))
                except OSError:  # the worker has just exited
                    pass
            time.sleep(0.0002)

    threads = [threading.Thread(target=worker, args=(n,)) for n in sessions]
    probe = threading.Thread(target=sampler)
    probe.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    probe.join()
    assert len(samples) > 10
    assert all(a == allowed for a in samples), {frozenset(a) for a in samples}


@pytest.mark.parametrize("change", ["input_name", "output_name", "input_shape", "output_shape", "dtype", "extra"])
def test_wrong_io_raises(fp32, change):
    g = fp32.graph("branch_rot")
    ins, outs = list(g.inputs), list(g.outputs)
    if change == "input_name":
        ins[0] = dataclasses.replace(ins[0], name="nope")
    elif change == "output_name":
        outs[0] = dataclasses.replace(outs[0], name="nope")
    elif change == "input_shape":
        ins[0] = dataclasses.replace(ins[0], shape=("batch", ins[0].shape[1] + 1))
    elif change == "output_shape":
        outs[0] = dataclasses.replace(outs[0], shape=("batch", 4))
    elif change == "dtype":
        ins[0] = dataclasses.replace(ins[0], dtype="float16")
    else:
        ins.append(TensorSpec("extra", ("batch", 3)))
    bad = dataclasses.replace(g, inputs=tuple(ins), outputs=tuple(outs))
    with pytest.raises(ManifestError, match="branch_rot"):
        OpenVinoSession(bad, fp32.graph_path(g), threads=1)


def test_ir_cache_builds_once_matches_the_onnx_session_and_drops_the_weight_pages(int8_qdq, tmp_path):
    """With a graph cache the session compiles from a batch-fixed IR saved once (a second session reads it
    back, untouched), gives the ONNX-compiled session's outputs, and drops the mapped .bin pages after compiling."""
    from dbvio_runtime.openvino_backend import IrCache

    g = int8_qdq.graph("rgb_encoder")
    feeds = {t.name: np.random.default_rng(1).standard_normal([1 if d == "batch" else d for d in t.shape])
             .astype(np.float32) for t in g.inputs}
    ref = open_openvino_graph(int8_qdq, g, threads=1).run(feeds)
    first = open_openvino_graph(int8_qdq, g, threads=1, ir_cache=tmp_path / "ir")
    entry = IrCache(tmp_path / "ir").lookup(g, 1)
    assert first.source == "ir" and entry is not None and entry.with_suffix(".bin").stat().st_size > 0
    stamp = {f.name: f.stat().st_mtime_ns for f in (tmp_path / "ir").iterdir()}
    assert sorted(stamp) == sorted(entry.with_suffix(x).name for x in (".bin", ".json", ".xml"))  # no temp left
    second = open_openvino_graph(int8_qdq, g, threads=1, ir_cache=tmp_path / "ir")
    assert {f.name: f.stat().st_mtime_ns for f in (tmp_path / "ir").iterdir()} == stamp  # read back, not rebuilt
    if sys.platform.startswith("linux"):
        assert second.released_bytes >= entry.with_suffix(".bin").stat().st_size // 2
    for s in (first, second):  # after the pages were dropped the weights still read right
        for k, v in s.run(feeds).items():
            np.testing.assert_allclose(v, ref[k], rtol=0, atol=_bound(ref[k], FP32_RTOL, FP32_ATOL))


def test_ir_cache_rebuilds_a_damaged_entry_and_falls_back_when_unwritable(fp32, tmp_path):
    from dbvio_runtime.openvino_backend import IrCache

    g = fp32.graph("inertial_raw")
    s = open_openvino_graph(fp32, g, threads=1, ir_cache=tmp_path / "ir")
    entry = IrCache(tmp_path / "ir").lookup(g, 1)
    # a flipped weight byte, in a new file: ``s`` maps the old one, and OpenVINO reads some constants
    # (this graph's MatMul weights) from the mapping at run time, so an in-place edit would change ``s`` too
    damaged = bytearray(entry.with_suffix(".bin").read_bytes())
    damaged[0] ^= 0xFF
    (tmp_path / "damaged.bin").write_bytes(bytes(damaged))
    os.replace(tmp_path / "damaged.bin", entry.with_suffix(".bin"))
    assert IrCache(tmp_path / "ir").lookup(g, 1) is None
    again = open_openvino_graph(fp32, g, threads=1, ir_cache=tmp_path / "ir")
    assert again.source == "ir" and IrCache(tmp_path / "ir").lookup(g, 1) == entry
    feeds = {t.name: np.ones([1 if d == "batch" else d for d in t.shape], np.float32) for t in g.inputs}
    for k, v in again.run(feeds).items():
        np.testing.assert_array_equal(v, s.run(feeds)[k])
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    with pytest.warns(RuntimeWarning, match="IR cache"):
        fallback = open_openvino_graph(fp32, g, threads=1, ir_cache=blocked / "ir")
    assert fallback.source == "onnx"


def test_ir_cache_does_not_hide_a_manifest_that_disagrees_with_the_graph(fp32, tmp_path):
    g = fp32.graph("branch_rot")
    open_openvino_graph(fp32, g, threads=1, ir_cache=tmp_path / "ir")
    for bad in (dataclasses.replace(g, inputs=(dataclasses.replace(g.inputs[0], name="nope"), *g.inputs[1:])),
                dataclasses.replace(g, inputs=tuple(dataclasses.replace(t, shape=(1, *t.shape[1:])) for t in g.inputs))):
        with pytest.raises(ManifestError, match="branch_rot"):
            OpenVinoSession(bad, fp32.graph_path(g), threads=1, ir_cache=tmp_path / "ir")


def test_fixed_batch_in_the_manifest_where_the_graph_has_a_symbolic_one_raises(fp32):
    g = fp32.graph("visual_fusion")
    bad = dataclasses.replace(g, inputs=tuple(dataclasses.replace(t, shape=(1, *t.shape[1:])) for t in g.inputs))
    with pytest.raises(ManifestError, match="shape"):
        OpenVinoSession(bad, fp32.graph_path(g))


def test_missing_and_garbage_files_raise_integrity_errors(fp32, tmp_path):
    g = fp32.graph("inertial_raw")
    with pytest.raises(ModelIntegrityError, match="missing"):
        OpenVinoSession(g, tmp_path / "absent.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x07 this is not a protobuf" * 10)
    with pytest.raises(ModelIntegrityError, match="inertial_raw"):
        OpenVinoSession(g, junk)
    # through the manifest: the sha256 is checked before OpenVINO reads anything
    bad = dataclasses.replace(g, sha256="0" * 64)
    with pytest.raises(ModelIntegrityError, match="sha256"):
        open_openvino_graph(fp32, bad)


def _one_op_graph(path, op: str, domain: str) -> None:
    import onnx
    from onnx import TensorProto, helper

    node = helper.make_node(op, ["x"], ["y"], domain=domain)
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 3])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid(domain, 1)]),
              str(path))


def test_operator_openvino_lacks_raises_a_skippable_error(tmp_path):
    from dbvio_runtime.manifest import GraphSpec

    path = tmp_path / "contrib.onnx"
    _one_op_graph(path, "NoSuchContribOp", "com.microsoft")
    spec = GraphSpec("g", "contrib.onnx", "0" * 64, 17, (TensorSpec("x", ("batch", 3)),),
                     (TensorSpec("y", ("batch", 3)),))
    with pytest.raises(OpenVinoUnsupportedGraphError) as ei:
        OpenVinoSession(spec, path)
    assert ei.value.ops == ("com.microsoft.NoSuchContribOp",) and "NoSuchContribOp" in str(ei.value)
    assert isinstance(ei.value, DbvioRuntimeError) and not isinstance(ei.value, ModelIntegrityError)


def test_lowered_int8_convs_load_or_raise_the_skippable_error(int8_qdq, tmp_path):
    """export/conv_gemm.py's graphs use onnxruntime's contrib MatMulIntegerToFloat: OpenVINO
    2026.5 reads them (then they must agree with onnxruntime); a release that cannot must say so."""
    import onnx

    from dbvio_export.conv_gemm import lower_qdq_convs
    from dbvio_runtime.manifest import sha256_file

    g = int8_qdq.graph("rgb_encoder")
    lowered, *_ = lower_qdq_convs(onnx.load(str(int8_qdq.graph_path(g))), min_in_channels=1, min_macs=0)
    assert any(n.op_type == "MatMulIntegerToFloat" for n in lowered.graph.node)
    path = tmp_path / "rgb_lowered.onnx"
    onnx.save(lowered, str(path))
    spec = dataclasses.replace(g, file=path.name, sha256=sha256_file(path))
    feeds = {"rgb_pair": (np.random.default_rng(4).random((1, 6, int8_qdq.input_height, int8_qdq.input_width)) - 0.5)
             .astype(np.float32)}
    try:
        s = OpenVinoSession(spec, path, threads=1)
    except OpenVinoUnsupportedGraphError as e:
        assert "MatMulIntegerToFloat" in str(e)
        return
    ref = GraphSession(spec, path, PER_SESSION_ARENA, threads=1).run(feeds)["rgb_features"]
    got = s.run(feeds)["rgb_features"]
    assert float(np.abs(got - ref).max()) <= _bound(ref, INT8_RTOL, 1e-4)


def test_without_openvino_the_error_names_the_extra(fp32, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    g = fp32.graph("inertial_raw")
    with pytest.raises(OpenVinoNotInstalledError, match=r"pip install dbvio-runtime\[openvino\]") as ei:
        OpenVinoSession(g, fp32.graph_path(g))
    assert isinstance(ei.value, ImportError) and isinstance(ei.value, ManifestError)
    from dbvio_runtime import openvino_backend

    assert openvino_backend.available() is False


def test_threads_are_validated(fp32):
    g = fp32.graph("inertial_raw")
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError):
            OpenVinoSession(g, fp32.graph_path(g), threads=bad)


def test_per_graph_benchmark_times_both_backends(full):
    from benchmarks.openvino_graphs import measure, render

    res = measure(full[1], repeats=1, threads=(1,))
    fp32 = res["medians_ms"]["fp32"]
    assert {"rgb_encoder", "branch_rot", "encoders_side_by_side"} <= set(fp32)
    assert all(d[th][be] > 0 for d in fp32.values() for th in d for be in ("ort", "openvino"))
    assert all(v["max_abs_diff"] <= _bound(np.array(v["max_abs_output"]), FP32_RTOL, FP32_ATOL)
               for k, v in res["diffs"].items() if k.startswith("fp32/"))
    assert "rgb_encoder" in render(res)
