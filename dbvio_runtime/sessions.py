"""onnxruntime session adapter: build a session from verified bytes, check it, run it.

onnxruntime is imported here, lazily, so ``import dbvio_runtime`` stays fast and a machine
without it can still read manifests.  Sessions are built from the very bytes whose sha256
was checked (no second read of the file), with all graph optimisations on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import ManifestError, ModelIntegrityError
from .manifest import GraphSpec, check_session_io

DEFAULT_PROVIDERS = ("CPUExecutionProvider",)


def _ort() -> Any:
    try:
        import onnxruntime
    except ImportError as e:  # pragma: no cover - packaging error
        raise ManifestError("onnxruntime is not installed: pip install onnxruntime") from e
    return onnxruntime


def session_options(threads: int | None = None, spin: bool = True) -> Any:
    """ORT_ENABLE_ALL; ``threads`` caps intra-op threads (inter-op 1: the graphs are sequential).

    ``spin=False`` stops the session's idle worker threads from busy-waiting: every graph has
    its own pool, and on a 2-core CPU a pool spinning after its graph finished steals the
    cores the next graph needs.
    """
    ort = _ort()
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int or None, got {threads!r}")
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


class GraphSession:
    """One ONNX graph: ``run(feeds) -> {output name: array}`` with the manifest's names."""

    def __init__(self, spec: GraphSpec, model_bytes: bytes, providers: Sequence[str] | None = None,
                 threads: int | None = None, spin: bool = True):
        ort = _ort()
        self.spec = spec
        try:
            self.session = ort.InferenceSession(
                model_bytes, sess_options=session_options(threads, spin),
                providers=list(providers) if providers else list(DEFAULT_PROVIDERS),
            )
        except Exception as e:  # onnxruntime raises its own (Fail, InvalidGraph, ...) for bad files
            raise ModelIntegrityError(f"graph {spec.name!r}: {spec.file!r} is not a loadable ONNX graph: {e}") from e
        check_session_io(spec, self.session)
        self.input_names = [t.name for t in spec.inputs]
        self.output_names = [t.name for t in spec.outputs]
        #: the providers onnxruntime really gave us (it silently falls back to CPU)
        self.providers = tuple(self.session.get_providers())

    def run(self, env: Mapping[str, NDArray[np.float32]]) -> dict[str, NDArray[np.float32]]:
        """Feed this graph's inputs from ``env`` (contiguous float32 arrays are passed without copies)."""
        feeds = {n: env[n] for n in self.input_names}
        outs = self.session.run(self.output_names, feeds)
        return dict(zip(self.output_names, outs))
