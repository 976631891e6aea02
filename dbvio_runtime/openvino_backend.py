"""OpenVINO session adapter: the same interface as :class:`dbvio_runtime.sessions.GraphSession`.

``OpenVinoSession(spec, path, threads)`` reads the graph's ONNX file directly (OpenVINO's
ONNX frontend, what ``openvino.Core().read_model`` uses for ``.onnx``), fixes the symbolic
batch axis to the runtime's batch 1 (static shapes let the CPU plugin pick its kernels
once), checks the inputs and outputs against the manifest and compiles the graph for ``"CPU"`` with

* ``INFERENCE_PRECISION_HINT`` f32: on AMX / ``avx512_bf16`` CPUs OpenVINO would otherwise run
  fp32 graphs in bf16 (its default there; visibly off the fp32 graph the manifest describes,
  tested in ``tests/test_openvino_backend.py``).  A QDQ int8 graph still runs OpenVINO's
  own int8 kernels: its Quantize/Dequantize pairs around a ``Conv`` become a u8 x i8
  convolution whatever the hint.  The int8 folder's *dynamic* products
  (``DynamicQuantizeLinear`` + ``MatMulInteger``: fusion projection, inertial encoders, LSTM
  branches) are not fused: OpenVINO runs them as fp32 ``FullyConnected`` on the converted
  integers plus the quantisation's min/max/round ops, exact but slower than onnxruntime, and
  with the weights held as fp32, so such a graph costs several times its file size in RSS
  (speed and peak RSS per backend mix: ``benchmarks/openvino_bench.py`` and
  ``benchmarks/openvino_graphs.py``, figures in ``benchmarks/results/``);
* ``INFERENCE_NUM_THREADS = threads`` (None: OpenVINO's default, every core), one stream,
  the latency hint;
* CPU pinning **off**: the runtime runs two one-thread graphs side by side from two Python
  threads (:mod:`dbvio_runtime.schedule`).  A one-thread OpenVINO graph runs in the thread
  that calls it, and pinned, OpenVINO binds *that* thread to a core it picks per compiled
  model, without knowing about the other one: on a 2-core VM both encoders' calling threads
  ran on the same core, each getting half of it (unpinned, each had a core of its own;
  OpenVINO restores the thread's affinity when the call returns).

With a graph cache (``OdometerOptions.graph_cache``, the folder onnxruntime's optimised graphs
use) the session compiles from an OpenVINO IR instead of the ONNX file: the batch-fixed model is
saved once as ``.xml`` + ``.bin`` (:class:`IrCache`, keyed by the source's sha256, the OpenVINO
version and the batch; a sidecar holds both files' sha256, an entry that no longer matches is
rebuilt, never loaded).  Compiling from the IR maps the ``.bin`` instead of holding the ONNX
frontend's converted constants in the heap, and once the CPU plugin has repacked the weights into
its own buffers the session drops the mapped ``.bin`` pages (``madvise(MADV_DONTNEED)`` on this
process's read-only mappings of that file, Linux): on the paper int8 model, 31 MB less peak RSS
for the two encoders at the same outputs and step time (``benchmarks/int8_rss_breakdown.py``).
A page read later comes back from the file (OpenVINO reads some constants, e.g. small MatMul
weights, from the mapping at run time); entries are replaced by rename, never rewritten in place,
so a mapped file never changes under a session -- edit a cached ``.bin`` in place and a running
session computes with the edit.

openvino is an optional extra (``pip install dbvio-runtime[openvino]``) and is imported only
when a session is built.  Errors are the runtime's own: :class:`OpenVinoNotInstalledError`
(no openvino), :class:`OpenVinoUnsupportedGraphError` (OpenVINO cannot read or compile a graph
that is otherwise fine -- e.g. an onnxruntime contrib op its ONNX reader lacks -- so a
caller choosing between backends skips that candidate), :class:`~dbvio_runtime.errors.ModelIntegrityError`
(the file is missing or not ONNX) and :class:`~dbvio_runtime.errors.ManifestError` (I/O
disagrees with the manifest).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import ManifestError, ModelIntegrityError
from .manifest import BATCH_DIM, GraphSpec, Manifest, sha256_file

#: the runtime runs every graph at batch 1
RUNTIME_BATCH = 1
INSTALL_HINT = "pip install dbvio-runtime[openvino]"
#: what ``providers`` reports, in the place of onnxruntime's execution providers
PROVIDERS = ("OpenVINO CPU",)


class OpenVinoNotInstalledError(ManifestError, ImportError):
    """The ``openvino`` package is not installed (an optional extra of dbvio-runtime)."""


class OpenVinoUnsupportedGraphError(ManifestError):
    """OpenVINO cannot read or compile this graph (an operator it does not implement, such as
    onnxruntime's contrib ``com.microsoft`` ops in older OpenVINO releases); onnxruntime may.

    ``ops`` names the operators OpenVINO reported (empty when it did not say)."""

    def __init__(self, message: str, ops: tuple[str, ...] = ()):
        super().__init__(message)
        self.ops = ops


def _ov() -> Any:
    try:
        import openvino
    except ImportError as e:
        raise OpenVinoNotInstalledError(f"the OpenVINO backend needs the openvino package: {INSTALL_HINT}") from e
    return openvino


_core_lock = threading.Lock()
_core: Any = None


def _get_core() -> Any:
    """One ``openvino.Core`` per process (it holds the loaded plugins, which are slow to create)."""
    global _core
    with _core_lock:
        if _core is None:
            _core = _ov().Core()
        return _core


_fe_lock = threading.Lock()
_onnx_frontend: Any = None


def _frontend() -> Any:
    """OpenVINO's ONNX reader, the one ``Core.read_model`` uses for ``.onnx`` files.

    Called directly so that a file that is not ONNX is not tried as TensorFlow, PaddlePaddle
    ... as well (``read_model`` tries every frontend), and so its failures come typed:
    ``OpConversionFailure`` for operators it cannot convert, ``GeneralFailure`` for an
    unreadable file.
    """
    global _onnx_frontend
    with _fe_lock:
        if _onnx_frontend is None:
            _ov()
            from openvino.frontend import FrontEndManager

            _onnx_frontend = FrontEndManager().load_by_framework("onnx")
        return _onnx_frontend


def read_onnx(path: str | Path) -> Any:
    """``openvino.Model`` of an ONNX file (``Core().read_model(path)`` through the ONNX frontend)."""
    fe = _frontend()
    return fe.convert(fe.load(str(path)))


def _unsupported_ops(text: str) -> tuple[str, ...]:
    """The operators of OpenVINO's unconverted-operations report, e.g. ``com.microsoft.X``."""
    import re

    ops: list[str] = []
    for m in re.finditer(r"(?:No conversion rule found for operations|Conversion is failed for):\s*([^\n]+)", text):
        ops += [o.strip() for o in m.group(1).split(",") if o.strip()]
    return tuple(dict.fromkeys(ops))


def compile_properties(threads: int | None) -> dict[str, Any]:
    """The CPU plugin properties of every session (see the module docstring)."""
    ov = _ov()
    import openvino.properties as props
    import openvino.properties.hint as hints

    cfg: dict[str, Any] = {
        hints.inference_precision: ov.Type.f32,
        hints.performance_mode: hints.PerformanceMode.LATENCY,
        props.num_streams: 1,
        hints.enable_cpu_pinning: False,
    }
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int or None, got {threads!r}")
        cfg[props.inference_num_threads] = threads
    return cfg


def _names(port: Any) -> set[str]:
    return set(port.get_names())


def _check_io(spec: GraphSpec, model: Any, batch: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Ports of ``model`` by manifest name, after checking names, dtypes and shapes.

    Shapes are checked on the model as read (a manifest int must be that static dim, the
    ``"batch"`` axis must be dynamic: the rule :func:`~dbvio_runtime.manifest.check_session_io`
    applies to onnxruntime) and, for the outputs, again at batch ``batch`` after reshaping.
    """
    ports = {}
    for kind, specs, actual in (("input", spec.inputs, model.inputs), ("output", spec.outputs, model.outputs)):
        by_name: dict[str, Any] = {}
        for p in actual:
            for n in _names(p):
                by_name.setdefault(n, p)
        names = sorted(p.get_any_name() for p in actual)
        want = [s.name for s in specs]
        if len(actual) != len(specs) or any(n not in by_name for n in want):
            raise ManifestError(f"graph {spec.name!r}: {kind} names {names} disagree with the manifest {want}")
        for s in specs:
            p = by_name[s.name]
            try:
                dtype = str(np.dtype(p.get_element_type().to_dtype()))
            except Exception:  # element types without a NumPy equivalent
                dtype = str(p.get_element_type())
            if dtype != s.dtype:
                raise ManifestError(f"graph {spec.name!r}: {kind} {s.name!r} dtype is {dtype}, manifest says {s.dtype}")
            ps = p.get_partial_shape()
            got = [d.get_length() if d.is_static else None for d in ps] if ps.rank.is_static else None
            ok = got is not None and len(got) == len(s.shape) and all(
                (g == w) if isinstance(w, int) else g is None for g, w in zip(got, s.shape))
            if not ok and kind == "output" and got is not None and len(got) == len(s.shape):
                # an output's shape is inferred by OpenVINO, not declared: a dim it could not
                # infer (None) is checked after the reshape below
                ok = all(g is None or not isinstance(w, int) or g == w for g, w in zip(got, s.shape))
            if not ok:
                shown = "dynamic rank" if got is None else ["?" if g is None else g for g in got]
                raise ManifestError(f"graph {spec.name!r}: {kind} {s.name!r} shape is {shown}, "
                                    f"manifest says {list(s.shape)}")
        ports[kind] = {s.name: by_name[s.name] for s in specs}
    return ports["input"], ports["output"]


def _short(e: BaseException) -> str:
    """OpenVINO's message without its C++ source locations."""
    lines = [ln.strip() for ln in str(e).splitlines()
             if ln.strip() and not ln.lstrip().startswith(("Exception from", "Check '"))]
    return " ".join(lines)[:600] or type(e).__name__


def _concrete(shape: tuple[int | str, ...], batch: int) -> list[int]:
    return [batch if d == BATCH_DIM else int(d) for d in shape]


class OpenVinoSession:
    """One ONNX graph on OpenVINO's CPU plugin: ``run(env) -> {output name: float32 array}``.

    Built from ``path`` (a file the caller verified, e.g. ``Manifest.verified_path``);
    ``threads`` caps the graph's threads (None: OpenVINO's default).  ``ir_cache``: a folder
    for the graph's OpenVINO IR (see the module docstring; None: compile from the ONNX file).
    Safe to call from several threads: each concurrent call gets its own infer request (one is
    kept per concurrent caller, normally one); outputs are fresh arrays, never views of
    OpenVINO's buffers.
    """

    def __init__(self, spec: GraphSpec, path: str | Path, threads: int | None = None,
                 batch: int = RUNTIME_BATCH, ir_cache: str | Path | None = None):
        self.spec = spec
        self.threads = threads
        path = Path(path)
        if not path.is_file():
            raise ModelIntegrityError(f"graph {spec.name!r}: {str(path)!r} is missing or not a regular file")
        properties = compile_properties(threads)
        ir = None
        if ir_cache is not None:
            cache = IrCache(ir_cache)
            ir = cache.lookup(spec, batch)
            if ir is None:
                try:
                    ir = cache.build(spec, batch, lambda: _batch_fixed_model(spec, path, batch))
                except OSError as e:
                    warnings.warn(f"dbvio_runtime: OpenVINO IR cache {str(ir_cache)!r} unusable ({e}); "
                                  f"compiling {spec.name!r} from its ONNX file", RuntimeWarning, stacklevel=2)
        self.source = "ir" if ir is not None else "onnx"
        self.released_bytes = 0
        if ir is None:
            model = _batch_fixed_model(spec, path, batch)
            self.compiled = _compile(spec, model, properties)
            del model  # the compiled model holds its own (repacked) weights
        else:
            self.compiled = _compile(spec, str(ir), properties)
            _check_compiled(spec, self.compiled, batch)
            self.released_bytes = drop_mapped_pages(ir.with_suffix(".bin"))
        self.input_names = [t.name for t in spec.inputs]
        self.output_names = [t.name for t in spec.outputs]
        by_name = {}
        for p in self.compiled.outputs:
            for n in _names(p):
                by_name.setdefault(n, p)
        self._out_ports = [by_name[n] for n in self.output_names]
        self.providers = PROVIDERS
        self._lock = threading.Lock()
        self._free = [self.compiled.create_infer_request()]

    def run(self, env: Mapping[str, NDArray[np.float32]]) -> dict[str, NDArray[np.float32]]:
        """Feed this graph's inputs from ``env`` (contiguous arrays are shared, not copied)."""
        feeds = {n: env[n] for n in self.input_names}
        with self._lock:
            req = self._free.pop() if self._free else self.compiled.create_infer_request()
        try:
            res = req.infer(feeds, share_inputs=True, share_outputs=False)
            return {n: res[p] for n, p in zip(self.output_names, self._out_ports)}
        finally:
            with self._lock:
                self._free.append(req)


def _batch_fixed_model(spec: GraphSpec, path: Path, batch: int) -> Any:
    """The ONNX graph read by OpenVINO, its I/O checked against ``spec``, the batch axis fixed to ``batch``."""
    ov = _ov()
    from openvino.frontend import OpConversionFailure

    try:
        model = read_onnx(path)
    except OpConversionFailure as e:
        ops = _unsupported_ops(str(e))
        raise OpenVinoUnsupportedGraphError(
            f"graph {spec.name!r}: OpenVINO {ov.__version__} cannot convert {spec.file!r}"
            + (f" (operators: {', '.join(ops)})" if ops else "") + f": {_short(e)}", ops) from e
    except Exception as e:  # GeneralFailure: not ONNX, truncated, unreadable
        raise ModelIntegrityError(f"graph {spec.name!r}: {spec.file!r} is not a loadable ONNX graph "
                                  f"(OpenVINO): {_short(e)}") from e
    in_ports, _ = _check_io(spec, model, batch)
    try:
        model.reshape({in_ports[s.name]: ov.PartialShape(_concrete(s.shape, batch)) for s in spec.inputs})
    except Exception as e:
        raise ManifestError(f"graph {spec.name!r}: OpenVINO cannot fix the batch axis to {batch}: {e}") from e
    _check_io_static(spec, model, batch)
    return model


def _compile(spec: GraphSpec, model: Any, properties: dict[str, Any]) -> Any:
    """``model`` (an ``openvino.Model`` or an IR path) compiled for the CPU plugin."""
    ov = _ov()
    try:
        return _get_core().compile_model(model, "CPU", properties)
    except Exception as e:  # the CPU plugin lacks a kernel for an operator that did convert
        raise OpenVinoUnsupportedGraphError(
            f"graph {spec.name!r}: OpenVINO {ov.__version__} cannot compile {spec.file!r} for CPU: {_short(e)}",
            _unsupported_ops(str(e))) from e


def _check_compiled(spec: GraphSpec, compiled: Any, batch: int) -> None:
    """A model compiled from a cached IR: the manifest's names, dtypes and batch-``batch`` shapes.

    Reading every port's element type here, in the loading thread, also matters: a probe that
    skipped it hung in pyopenvino (a static initialiser) when two encoders made their first
    calls from two threads."""
    for kind, specs, actual in (("input", spec.inputs, compiled.inputs), ("output", spec.outputs, compiled.outputs)):
        by_name = {n: p for p in actual for n in _names(p)}
        want = [s.name for s in specs]
        if len(actual) != len(specs) or any(n not in by_name for n in want):
            raise ManifestError(f"graph {spec.name!r}: cached IR {kind} names {sorted(by_name)} disagree with the "
                                f"manifest {want}")
    _check_io_static(spec, compiled, batch)
    for kind, specs, actual in (("input", spec.inputs, compiled.inputs), ("output", spec.outputs, compiled.outputs)):
        by_name = {n: p for p in actual for n in _names(p)}
        for s in specs:
            dtype = str(np.dtype(by_name[s.name].get_element_type().to_dtype()))
            if dtype != s.dtype:
                raise ManifestError(f"graph {spec.name!r}: cached IR {kind} {s.name!r} dtype is {dtype}, "
                                    f"manifest says {s.dtype}")


#: ``madvise`` advice that drops a range's pages (a private file mapping reads them again from the file)
_MADV_DONTNEED = 4


def drop_mapped_pages(path: str | Path) -> int:
    """``madvise(MADV_DONTNEED)`` over this process's read-only mappings of ``path``; bytes advised.

    Why: OpenVINO maps an IR's ``.bin`` and reads the weights from it while compiling; once the
    CPU plugin has repacked them the mapping's pages are only resident memory.  Dropping them is
    safe whatever OpenVINO does later: a read-only private mapping of an unchanged file reads
    the same bytes back on the next access.  Linux only (0 elsewhere, nothing done)."""
    if not sys.platform.startswith("linux"):
        return 0
    import ctypes

    target = os.path.realpath(path)
    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
        madvise = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return 0
    madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    done = 0
    for line in maps:
        parts = line.split(maxsplit=5)
        if len(parts) < 6 or parts[5] != target or "w" in parts[1]:
            continue
        lo, hi = (int(x, 16) for x in parts[0].split("-"))
        if madvise(lo, hi - lo, _MADV_DONTNEED) == 0:
            done += hi - lo
    return done


class IrCache:
    """Batch-fixed OpenVINO IRs of verified ONNX graphs under ``root``: :meth:`lookup` finds an intact
    entry (else None), :meth:`build` saves one.  Each entry is ``<graph>-<key>.xml`` + ``.bin``
    and a ``.json`` sidecar with both files' sha256; a mismatch (truncated, edited) is a miss."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def _entry(self, spec: GraphSpec, batch: int) -> Path:
        import hashlib

        # the manifest's I/O is in the key: a spec that changed is a miss, so the ONNX checks run again
        io = [[t.name, list(t.shape), t.dtype] for t in (*spec.inputs, *spec.outputs)]
        doc = {"source_sha256": spec.sha256, "openvino": _ov().__version__, "batch": int(batch), "format": "ir",
               "io": io}
        key = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
        return self.root / f"{spec.name}-{key[:24]}.xml"

    def lookup(self, spec: GraphSpec, batch: int) -> Path | None:
        xml = self._entry(spec, batch)
        try:
            doc = json.loads(xml.with_suffix(".json").read_text(encoding="utf-8"))
            ok = (doc.get("source_sha256") == spec.sha256 and doc.get("xml_sha256") == sha256_file(xml)
                  and doc.get("bin_sha256") == sha256_file(xml.with_suffix(".bin")))
        except (OSError, ValueError):
            return None
        return xml if ok else None

    def build(self, spec: GraphSpec, batch: int, model: Any) -> Path:
        """Save ``model()`` (the batch-fixed ``openvino.Model``) as the entry; returns its ``.xml``."""
        from .ort_cache import write_json_atomic

        ov = _ov()
        xml = self._entry(spec, batch)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{spec.name}-", dir=self.root))
        try:
            m = model()
            ov.save_model(m, str(tmp / "g.xml"), compress_to_fp16=False)
            del m
            doc = {"graph": spec.name, "source_sha256": spec.sha256, "openvino": ov.__version__, "batch": int(batch),
                   "xml_sha256": sha256_file(tmp / "g.xml"), "bin_sha256": sha256_file(tmp / "g.bin")}
            os.replace(tmp / "g.bin", xml.with_suffix(".bin"))  # the .bin first: the .xml names a complete pair
            os.replace(tmp / "g.xml", xml)
        finally:
            for f in tmp.iterdir() if tmp.exists() else ():
                f.unlink()
            if tmp.exists():
                tmp.rmdir()
        write_json_atomic(xml.with_suffix(".json"), doc)
        return xml


def _check_io_static(spec: GraphSpec, model: Any, batch: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """After the reshape: every input and output has exactly the manifest's shape at ``batch``."""
    ports = {}
    for kind, specs, actual in (("input", spec.inputs, model.inputs), ("output", spec.outputs, model.outputs)):
        by_name = {}
        for p in actual:
            for n in _names(p):
                by_name.setdefault(n, p)
        for s in specs:
            ps = by_name[s.name].get_partial_shape()
            want = _concrete(s.shape, batch)
            got = [d.get_length() if d.is_static else None for d in ps] if ps.rank.is_static else None
            if got != want:
                raise ManifestError(f"graph {spec.name!r}: {kind} {s.name!r} shape at batch {batch} is "
                                    f"{ps}, manifest says {want}")
        ports[kind] = {s.name: by_name[s.name] for s in specs}
    return ports["input"], ports["output"]


def open_openvino_graph(manifest: Manifest, spec: GraphSpec, threads: int | None = None,
                        ir_cache: str | Path | None = None) -> OpenVinoSession:
    """A checked OpenVINO session for ``spec``, built from the sha256-verified file (``ir_cache``:
    the folder of its IR, see :class:`IrCache`)."""
    return OpenVinoSession(spec, manifest.verified_path(spec), threads, ir_cache=ir_cache)


def load_openvino_sessions(manifest: Manifest, opts: Any,
                           graphs: Sequence[str] | None = None) -> dict[str, OpenVinoSession]:
    """The graphs of ``manifest`` (all, or those named in ``graphs``) on OpenVINO, with the thread
    plan ``load_sessions`` uses for onnxruntime (``opts`` is an
    :class:`~dbvio_runtime.odometer.OdometerOptions`).  The result goes to
    ``Odometer(manifest, sessions, opts)`` in the place of onnxruntime's sessions -- whole, or
    merged over them graph by graph (sessions are duck-typed; e.g. OpenVINO for the int8
    encoders and onnxruntime for the rest, which ``benchmarks/openvino_bench.py`` times)."""
    from .schedule import graph_levels, thread_plan

    names = [g.name for g in manifest.graphs]
    unknown = sorted(set(graphs or ()) - set(names))
    if unknown:
        raise ManifestError(f"manifest has no graphs {unknown} (has {names})")
    plan = thread_plan(graph_levels(manifest), opts.threads, opts.small_graph_threads, opts.parallel)
    return {g.name: open_openvino_graph(manifest, g, threads=plan[g.name], ir_cache=ir_cache_dir(opts))
            for g in manifest.graphs if graphs is None or g.name in graphs}


def ir_cache_dir(opts: Any) -> Path | None:
    """Where ``opts`` (an :class:`~dbvio_runtime.odometer.OdometerOptions`) keeps OpenVINO IRs: the
    ``openvino`` folder of its graph cache; None without a graph cache (compile from ONNX)."""
    root = opts.resolved_graph_cache() if opts is not None else None
    return None if root is None else Path(root) / "openvino"


def available() -> bool:
    """Whether the openvino package is installed -- found, not imported: importing it maps ~20 MB
    of libraries (``benchmarks/int8_rss_breakdown.py``) that a process whose graphs all run on
    onnxruntime (forced, or chosen and cached) should not carry.  A broken install passes this
    and fails when a session is built (:class:`OpenVinoNotInstalledError`, a skipped candidate)."""
    import importlib.util
    import sys

    if "openvino" in sys.modules:  # imported already (True), or blocked with None (False)
        return sys.modules["openvino"] is not None
    try:
        return importlib.util.find_spec("openvino") is not None
    except (ImportError, ValueError):
        return False


def installed_version() -> str | None:
    """The installed openvino's version (package metadata; nothing imported), or None."""
    from importlib import metadata

    try:
        return metadata.version("openvino")
    except metadata.PackageNotFoundError:
        return None
