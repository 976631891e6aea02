"""Peak fp32 and int8 GEMM throughput of this machine: NumPy (BLAS), onnxruntime, OpenVINO.

The compute floor of a step is its FLOPs divided by this peak; the best over a few square
sizes is taken (small sizes do not fill the FMA units, very large ones fall out of cache).
NumPy's BLAS uses its own thread count (OPENBLAS_NUM_THREADS / all cores by default);
onnxruntime uses ``threads`` intra-op threads -- on a 2-core machine both use 2.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .timing import time_call


@dataclass(frozen=True)
class PeakGemm:
    """Best GFLOP/s per backend and size; ``peak_gflops`` is the best of all."""

    numpy_gflops: dict[int, float] = field(default_factory=dict)
    ort_gflops: dict[int, float] = field(default_factory=dict)
    threads: int | None = None

    @property
    def peak_gflops(self) -> float:
        return max([*self.numpy_gflops.values(), *self.ort_gflops.values()])

    def to_dict(self) -> dict:
        return {"numpy_gflops": {str(k): round(v, 1) for k, v in self.numpy_gflops.items()},
                "ort_gflops": {str(k): round(v, 1) for k, v in self.ort_gflops.items()},
                "peak_gflops": round(self.peak_gflops, 1), "threads": self.threads,
                "numpy_blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default (all cores)")}


def _best_gflops(fn, n: int, repeats: int) -> float:
    fn()
    best = min(time_call(fn) for _ in range(repeats))
    return 2.0 * n ** 3 / best / 1e9


def _ort_matmul_session(n: int, threads: int | None):
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    b = numpy_helper.from_array(np.random.default_rng(1).random((n, n), dtype=np.float32), "B")
    graph = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "gemm_probe",
                              [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n])],
                              [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])], [b])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def measure_peak_gemm(sizes: tuple[int, ...] = (512, 1024, 2048), repeats: int = 5,
                      threads: int | None = None, with_ort: bool = True) -> PeakGemm:
    """Best-of-``repeats`` fp32 GEMM GFLOP/s for each size, NumPy and onnxruntime."""
    rng = np.random.default_rng(0)
    np_res, ort_res = {}, {}
    for n in sizes:
        a = rng.random((n, n), dtype=np.float32)
        b = rng.random((n, n), dtype=np.float32)
        np_res[n] = _best_gflops(lambda: a @ b, n, repeats)
        if with_ort:
            s = _ort_matmul_session(n, threads)
            ort_res[n] = _best_gflops(lambda: s.run(None, {"A": a}), n, repeats)
    return PeakGemm(np_res, ort_res, threads)


def _int8_matmul_model(n: int):
    """``C = MatMulInteger(A uint8, B int8 7-bit)``: the u8 x s8 product every int8 graph of ours runs."""
    from onnx import TensorProto, helper, numpy_helper

    w = np.random.default_rng(2).integers(-64, 65, size=(n, n), dtype=np.int8)
    graph = helper.make_graph([helper.make_node("MatMulInteger", ["A", "B"], ["C"])], "int8_gemm_probe",
                              [helper.make_tensor_value_info("A", TensorProto.UINT8, [n, n])],
                              [helper.make_tensor_value_info("C", TensorProto.INT32, [n, n])],
                              [numpy_helper.from_array(w, "B")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)
    return model


def _qdq_matmul_model(n: int):
    """The same product as QDQ (Quantize/Dequantize around a float MatMul): the form OpenVINO turns
    into its int8 kernel (its ONNX reader runs ``MatMulInteger`` in a slow reference path)."""
    from onnx import TensorProto, helper, numpy_helper

    w = np.random.default_rng(2).integers(-64, 65, size=(n, n), dtype=np.int8)
    inits = [numpy_helper.from_array(w, "Wq"), numpy_helper.from_array(np.array(0.01, np.float32), "ws"),
             numpy_helper.from_array(np.array(0, np.int8), "wz"), numpy_helper.from_array(np.array(0.02, np.float32), "xs"),
             numpy_helper.from_array(np.array(128, np.uint8), "xz")]
    nodes = [helper.make_node("QuantizeLinear", ["X", "xs", "xz"], ["Xq"]),
             helper.make_node("DequantizeLinear", ["Xq", "xs", "xz"], ["Xd"]),
             helper.make_node("DequantizeLinear", ["Wq", "ws", "wz"], ["Wd"]),
             helper.make_node("MatMul", ["Xd", "Wd"], ["Y"])]
    graph = helper.make_graph(nodes, "int8_qdq_gemm_probe", [helper.make_tensor_value_info("X", TensorProto.FLOAT, [n, n])],
                              [helper.make_tensor_value_info("Y", TensorProto.FLOAT, [n, n])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)
    return model


@dataclass(frozen=True)
class PeakInt8Gemm:
    """Best int8 GOP/s (2 ops per multiply-accumulate) per backend and size."""

    ort_gops: dict[int, float] = field(default_factory=dict)
    openvino_gops: dict[int, float] = field(default_factory=dict)
    threads: int | None = None
    openvino_error: str | None = None

    @property
    def peak_gops(self) -> float:
        return max([*self.ort_gops.values(), *self.openvino_gops.values()])

    def to_dict(self) -> dict:
        return {"ort_gops": {str(k): round(v, 1) for k, v in self.ort_gops.items()},
                "openvino_gops": {str(k): round(v, 1) for k, v in self.openvino_gops.items()},
                "peak_gops": round(self.peak_gops, 1), "threads": self.threads,
                "openvino_error": self.openvino_error}


def measure_peak_int8_gemm(sizes: tuple[int, ...] = (512, 1024, 2048), repeats: int = 5,
                           threads: int | None = None) -> PeakInt8Gemm:
    """Best-of-``repeats`` u8 x s8 GEMM GOP/s: onnxruntime's MLAS QGEMM (``MatMulInteger``), and
    OpenVINO's int8 kernel (the QDQ form) where openvino is installed."""
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    ort_res, ov_res, ov_err = {}, {}, None
    for n in sizes:
        a = rng.integers(0, 256, size=(n, n), dtype=np.uint8)
        model = _int8_matmul_model(n)
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
        s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        ort_res[n] = _best_gflops(lambda: s.run(None, {"A": a}), n, repeats)
        try:
            import openvino as ov

            core = ov.Core()
            cfg = {"INFERENCE_NUM_THREADS": threads} if threads else {}
            compiled = core.compile_model(core.read_model(_qdq_matmul_model(n).SerializeToString(), b""), "CPU", cfg)
            req = compiled.create_infer_request()
            x = rng.standard_normal((n, n)).astype(np.float32)
            ov_res[n] = _best_gflops(lambda: req.infer({0: x}), n, repeats)
        except Exception as e:  # not installed, or no int8 kernel for this graph
            ov_err = f"{type(e).__name__}: {str(e)[:200]}"
    return PeakInt8Gemm(ort_res, ov_res, threads, ov_err)
