"""Where the int8 runtime's resident memory goes: stage by stage, per mapping, per way of loading the encoders.

    python benchmarks/int8_rss_breakdown.py --model MODEL/int8 [--steps 30] [--threads 1] [--json OUT]

Each mode runs in a fresh process (``--child``) that builds the odometer the way
``Odometer.from_dir`` does -- every graph through :func:`dbvio_runtime.selection.open_chosen`, so
the per-graph choices come from the runtime's choice cache (warmed by a first run) -- but graph
by graph, with RSS (``/proc/self/status``; free C heap trimmed first, as ``load_sessions`` does)
after each: Python + NumPy, the runtime's modules, onnxruntime, OpenVINO, OpenVINO's CPU plugin
(a one-op model compiled and run, so its one-time cost is not charged to the first encoder),
each graph, the benchmark stream's frames (``benchmarks/soak.py``'s ``RealisticStream``, which
the recorded soaks also hold), the first frame (no inference: it imports OpenCV), ``--steps``
steps.  Then ``VmHWM`` (peak), the median RSS of the second half (steady), the RSS once the
free heap is trimmed (what of the steady figure is freed-but-kept heap), and RSS by mapping
(``/proc/self/smaps``: each library's file pages, heap, other anonymous memory, mapped model files).

Modes:

* ``default``: the runtime as it is (since the IR cache landed, OpenVINO compiles from a cached IR
  and drops its mapped weight pages: :mod:`dbvio_runtime.openvino_backend`); ``memory-first``:
  ``OdometerOptions.low_memory()`` (no OpenVINO; graphs one after the other -- at ``--threads 1``, which
  the recorded breakdown used, the same as ``backend="onnxruntime", int8_conv="qlinearconv"`` was);
  ``ov-onnx``: the graphs the choice cache puts on OpenVINO compiled from their ONNX files (the
  default before the IR cache);
* the probes that led to the IR cache (``ov-ir``, ``ov-ir-release``, ``ov-ir-cache-release``:
  batch-fixed IR files, their weight pages dropped, OpenVINO's ``CACHE_DIR``) are in this script
  at ``e8995f6``, which recorded ``int8-rss-breakdown-avx512vnni-noamx``; the runtime does what
  they found (``IrCache``, ``drop_mapped_pages``), so ``default`` measures it;
* ``+arena2`` after any mode: ``MALLOC_ARENA_MAX=2`` in the child's environment.

``--compare``: one more process steps the default odometer and one whose OpenVINO graphs are
compiled from their ONNX files (``ov-onnx``) on the same frames in alternating blocks (step-time ratio, largest
pose difference, each swapped graph's largest output difference).  The step medians of the memory
runs are one process each, not a comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

MODES = ("default", "memory-first", "ov-onnx")
DEFAULT_RUNS = ("default", "default+arena2", "memory-first", "ov-onnx")


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1]) / 1024
    raise KeyError(field)


def _mappings() -> list[dict[str, Any]]:
    """``/proc/self/smaps`` as (start, end, perms, path, rss MB) records."""
    out: list[dict[str, Any]] = []
    for line in Path("/proc/self/smaps").read_text().splitlines():
        m = re.match(r"^([0-9a-f]+)-([0-9a-f]+) (\S+) \S+ \S+ \S+\s*(.*)$", line)
        if m:
            out.append({"start": int(m.group(1), 16), "end": int(m.group(2), 16), "perms": m.group(3),
                        "path": m.group(4), "rss": 0.0})
        elif line.startswith("Rss:") and out:
            out[-1]["rss"] = float(line.split()[1]) / 1024
    return out


def _category(path: str) -> str:
    if not path:
        return "anonymous (mmap)"
    if path.startswith("["):
        return "[heap]" if path == "[heap]" else "other"
    if path.endswith((".onnx", ".bin", ".blob")):
        return "mapped model files"
    if "/openvino/" in path:
        return "OpenVINO libraries"
    if "/onnxruntime/" in path:
        return "onnxruntime library"
    if "/cv2/" in path or "opencv" in path:
        return "OpenCV libraries"
    if "/numpy" in path:
        return "NumPy libraries"
    if "python3" in path:
        return "Python + stdlib extensions"
    return "other libraries"


def rss_by_mapping() -> dict[str, float]:
    cats: dict[str, float] = {}
    for m in _mappings():
        cats[_category(m["path"])] = cats.get(_category(m["path"]), 0.0) + m["rss"]
    return {k: round(v, 1) for k, v in sorted(cats.items(), key=lambda kv: -kv[1])}


def child(model_dir: Path, mode: str, steps: int, threads: int, work: Path) -> dict[str, Any]:
    """One mode in this (fresh) process: RSS after every stage."""
    stages: list[tuple[str, float]] = []

    def mark(name: str) -> None:
        release_freed_heap()
        stages.append((name, round(_status_mb("VmRSS"), 1)))

    from dbvio_runtime.selection import release_freed_heap

    mark("Python + NumPy")
    from dbvio_runtime.manifest import Manifest
    from dbvio_runtime.odometer import Odometer, OdometerOptions
    from dbvio_runtime.schedule import graph_levels, thread_plan
    from dbvio_runtime.selection import (
        ChoiceCache, candidates, choice_key, has_dynamic_int8, open_chosen, openvino_available,
    )

    mark("dbvio_runtime modules")
    import onnxruntime  # noqa: F401  (its import is what this stage measures)

    mark("onnxruntime (import)")
    uses_ov = mode != "memory-first" and openvino_available()
    if uses_ov:
        import openvino as ov

        from dbvio_runtime.openvino_backend import _get_core, compile_properties

        mark("openvino (import)")
        p = ov.opset13.parameter([1, 8], ov.Type.f32)
        tiny = _get_core().compile_model(ov.Model([ov.opset13.relu(p)], [p], "tiny"), "CPU", compile_properties(1))
        tiny.create_infer_request().infer({0: np.zeros((1, 8), np.float32)})
        del tiny
        mark("OpenVINO CPU plugin (a one-op model)")
    opts = (OdometerOptions.low_memory(threads=threads, keep_trajectory=False) if mode == "memory-first"
            else OdometerOptions(threads=threads, keep_trajectory=False))
    m = Manifest.load(model_dir)
    plan = thread_plan(graph_levels(m), opts.threads, opts.small_graph_threads, opts.parallel)
    cache_dir = opts.resolved_graph_cache()
    sessions: dict[str, Any] = {}
    chosen: dict[str, str] = {}
    for g in m.graphs:
        hit = None
        if mode == "ov-onnx" and cache_dir is not None:
            cands = candidates(g, opts.backend, opts.int8_conv, has_dynamic_int8(m, g))
            if len(cands) > 1:
                hit = ChoiceCache(cache_dir / "choices").lookup(g, choice_key(g, cands, plan[g.name]), cands)
        if hit is not None and hit.backend == "openvino":
            from dbvio_runtime.openvino_backend import OpenVinoSession

            spec = g.variant(hit.variant)
            sessions[g.name], chosen[g.name] = OpenVinoSession(spec, m.verified_path(spec), plan[g.name]), \
                f"openvino-onnx/{hit.variant}"
        else:
            sessions[g.name], c = open_chosen(m, g, plan[g.name], opts)
            chosen[g.name] = f"{c.chosen.backend}/{c.chosen.variant}"
        mark(f"{g.name} ({chosen[g.name]})")
    odo = Odometer(m, sessions, opts)
    from benchmarks.soak import RealisticStream

    fps = 1.0 / m.frame_interval_s if m.frame_interval_s else 20.0
    src = RealisticStream(m.input_height, m.input_width, fps=fps, imu_hz=fps * 10)
    mark("benchmark stream (frames it cycles over)")
    it = src.next()
    odo.step(it.frame, it.imu, timestamp=it.t_s, depth=it.depth)
    mark("first frame (no inference; imports OpenCV)")
    rss: list[float] = []
    step_s: list[float] = []
    for _ in range(steps):
        it = src.next()
        t = time.perf_counter()
        odo.step(it.frame, it.imu, timestamp=it.t_s, depth=it.depth)
        step_s.append(time.perf_counter() - t)
        rss.append(_status_mb("VmRSS"))
    by_mapping = rss_by_mapping()
    steady = float(np.median(rss[len(rss) // 2:]))
    stages.append((f"{steps} steps (steady)", round(steady, 1)))
    mark(f"{steps} steps, free heap trimmed")
    return {"mode": mode, "env": {k: os.environ[k] for k in ("MALLOC_ARENA_MAX",) if k in os.environ},
            "threads": threads, "steps": steps, "choices": chosen, "stages": stages,
            "peak_rss_mb": round(_status_mb("VmHWM"), 1), "steady_rss_mb": round(steady, 1),
            "rss_by_mapping_mb": by_mapping,
            "step_median_ms": round(float(np.median(step_s)) * 1e3, 2)}


def child_compare(model_dir: Path, steps: int, threads: int | None, work: Path, blocks: int = 16) -> dict[str, Any]:
    """One process: the default odometer (A) and one whose OpenVINO graphs are compiled from their ONNX
    files (B, ``ov-onnx``; the onnxruntime sessions are A's), stepped on the same frames in alternating blocks.

    Returns the step medians and their ratio, the largest pose difference over the run, and each
    swapped graph's largest output difference on random inputs."""
    from benchmarks.soak import RealisticStream
    from dbvio_runtime.odometer import Odometer, OdometerOptions
    from dbvio_runtime.openvino_backend import OpenVinoSession
    from dbvio_runtime.selection import trial_inputs

    opts = OdometerOptions(threads=threads, keep_trajectory=False)
    a = Odometer.from_dir(model_dir, options=opts)
    m = a.manifest
    plan_sessions = dict(a._sessions)
    out_diff: dict[str, float] = {}
    for g, c in a.graph_choices.items():
        if c["backend"] != "openvino":
            continue
        spec = m.graph(g).variant(c["variant"])
        s = OpenVinoSession(spec, m.verified_path(spec), a._sessions[g].threads)
        feeds = trial_inputs(spec)
        ref, got = a._sessions[g].run(feeds), s.run(feeds)
        out_diff[g] = float(max(np.abs(ref[n] - got[n]).max() for n in ref))
        plan_sessions[g] = s
    b = Odometer(m, plan_sessions, opts)
    fps = 1.0 / m.frame_interval_s if m.frame_interval_s else 20.0
    src = RealisticStream(m.input_height, m.input_width, fps=fps, imu_hz=fps * 10, p_long_gap=0.0)
    items = [src.next() for _ in range(blocks * steps)]
    times: dict[str, list[float]] = {"A": [], "B": []}
    pose_diff = 0.0
    for k in range(blocks):
        order = (("A", a), ("B", b)) if k % 2 == 0 else (("B", b), ("A", a))
        for name, odo in order:
            for it in items[k * steps:(k + 1) * steps]:
                t = time.perf_counter()
                r = odo.step(it.frame, it.imu, timestamp=it.t_s, depth=it.depth)
                if r.index > 0:
                    times[name].append(time.perf_counter() - t)
        pose_diff = max(pose_diff, float(np.abs(a.state().pose - b.state().pose).max()))
    ma, mb = float(np.median(times["A"])), float(np.median(times["B"]))
    return {"threads": threads, "default_ms": round(ma * 1e3, 2), "ov_onnx_ms": round(mb * 1e3, 2),
            "default_sources": {g: getattr(a._sessions[g], "source", "onnxruntime") for g in a.graph_choices},
            "ratio": round(mb / ma, 3), "steps_each": len(times["A"]), "max_pose_diff": pose_diff,
            "max_output_diff": out_diff, "load_avg": [round(x, 2) for x in os.getloadavg()]}


def run_mode(model_dir: Path, run: str, steps: int, threads: int, work: Path) -> dict[str, Any]:
    mode, _, env_tag = run.partition("+")
    env = dict(os.environ)
    if env_tag == "arena2":
        env["MALLOC_ARENA_MAX"] = "2"
    elif env_tag:
        raise ValueError(f"unknown variant {env_tag!r} in {run!r}")
    if mode not in MODES and mode != "compare":
        raise ValueError(f"unknown mode {mode!r} (one of {MODES})")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", mode, "--model", str(model_dir),
                          "--steps", str(steps), "--threads", str(threads), "--work", str(work)],
                         capture_output=True, text=True, timeout=600, check=True, env=env, cwd=root)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["run"] = run
    return res


def render(results: list[dict[str, Any]]) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['run']}: peak {r['peak_rss_mb']} MB, steady {r['steady_rss_mb']} MB "
                     f"(step median {r['step_median_ms']} ms, one loaded process)")
        prev = 0.0
        for name, v in r["stages"]:
            lines.append(f"  {name:48s} {v:7.1f}  {v - prev:+7.1f}")
            prev = v
        lines.append("  by mapping: " + ", ".join(f"{k} {v}" for k, v in r["rss_by_mapping_mb"].items()))
    return "\n".join(lines)


def pin_choices(model_dir: Path, threads: int, pins: list[str]) -> dict[str, str]:
    """Write ``GRAPH=BACKEND[:VARIANT]`` into the runtime's choice cache (as the default options key
    it at ``threads``): a loaded machine's first-load trial is noisy, and a memory figure is only
    comparable with the same choices.  Returns what was pinned."""
    from dbvio_runtime.manifest import Manifest
    from dbvio_runtime.odometer import OdometerOptions
    from dbvio_runtime.schedule import graph_levels, thread_plan
    from dbvio_runtime.selection import Candidate, ChoiceCache, candidates, choice_key, has_dynamic_int8

    opts = OdometerOptions(threads=threads, keep_trajectory=False)
    m = Manifest.load(model_dir)
    plan = thread_plan(graph_levels(m), opts.threads, opts.small_graph_threads, opts.parallel)
    cache = ChoiceCache(opts.resolved_graph_cache() / "choices")
    out = {}
    for pin in pins:
        name, _, label = pin.partition("=")
        backend, _, variant = label.partition(":")
        g = m.graph(name)
        cands = candidates(g, opts.backend, opts.int8_conv, has_dynamic_int8(m, g))
        chosen = Candidate(backend, variant or "default")
        if chosen not in cands:
            raise SystemExit(f"--pin {pin}: not a candidate of {name} ({[c.label for c in cands]})")
        cache.store(g, choice_key(g, cands, plan[name]), chosen, {"pinned_by": "benchmarks/int8_rss_breakdown.py"})
        out[name] = chosen.label
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="the int8 model folder")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1, help="OdometerOptions.threads (1: benchmarks/run.py's soaks)")
    ap.add_argument("--runs", nargs="*", default=list(DEFAULT_RUNS), help=f"modes, each optionally +arena2 ({MODES})")
    ap.add_argument("--compare", action="store_true",
                    help="also time the default against ov-onnx side by side and compare their outputs")
    ap.add_argument("--compare-threads", type=int, default=2, help="OdometerOptions.threads of --compare")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--pin", nargs="*", default=[], metavar="GRAPH=BACKEND[:VARIANT]",
                    help="after the warm-up, set these graphs' cached choices (e.g. rgb_encoder=openvino:qlinearconv)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--work", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        if args.child == "compare":
            print(json.dumps(child_compare(args.model, 5, args.threads, args.work)))
        else:
            print(json.dumps(child(args.model, args.child, args.steps, args.threads, args.work)))
        return 0
    with tempfile.TemporaryDirectory(prefix="dbvio-rss-") as tmp:
        work = Path(tmp)
        # warm-up: the choice cache (first load trials), the IR files and OpenVINO's model cache
        run_mode(args.model, "default", 2, args.threads, work)
        pinned = pin_choices(args.model, args.threads, args.pin) if args.pin else {}
        results = [run_mode(args.model, r, args.steps, args.threads, work) for r in args.runs]
        compare = run_mode(args.model, "compare", 5, args.compare_threads, work) if args.compare else None
    doc = {"model": str(args.model), "load_avg": [round(x, 2) for x in os.getloadavg()], "pinned": pinned,
           "results": results, "compare": compare}
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(render(results))
    if compare:
        print("side by side (one process, alternating blocks of 5 steps): " + json.dumps(compare))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
