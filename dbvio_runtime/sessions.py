"""onnxruntime sessions: the one place they are built (:func:`build_session`), checked and run.

onnxruntime is imported here, lazily, so ``import dbvio_runtime`` stays fast and a machine
without it can still read manifests.  Every session -- the model's graphs and a depth network
(:class:`~dbvio_runtime.depth.OnnxDepthSource`) -- follows one policy, the
:class:`~dbvio_runtime.options.OdometerOptions` fields ``providers``, ``spin`` and
``memory_arena`` (threads per graph: :func:`dbvio_runtime.schedule.thread_plan`).  Graph sessions
are built from the sha256-checked file with all graph optimisations on -- or from the graph's
cached optimised form (:mod:`dbvio_runtime.ort_cache`) with the passes off, which is the same
graph for less memory.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError, ManifestError, ModelIntegrityError
from .manifest import GraphSpec, Manifest, check_session_io
from .options import OdometerOptions

DEFAULT_PROVIDERS = ("CPUExecutionProvider",)


def _ort() -> Any:
    try:
        import onnxruntime
    except ImportError as e:  # pragma: no cover - packaging error
        raise ManifestError("onnxruntime is not installed: pip install onnxruntime") from e
    return onnxruntime


_shared_arena_lock = threading.Lock()
_shared_arena_ready = False


def _register_shared_arena() -> None:
    """One CPU arena in onnxruntime's process environment for every session that opts in.

    Why: per-session arenas each keep their graph's activation high-water mark (the sum over
    seven graphs), and no arena at all lets glibc fragment the large per-run buffers (RSS
    wanders over a long run).  One shared arena that grows by exactly what is requested holds
    the largest working set once and stays flat (measured by ``benchmarks/run.py``'s soaks,
    figures in ``benchmarks/results/``).  Registration is process-wide; done once.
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


def _options(options: OdometerOptions | None) -> OdometerOptions:
    return OdometerOptions() if options is None else options


def session_options(options: OdometerOptions | None = None, threads: int | None = None,
                    optimise: bool = True) -> Any:
    """onnxruntime ``SessionOptions`` under ``options``' policy; ``threads`` caps intra-op threads
    (None: onnxruntime's default; inter-op 1: a graph is a chain).

    ``options.spin=False`` stops the session's idle worker threads from busy-waiting: every graph
    has its own pool, and on a small CPU a pool spinning after its graph finished steals the
    cores the next graph needs.  ``options.memory_arena``: ``"shared"`` (one process-wide arena,
    see :func:`_register_shared_arena`), ``"session"`` (onnxruntime's default, one per session) or
    ``"off"``; ``optimise=False`` (for an already optimised graph) skips the graph passes.
    """
    opts = _options(options)  # memory_arena is checked by OdometerOptions
    ort = _ort()
    so = ort.SessionOptions()
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimise
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    so.enable_cpu_mem_arena = opts.memory_arena != "off"
    if opts.memory_arena == "shared":
        _register_shared_arena()
        so.add_session_config_entry("session.use_env_allocators", "1")
    so.log_severity_level = 3
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads must be a positive int or None, got {threads!r}")
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    if not opts.spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def build_session(model: bytes | str | Path, what: str, options: OdometerOptions | None = None,
                  threads: int | None = None, optimise: bool = True,
                  save_optimised_to: str | Path | None = None) -> Any:
    """An ``onnxruntime.InferenceSession`` of ``model`` (a file or its bytes) under ``options``' policy.

    ``save_optimised_to``: also write the optimised graph there (:mod:`dbvio_runtime.ort_cache`).
    A file onnxruntime cannot load raises :class:`~dbvio_runtime.errors.ModelIntegrityError`
    naming ``what`` (e.g. ``"graph 'rgb_encoder': 'rgb_encoder.onnx'"``).
    """
    opts = _options(options)
    so = session_options(opts, threads, optimise)
    if save_optimised_to is not None:
        so.optimized_model_filepath = str(save_optimised_to)
    ort = _ort()
    try:
        return ort.InferenceSession(model if isinstance(model, bytes) else str(model), sess_options=so,
                                    providers=list(opts.providers or DEFAULT_PROVIDERS))
    except Exception as e:  # onnxruntime raises its own (Fail, InvalidGraph, ...) for bad files
        raise ModelIntegrityError(f"{what} is not a loadable ONNX graph: {e}") from e


class GraphSession:
    """One ONNX graph: ``run(feeds) -> {output name: array}`` with the manifest's names.

    ``threads``: this graph's intra-op threads (None: onnxruntime's default); the rest of the
    policy comes from ``options`` (default :class:`~dbvio_runtime.options.OdometerOptions`)."""

    def __init__(self, spec: GraphSpec, model: bytes | str | Path, options: OdometerOptions | None = None,
                 threads: int | None = None, optimise: bool = True):
        self.spec = spec
        self.session = build_session(model, _graph_name(spec), options, threads, optimise)
        check_session_io(spec, self.session)
        self.input_names = [t.name for t in spec.inputs]
        self.output_names = [t.name for t in spec.outputs]
        #: the providers onnxruntime really gave us (it silently falls back to CPU)
        self.providers = tuple(self.session.get_providers())

    def run(self, env: Mapping[str, NDArray[np.float32]], run_options: Any = None) -> dict[str, NDArray[np.float32]]:
        """Feed this graph's inputs from ``env`` (contiguous float32 arrays are passed without copies)."""
        feeds = {n: env[n] for n in self.input_names}
        outs = self.session.run(self.output_names, feeds, run_options)
        return dict(zip(self.output_names, outs))

    def run_and_shrink_arena(self, env: Mapping[str, NDArray[np.float32]]) -> dict[str, NDArray[np.float32]]:
        """:meth:`run`, then give the CPU arena's free regions back (onnxruntime's arena shrinkage).

        For the first load's trial (:func:`dbvio_runtime.selection.open_chosen`): the shared arena
        (:func:`_register_shared_arena`) never shrinks by itself, so the activations of every
        onnxruntime candidate timed there -- the lowered encoders' im2col buffers the largest --
        stayed reserved for the life of the process though the candidate was dropped (~48 MB
        on the paper int8 model, ``benchmarks/soak.py`` at a first load).  Initializers are not
        arena chunks and go with their session.  Needs an arena (``memory_arena`` not ``"off"``:
        onnxruntime refuses the shrink then).
        """
        ro = _ort().RunOptions()
        ro.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        return self.run(env, ro)


def _graph_name(spec: GraphSpec) -> str:
    return f"graph {spec.name!r}: {spec.file!r}"


def open_graph(manifest: Manifest, spec: GraphSpec, options: OdometerOptions | None = None,
               threads: int | None = None) -> GraphSession:
    """A checked session for ``spec``: from its cached optimised form when ``options.graph_cache`` is set.

    The source file's sha256 is checked first in every case.  Without a usable cache entry the
    graph is optimised into the cache (then loaded from there); if the cache cannot be written
    (read-only disk, full) the session is built from the source as without a cache, with a
    warning.
    """
    opts = _options(options)
    source = manifest.verified_path(spec)
    cache_dir = opts.resolved_graph_cache()
    if cache_dir is None:
        return GraphSession(spec, source, opts, threads)
    from .ort_cache import OptimizedGraphCache

    provs = tuple(opts.providers or DEFAULT_PROVIDERS)
    cache = OptimizedGraphCache(cache_dir)
    cached = cache.lookup(spec, provs)
    if cached is None:
        try:
            cached = cache.build(spec, provs, lambda out: build_session(source, _graph_name(spec), opts, threads,
                                                                        save_optimised_to=out))
        except OSError as e:
            warnings.warn(f"dbvio_runtime: optimised-graph cache {str(cache_dir)!r} unusable ({e}); "
                          f"optimising {spec.name!r} at every load instead", RuntimeWarning, stacklevel=2)
            return GraphSession(spec, source, opts, threads)
    return GraphSession(spec, cached, opts, threads, optimise=False)
