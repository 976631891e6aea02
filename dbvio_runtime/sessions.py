"""onnxruntime session adapter: build a session from a verified graph, check it, run it.

onnxruntime is imported here, lazily, so ``import dbvio_runtime`` stays fast and a machine
without it can still read manifests.  Sessions are built from the sha256-checked file (or
bytes), with all graph optimisations on -- or from the graph's cached optimised form
(:mod:`dbvio_runtime.ort_cache`) with the passes off, which is the same graph for less memory.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import ManifestError, ModelIntegrityError
from .manifest import GraphSpec, Manifest, check_session_io

DEFAULT_PROVIDERS = ("CPUExecutionProvider",)


def _ort() -> Any:
    try:
        import onnxruntime
    except ImportError as e:  # pragma: no cover - packaging error
        raise ManifestError("onnxruntime is not installed: pip install onnxruntime") from e
    return onnxruntime


#: how sessions get activation memory (``OdometerOptions.memory_arena``)
ARENA_MODES = ("shared", "session", "off")
_shared_arena_lock = threading.Lock()
_shared_arena_ready = False


def _register_shared_arena() -> None:
    """One CPU arena in onnxruntime's process environment for every session that opts in.

    Why: per-session arenas each keep their graph's activation high-water mark (the sum over
    seven graphs), and no arena at all lets glibc fragment the large per-run buffers (RSS
    wandered by ~70 MB over 300 paper-size steps).  One shared arena that grows by exactly
    what is requested holds the largest working set once and stays flat (measured in
    ``benchmarks/run.py``'s soaks).  Registration is process-wide; done once.
    """
    global _shared_arena_ready
    with _shared_arena_lock:
        if _shared_arena_ready:
            return
        ort = _ort()
        info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
        # max_mem 0 = unlimited, extend strategy 1 = kSameAsRequested (onnxruntime accepts a
        # second registration in the process, e.g. by the host application, without error)
        ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, 1, -1, -1))
        _shared_arena_ready = True


def session_options(threads: int | None = None, spin: bool = True, arena: str = "shared",
                    optimise: bool = True) -> Any:
    """ORT_ENABLE_ALL; ``threads`` caps intra-op threads (inter-op 1: a graph is a chain).

    ``spin=False`` stops the session's idle worker threads from busy-waiting: every graph has
    its own pool, and on a 2-core CPU a pool spinning after its graph finished steals the
    cores the next graph needs.  ``arena``: ``"shared"`` (one process-wide arena, see
    :func:`_register_shared_arena`), ``"session"`` (onnxruntime's default, one per session) or
    ``"off"``; ``optimise=False`` (for an already optimised graph) skips the graph passes.
    """
    if arena not in ARENA_MODES:
        raise ValueError(f"arena must be one of {ARENA_MODES}, got {arena!r}")
    ort = _ort()
    so = ort.SessionOptions()
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimise
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    so.enable_cpu_mem_arena = arena != "off"
    if arena == "shared":
        _register_shared_arena()
        so.add_session_config_entry("session.use_env_allocators", "1")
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

    def __init__(self, spec: GraphSpec, model: bytes | str | Path, providers: Sequence[str] | None = None,
                 threads: int | None = None, spin: bool = True, arena: str = "shared", optimise: bool = True):
        ort = _ort()
        self.spec = spec
        try:
            self.session = ort.InferenceSession(
                model if isinstance(model, bytes) else str(model),
                sess_options=session_options(threads, spin, arena, optimise),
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


def open_graph(manifest: Manifest, spec: GraphSpec, providers: Sequence[str] | None = None,
               threads: int | None = None, spin: bool = True, arena: str = "shared",
               cache_dir: str | Path | None = None) -> GraphSession:
    """A checked session for ``spec``: from its cached optimised form when ``cache_dir`` is set.

    The source file's sha256 is checked first in every case.  Without a usable cache entry the
    graph is optimised into the cache (then loaded from there); if the cache cannot be written
    (read-only disk, full) the session is built from the source as without a cache, with a
    warning.
    """
    source = manifest.verified_path(spec)
    provs = tuple(providers) if providers else DEFAULT_PROVIDERS
    if cache_dir is None:
        return GraphSession(spec, source, provs, threads, spin, arena)
    from .ort_cache import OptimizedGraphCache

    cache = OptimizedGraphCache(cache_dir)
    cached = cache.lookup(spec, provs)
    if cached is None:
        try:
            cached = cache.build(spec, source, provs, session_options(threads, spin, arena))
        except OSError as e:
            warnings.warn(f"dbvio_runtime: optimised-graph cache {str(cache_dir)!r} unusable ({e}); "
                          f"optimising {spec.name!r} at every load instead", RuntimeWarning, stacklevel=2)
            return GraphSession(spec, source, provs, threads, spin, arena)
        except Exception as e:  # onnxruntime refused the source graph itself
            raise ModelIntegrityError(f"graph {spec.name!r}: {spec.file!r} is not a loadable ONNX graph: {e}") from e
    return GraphSession(spec, cached, provs, threads, spin, arena, optimise=False)
