"""How each graph runs on this machine: which backend, which file variant -- measured once, cached.

Why measure: no single kernel wins everywhere.  On an AMX CPU the int8 convolutions lowered to
integer GEMMs ran faster than onnxruntime's ``QLinearConv``, on an AVX-512 CPU without VNNI
slower, and OpenVINO beat onnxruntime on some of those graphs and lost on others depending on
the thread count (``benchmarks/conv_gemm.py``, ``benchmarks/openvino_graphs.py``; figures with
their CPUs in ``benchmarks/results/``).  So for the graphs that carry the step's FLOPs (:data:`~dbvio_runtime.schedule.CONV_GRAPHS`)
the odometer builds every candidate -- (backend, variant) pairs the options allow and the
machine has -- times each with the thread count it will run at, keeps the fastest and drops
the rest.  The small graphs (inertial encoders, decoder branches) are latency-bound and stay on
onnxruntime's default file.

A graph's trial runs it alone; in the step, OpenVINO's graphs alternate with onnxruntime's (two
thread pools handing the two cores back and forth).  So when a first load puts a graph on
OpenVINO, :func:`check_backend_mix` times whole steps of that mix against the same step with those
graphs on their best onnxruntime candidate, in alternating blocks, and keeps the faster.  Measured
on the small demo model (AVX-512 VNNI, no AMX): per-graph trials picked OpenVINO for both encoders
(~26 % faster alone, and side by side), and the whole step then ran 1.13x the all-onnxruntime one;
on the paper model the OpenVINO encoders won the step as well (``benchmarks/results/README.md``).

The decision is cached beside the optimised graphs (``<cache>/choices/choice-<graph>-<key>.json``),
keyed by the graph's and its variants' sha256, the CPU signature, the library versions and the
thread count, so a second start on the same machine builds only the chosen session.  A
candidate a backend cannot run (OpenVINO and onnxruntime's contrib ops) is skipped and
recorded as such.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .cpu import cpu_signature
from .errors import ManifestError
from .manifest import BATCH_DIM, GraphSpec, Manifest
from .options import BACKEND_CHOICES, BACKENDS, INT8_CONV_CHOICES
from .schedule import CONV_GRAPHS

#: timed runs per candidate (after two warm-up runs); the fastest run decides.  Why not the
#: median: interference (another process, the host) comes in bursts that slow several runs in a
#: row and never speed one up; with a median of 5 such a burst once made OpenVINO's paper
#: rgb_encoder 42.5 ms against 27.2 ms for the identical-sized depth_encoder in the same load, so
#: the default step ran 1.09x the fastest mix (``benchmarks/run.py``, AVX-512 VNNI, no AMX)
TRIAL_RUNS = 7
#: :func:`check_backend_mix`: blocks of steps per configuration, alternating (first load only)
STEP_TRIAL_BLOCKS = 4
STEP_TRIAL_STEPS = 5


@dataclass(frozen=True)
class Candidate:
    """One way to run a graph: a backend and a manifest variant ("default" = the graph's own file)."""

    backend: str
    variant: str = "default"

    @property
    def label(self) -> str:
        return self.backend if self.variant == "default" else f"{self.backend}:{self.variant}"


def _variant_for(spec: GraphSpec, int8_conv: str) -> list[str]:
    """The variants of ``spec`` that ``int8_conv`` allows ("default" is the lowered form where one exists)."""
    names = ["default", *(v.name for v in spec.variants)]
    if int8_conv == "auto" or len(names) == 1:
        return names
    if int8_conv == "qlinearconv":
        return ["qlinearconv"] if "qlinearconv" in names else ["default"]
    return ["default"]  # conv_gemm: the graph's own (lowered) file


def openvino_available() -> bool:
    from .openvino_backend import available

    return available()


def has_dynamic_int8(manifest: Manifest, spec: GraphSpec) -> bool:
    """Whether the export gave ``spec`` dynamically quantised matrix products (the manifest's ``quantisation``)."""
    return "dynamic" in (manifest.graph(spec.name).quantisation or {})


def candidates(spec: GraphSpec, backend: str = "auto", int8_conv: str = "auto",
               dynamic_int8: bool = False) -> list[Candidate]:
    """Every (backend, variant) worth trying for ``spec`` under these options, in preference order.

    A verified rule keeps OpenVINO out of the automatic trial of graphs with dynamic int8 matrix
    products (``dynamic_int8``): OpenVINO 2026.5 does not fuse ``DynamicQuantizeLinear`` +
    ``MatMulInteger``, runs them as fp32 with the weights held as fp32 and was slower per graph
    and far larger in memory (``benchmarks/openvino_graphs.py``, ``benchmarks/results/README.md``);
    building it only to discard it raised the first load's peak RSS.  ``backend="openvino"`` still forces it.
    """
    if backend not in BACKEND_CHOICES:
        raise ManifestError(f"backend must be one of {BACKEND_CHOICES}, got {backend!r}")
    if int8_conv not in INT8_CONV_CHOICES:
        raise ManifestError(f"int8_conv must be one of {INT8_CONV_CHOICES}, got {int8_conv!r}")
    variants = _variant_for(spec, int8_conv)
    if backend != "auto":
        backends = [backend]
    elif spec.name in CONV_GRAPHS and not dynamic_int8 and openvino_available():
        backends = list(BACKENDS)
    else:
        backends = ["onnxruntime"]
    if spec.name not in CONV_GRAPHS and backend == "auto":
        variants = variants[:1]
    return [Candidate(b, v) for b in backends for v in variants]


def open_candidate(manifest: Manifest, spec: GraphSpec, cand: Candidate, threads: int | None, opts: Any) -> Any:
    """A checked session of ``spec`` as ``cand`` (sha256 verified first, as every session)."""
    target = spec.variant(cand.variant)
    if cand.backend == "openvino":
        from .openvino_backend import open_openvino_graph, ir_cache_dir

        return open_openvino_graph(manifest, target, threads=threads, ir_cache=ir_cache_dir(opts))
    from .sessions import open_graph

    return open_graph(manifest, target, opts, threads)


def trial_inputs(spec: GraphSpec, seed: int = 0) -> dict[str, np.ndarray]:
    """Batch-1 random inputs of the graph's shapes (timing only: kernels do not depend on values)."""
    rng = np.random.default_rng(seed)
    return {t.name: rng.standard_normal([1 if d == BATCH_DIM else int(d) for d in t.shape]).astype(np.float32)
            for t in spec.inputs}


def time_session(session: Any, feeds: dict[str, np.ndarray], runs: int = TRIAL_RUNS) -> float:
    """Fastest wall time (ms) of ``runs`` runs after two warm-up runs (see :data:`TRIAL_RUNS`)."""
    for _ in range(2):
        session.run(feeds)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        session.run(feeds)
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.min(times))


def _versions() -> dict[str, str]:
    import onnxruntime

    from .openvino_backend import installed_version

    out = {"onnxruntime": onnxruntime.__version__}
    if (ov := installed_version()) is not None:
        out["openvino"] = ov
    return out


def choice_key(spec: GraphSpec, cands: Sequence[Candidate], threads: int | None) -> str:
    doc = {"graph": spec.name, "sha256": spec.sha256, "variants": [v.to_dict() for v in spec.variants],
           "candidates": [c.label for c in cands], "threads": threads, "cpu": cpu_signature(), **_versions()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


class ChoiceCache:
    """``<root>/choice-<graph>-<key>.json``: the measured choice of one graph on this machine (atomic writes)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def _file(self, spec: GraphSpec, key: str) -> Path:
        return self.root / f"choice-{spec.name}-{key[:24]}.json"

    def lookup(self, spec: GraphSpec, key: str, cands: Sequence[Candidate]) -> Candidate | None:
        try:
            doc = json.loads(self._file(spec, key).read_text(encoding="utf-8"))
            chosen = Candidate(doc["backend"], doc["variant"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return chosen if doc.get("key") == key and chosen in cands else None

    def store(self, spec: GraphSpec, key: str, chosen: Candidate, record: dict[str, Any]) -> None:
        from .ort_cache import write_json_atomic

        self.root.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self._file(spec, key),
                          {"key": key, "backend": chosen.backend, "variant": chosen.variant, **record})


@dataclass(frozen=True)
class Choice:
    """What was chosen for one graph, and why (``timings_ms``: measured now; empty when cached)."""

    graph: str
    chosen: Candidate
    timings_ms: dict[str, float]
    skipped: dict[str, str]
    cached: bool
    #: the fastest onnxruntime candidate of a fresh trial (what :func:`check_backend_mix` weighs
    #: an OpenVINO winner against), None when cached or when none was timed
    best_onnxruntime: Candidate | None = None
    #: :func:`check_backend_mix`'s median step times (ms), when it ran
    step_trial_ms: dict[str, float] | None = None
    #: the choice cache's key of a fresh trial (where the step trial records its outcome)
    cache_key: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {"graph": self.graph, "backend": self.chosen.backend, "variant": self.chosen.variant,
             "timings_ms": self.timings_ms, "skipped": self.skipped, "cached": self.cached}
        if self.step_trial_ms is not None:
            d["step_trial_ms"] = self.step_trial_ms
        return d


def _choice_cache(opts: Any) -> ChoiceCache | None:
    cache_dir = opts.resolved_graph_cache()
    return ChoiceCache(Path(cache_dir) / "choices") if cache_dir is not None else None


def _store_choice(spec: GraphSpec, key: str, chosen: Candidate, record: dict[str, Any], opts: Any) -> None:
    cache = _choice_cache(opts)
    if cache is None:
        return
    try:
        cache.store(spec, key, chosen, record)
    except OSError as e:
        warnings.warn(f"dbvio_runtime: cannot record the choice for {spec.name!r} in {str(cache.root)!r} ({e}); "
                      "it will be measured again at the next load", RuntimeWarning, stacklevel=3)


def open_chosen(manifest: Manifest, spec: GraphSpec, threads: int | None, opts: Any) -> tuple[Any, Choice]:
    """The fastest allowed way to run ``spec`` here: ``(session, Choice)`` (see the module docstring)."""
    cands = candidates(spec, opts.backend, opts.int8_conv, has_dynamic_int8(manifest, spec))
    if len(cands) == 1:
        return open_candidate(manifest, spec, cands[0], threads, opts), Choice(spec.name, cands[0], {}, {}, False)
    cache = _choice_cache(opts)
    key = choice_key(spec, cands, threads)
    hit = cache.lookup(spec, key, cands) if cache else None
    if hit is not None:
        return open_candidate(manifest, spec, hit, threads, opts), Choice(spec.name, hit, {}, {}, True)
    from .openvino_backend import OpenVinoNotInstalledError, OpenVinoUnsupportedGraphError

    feeds = trial_inputs(spec)
    best: tuple[float, Candidate] | None = None
    last: tuple[Candidate, Any] | None = None  # the session of the last candidate timed, kept if it wins
    timings: dict[str, float] = {}
    skipped: dict[str, str] = {}
    for cand in cands:
        last = None  # one candidate's session alive at a time: the trial's peak is its largest, not two
        try:
            session = open_candidate(manifest, spec, cand, threads, opts)
        except (OpenVinoUnsupportedGraphError, OpenVinoNotInstalledError) as e:  # NotInstalled: found, broken
            skipped[cand.label] = str(e)[:300]
            continue
        ms = time_session(session, feeds)
        timings[cand.label] = ms
        if cand.backend == "onnxruntime" and opts.memory_arena != "off":
            session.run_and_shrink_arena(feeds)  # its activations leave the (shared) arena with it
        if best is None or ms < best[0]:
            best = (ms, cand)
        last = (cand, session)
        del session
    if best is None:
        raise ManifestError(f"graph {spec.name!r}: no candidate could run it ({skipped})")
    if last is not None and last[0] == best[1]:
        chosen_session = last[1]
    else:  # the winner was closed while the others were timed: build it again (first load only)
        last = None
        release_freed_heap()
        chosen_session = open_candidate(manifest, spec, best[1], threads, opts)
    del last
    ort = [c for c in cands if c.backend == "onnxruntime" and c.label in timings]
    choice = Choice(spec.name, best[1], timings, skipped, False,
                    best_onnxruntime=min(ort, key=lambda c: timings[c.label]) if ort else None, cache_key=key)
    _store_choice(spec, key, best[1], {"timings_ms": timings, "skipped": skipped, "threads": threads}, opts)
    return chosen_session, choice


def step_trial_env(manifest: Manifest) -> dict[str, np.ndarray]:
    """Random values for every graph input of a step (graph outputs replace theirs as the step runs)."""
    env: dict[str, np.ndarray] = {}
    for g in manifest.graphs:
        for k, v in trial_inputs(g).items():
            env.setdefault(k, v)
    return env


def time_steps(manifest: Manifest, session_sets: Sequence[dict[str, Any]], opts: Any) -> list[float]:
    """Median wall time (ms) of a whole step over each set of sessions, run as the odometer runs
    them (:class:`~dbvio_runtime.schedule.GraphRunner`, the options' workers), in alternating blocks."""
    from .schedule import GraphRunner, graph_levels, resolve_threads

    levels = graph_levels(manifest)
    workers = resolve_threads(opts.threads) if opts.parallel else 1
    env = step_trial_env(manifest)
    runners = [GraphRunner(s, levels, workers) for s in session_sets]
    times: list[list[float]] = [[] for _ in runners]
    try:
        for r in runners:
            for _ in range(2):
                r.run(env)
        for _ in range(STEP_TRIAL_BLOCKS):
            for r, t in zip(runners, times):
                for _ in range(STEP_TRIAL_STEPS):
                    a = time.perf_counter()
                    r.run(env)
                    t.append((time.perf_counter() - a) * 1e3)
    finally:
        for r in runners:
            r.close()
    return [float(np.median(t)) for t in times]


def check_backend_mix(manifest: Manifest, sessions: dict[str, Any], choices: dict[str, Choice],
                      plan: dict[str, int | None], opts: Any) -> None:
    """Whole-step check of a fresh choice that put graphs on OpenVINO (see the module docstring):
    ``sessions`` and ``choices`` are updated in place, and the cache records the outcome."""
    flip = {n: c.best_onnxruntime for n, c in choices.items()
            if not c.cached and c.chosen.backend == "openvino" and c.best_onnxruntime is not None}
    if not flip or opts.backend != "auto":
        return
    alt = dict(sessions)
    for n, cand in flip.items():
        alt[n] = open_candidate(manifest, manifest.graph(n), cand, plan[n], opts)
    mixed_ms, ort_ms = time_steps(manifest, (sessions, alt), opts)
    record = {"with_openvino": mixed_ms, "onnxruntime": ort_ms}
    keep_ort = ort_ms < mixed_ms
    for n, cand in flip.items():
        c = choices[n]
        if keep_ort:
            sessions[n] = alt[n]
        choices[n] = replace(c, chosen=cand if keep_ort else c.chosen, step_trial_ms=record)
        if c.cache_key is not None:
            _store_choice(manifest.graph(n), c.cache_key, choices[n].chosen,
                          {"timings_ms": c.timings_ms, "skipped": c.skipped, "threads": plan[n],
                           "step_trial_ms": record}, opts)
    del alt


def release_freed_heap() -> bool:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim(0)``); False where there is none.

    Why: building sessions frees a lot in small pieces -- a graph's protobuf after its tensors
    are made, onnxruntime's optimisation passes, the first load's trial candidates -- and glibc
    keeps those pages mapped.  On the paper int8 model a first load (optimising every graph,
    timing every candidate) kept ~48 MB of freed heap resident for the life of the process; a
    warm start ~18 MB, which its first steps take again, so its peak is unchanged
    (``benchmarks/soak.py``).  Only on glibc (musl, macOS and Windows have no ``malloc_trim``);
    it changes no allocation in use.
    """
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # not glibc
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    trim(0)
    return True


def load_sessions(manifest: Manifest, opts: Any, choices: dict[str, Choice] | None = None) -> dict[str, Any]:
    """One sha256-verified, I/O-checked session per graph, with the options' thread policy.

    Each conv graph runs the fastest backend / variant measured on this machine (:func:`open_chosen`);
    ``choices``, if given, receives what was chosen.
    """
    from .schedule import graph_levels, thread_plan

    plan = thread_plan(graph_levels(manifest), opts.threads, opts.small_graph_threads, opts.parallel)
    sessions: dict[str, Any] = {}
    made: dict[str, Choice] = {}
    for g in manifest.graphs:
        sessions[g.name], made[g.name] = open_chosen(manifest, g, plan[g.name], opts)
    check_backend_mix(manifest, sessions, made, plan, opts)
    if choices is not None:
        choices.update(made)
    release_freed_heap()
    return sessions
