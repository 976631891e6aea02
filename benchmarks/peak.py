"""Peak fp32 GEMM throughput of this machine: NumPy (BLAS) and an onnxruntime MatMul graph.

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
    import onnx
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
