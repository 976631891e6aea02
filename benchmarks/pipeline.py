"""The runtime's full step, timed piece by piece: ``Odometer`` over timed graph sessions.

The odometer is built with its public constructor from :class:`TimedSession` wrappers of
the runtime's own :class:`~dbvio_runtime.sessions.GraphSession`, so the step is exactly the
shipped code and each graph's share is measured inside it.  Graphs of one level may run
concurrently (:mod:`dbvio_runtime.schedule`), so each run is recorded as an interval and
glue = step - the time covered by at least one graph (pre-processing, resampling, AGE,
concatenation, copies, validation, thread hand-over).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbvio_runtime.imu import AttitudeIntegrator, resample_imu
from dbvio_runtime.manifest import Manifest
from dbvio_runtime.odometer import Odometer, OdometerOptions, load_sessions
from dbvio_runtime.preprocess import preprocess_depth, preprocess_rgb
from dbvio_runtime.sessions import GraphSession

from .timing import Timing, summarize, time_fn
from .workload import SyntheticStream


class TimedSession:
    """A GraphSession that records the ``(start, end)`` wall-clock interval of every ``run``.

    ``last_feeds`` holds the inputs of the latest run (references, no copy), so another backend
    can be compared with this one on exactly what the step fed it.
    """

    def __init__(self, inner: GraphSession):
        self.inner = inner
        self.intervals: list[tuple[float, float]] = []
        self.last_feeds: dict[str, Any] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    @property
    def times_s(self) -> list[float]:
        return [b - a for a, b in self.intervals]

    def run(self, env: Any) -> Any:
        t0 = time.perf_counter()
        out = self.inner.run(env)
        self.intervals.append((t0, time.perf_counter()))
        self.last_feeds = {n: env[n] for n in self.inner.input_names}
        return out


def covered_s(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of intervals (time during which at least one graph ran)."""
    total, end = 0.0, -np.inf
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


@dataclass
class TimedOdometer:
    """An Odometer on timed sessions, fed by a synthetic stream; ``step()`` advances one frame."""

    odometer: Odometer
    sessions: dict[str, TimedSession]
    stream: SyntheticStream
    load_s: float
    step_times_s: list[float] = field(default_factory=list)

    @classmethod
    def load(cls, model_dir: str | Path, threads: int | None = 2, seed: int = 0, parallel: bool = True,
             graph_cache: Any = "auto", backend: str = "onnxruntime",
             openvino_graphs: tuple[str, ...] = (), int8_conv: str = "conv_gemm",
             choices: dict[str, Any] | None = None) -> "TimedOdometer":
        """The shipped session policy (``Odometer.from_dir``'s ``load_sessions``), each session timed.

        ``backend="onnxruntime"`` forces every graph onto onnxruntime and the int8 convs' form
        to ``int8_conv`` (default: the graph's own, lowered file) -- ``load_sessions`` would
        otherwise pick per graph on this machine, OpenVINO included; ``"auto"``: the shipped
        default choice.  ``backend="openvino"``: the same odometer and thread plan over
        :class:`~dbvio_runtime.openvino_backend.OpenVinoSession` graphs; ``openvino_graphs``
        (with onnxruntime): those graphs on OpenVINO, the others on onnxruntime.
        """
        t0 = time.perf_counter()
        manifest = Manifest.load(model_dir, verify=False)
        opts = OdometerOptions(threads=threads, keep_trajectory=False, parallel=parallel, graph_cache=graph_cache,
                               **({} if backend in ("auto", "openvino") else
                                  {"backend": "onnxruntime", "int8_conv": int8_conv}))
        if backend == "auto":  # ``choices`` receives what was chosen per graph
            raw = load_sessions(manifest, opts, choices)
        elif backend == "onnxruntime":
            raw = load_sessions(manifest, opts)
            if openvino_graphs:
                from dbvio_runtime.openvino_backend import load_openvino_sessions

                raw.update(load_openvino_sessions(manifest, opts, graphs=openvino_graphs))
        elif backend == "openvino":
            from dbvio_runtime.openvino_backend import load_openvino_sessions

            raw = load_openvino_sessions(manifest, opts)
        else:
            raise ValueError(f"backend must be 'onnxruntime', 'openvino' or 'auto', got {backend!r}")
        sessions = {name: TimedSession(s) for name, s in raw.items()}
        odo = Odometer(manifest, sessions, opts)
        load_s = time.perf_counter() - t0
        stream = SyntheticStream(manifest.input_height, manifest.input_width, seed=seed,
                                 imu_per_frame=max(1, manifest.imu_samples - 1))
        return cls(odo, sessions, stream, load_s)

    def step(self) -> None:
        item = self.stream.next()
        t0 = time.perf_counter()
        self.odometer.step(item.frame, item.imu, timestamp=item.t_s, depth=item.depth)
        self.step_times_s.append(time.perf_counter() - t0)

    def start(self) -> dict[str, float]:
        """The first frame (no inference) and the first inference step (warm-up), timed; then clear records."""
        t0 = time.perf_counter()
        self.step()
        first_frame_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        self.step()
        first_infer_s = time.perf_counter() - t0
        self.clear()
        return {"load_ms": self.load_s * 1e3, "first_frame_ms": first_frame_s * 1e3, "first_step_ms": first_infer_s * 1e3}

    def clear(self) -> None:
        self.step_times_s.clear()
        for s in self.sessions.values():
            s.intervals.clear()

    def covered_median_ms(self, names: list[str]) -> float:
        """Median over steps of the wall time during which at least one of ``names`` ran."""
        per_step = zip(*(self.sessions[n].intervals for n in names))
        return float(np.median([covered_s(list(iv)) for iv in per_step])) * 1e3

    def breakdown(self) -> dict[str, Any]:
        """Step and per-graph statistics over the recorded steps; glue = step - time covered by graphs."""
        steps = np.asarray(self.step_times_s)
        graphs = {n: np.asarray(s.times_s) for n, s in self.sessions.items()}
        if any(g.size != steps.size for g in graphs.values()):
            raise RuntimeError("graph and step records disagree (a graph did not run every step?)")
        covered = np.array([covered_s([s.intervals[i] for s in self.sessions.values()]) for i in range(steps.size)])
        glue = steps - covered
        out = {"step": summarize("step", steps).to_dict(), "glue": summarize("glue", glue).to_dict(),
               "graphs": {n: summarize(n, g).to_dict() for n, g in graphs.items()}}
        out["graphs_sum_median_ms"] = round(float(np.median(sum(graphs.values()))) * 1e3, 3)
        out["graphs_covered_median_ms"] = round(float(np.median(covered)) * 1e3, 3)
        out["glue_fraction"] = round(float(np.median(glue / steps)), 4)
        return out


def time_preprocessing(model_dir: str | Path, repeats: int = 20) -> dict[str, Timing]:
    """The glue's pieces called directly on one stream item: resize+normalise, depth, resample, AGE."""
    m = Manifest.load(model_dir, verify=False)
    stream = SyntheticStream(m.input_height, m.input_width, imu_per_frame=max(1, m.imu_samples - 1))
    stream.next()
    item = stream.next()
    h, w = m.input_height, m.input_width
    block = np.concatenate([np.array([[item.t_s - stream.dt_s, 0, 0, 0, 0, 0, 9.81]]), item.imu])
    window = resample_imu(block, item.t_s - stream.dt_s, item.t_s, m.imu_samples)
    age = AttitudeIntegrator(m.R_bc, np.eye(3))
    out = {
        "preprocess_rgb": time_fn("preprocess_rgb", lambda: preprocess_rgb(item.frame, h, w), repeats),
        "resample_imu": time_fn("resample_imu", lambda: resample_imu(block, item.t_s - stream.dt_s, item.t_s,
                                                                      m.imu_samples), repeats),
        "age": time_fn("age", lambda: age.peek(window), repeats),
    }
    if m.depth_required:
        out["preprocess_depth"] = time_fn(
            "preprocess_depth", lambda: preprocess_depth(item.depth, h, w, m.depth_normalisation), repeats)
    return out
