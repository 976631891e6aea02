"""The benchmark harness: every figure of issue 7 in one run, side by side.

    python benchmarks/run.py --out DIR [--quick] [--configs paper,small] [--cache DIR]

Writes ``DIR/bench.json`` (machine-readable; per config at least ``torch_eager_ms``,
``torch_bf16_ms``, ``ort_fp32_ms``, ``ort_int8_ms``, ``floor_ms``, ``glue_ms``, ``rss_mb``)
and ``DIR/bench.md`` (the tables).  For each config a randomly initialised ``DBVIO`` (seed 0)
is exported with the project's exporter (fp32 + ``int8/``; cached in ``--cache``), then

* torch eager fp32, torch bf16 autocast, onnxruntime fp32 and int8 (and, where openvino is
  installed, OpenVINO fp32 and int8: :mod:`benchmarks.openvino_bench`) full steps are timed
  **interleaved in blocks** in this process (same threads: ``torch.set_num_threads`` and
  ORT ``intra_op_num_threads``), medians and p90 of the full step; the ORT steps are the
  shipped ``Odometer.step`` (pre-processing included), torch gets pre-processed tensors;
* per-graph latency and the step breakdown come from timed sessions inside those steps;
* the compute floor is FLOPs/step (``torch.utils.flop_counter``) / the peak fp32 GEMM
  rate measured in this run (NumPy and ORT MatMul, best size, before and after);
* memory (peak and steady RSS, drift over the soak) is measured in a separate process
  running only the runtime (``benchmarks/soak.py``); import time in fresh interpreters.

``--quick`` (CI smoke test, < 60 s): the small config only, the fast TorchScript exporter,
few repeats, a 200-step soak, no training-throughput section.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from dbvio_runtime import cpu

CONFIGS = ("paper", "small")


def _load_avg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


#: folder (beside int8/) of the previous int8 scheme -- every conv a QLinearConv -- timed beside the default
QLINEARCONV = "int8_qlinearconv"


def export_cached(name: str, cache: Path, quick: bool, seed: int = 0) -> tuple[Any, Path, float]:
    """The config's model (seeded) and its exported folder (fp32 + int8/), reused when it matches."""
    import torch

    from dbvio_train.model import DBVIO
    from dbvio_train.model.config import ModelConfig
    from dbvio_export.quantize import export_int8
    from dbvio_export.to_onnx import export_model

    cfg = getattr(ModelConfig, name)()
    torch.manual_seed(seed)
    model = DBVIO(cfg).eval()
    exporter = "torchscript" if quick else "auto"
    out = cache / f"{name}-{exporter}-s{seed}"
    tag = {"bench_seed": seed, "bench_config": cfg.to_dict(), "bench_exporter": exporter,
           "bench_export_source": _export_source_digest()}
    paths = [out / "manifest.json", out / "int8" / "manifest.json", out / QLINEARCONV / "manifest.json"]
    if all(p.is_file() for p in paths):
        meta = json.loads(paths[0].read_text()).get("meta", {})
        if all(meta.get(k) == v for k, v in tag.items()):
            return model, out, 0.0
    t0 = time.perf_counter()
    export_model(model, out, meta=tag, int8=True, exporter=exporter)
    # the previous int8 scheme (every conv a QDQ Conv -> QLinearConv), timed beside the default
    export_int8(out, json.loads(paths[0].read_text()), conv_gemm=False, dest=out / QLINEARCONV)
    return model, out, time.perf_counter() - t0


def _export_source_digest() -> str:
    """sha256 of the exporter's sources: a cached export made by other code is rebuilt.

    The manifest is written through the runtime's dataclasses (``dbvio_runtime/manifest.py``), so that
    file is part of the exporter's sources too."""
    import hashlib

    repo = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in [*sorted((repo / "export").glob("*.py")), repo / "dbvio_runtime" / "manifest.py"]:
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _soak(model_dir: Path, steps: int, threads: int, graph_cache: str | Path = "auto", *extra: str) -> dict:
    out = subprocess.run([sys.executable, str(Path(__file__).with_name("soak.py")), "--model", str(model_dir),
                          "--steps", str(steps), "--threads", str(threads), "--graph-cache", str(graph_cache),
                          "--sample-every", str(max(1, steps // 100)), *extra],
                         capture_output=True, text=True, timeout=1800, check=True)
    return json.loads(out.stdout)


def bench_config(name: str, args: argparse.Namespace, peak_gflops: float, peak_int8: Any) -> dict[str, Any]:
    """All latency/FLOP/memory figures of one config."""
    from benchmarks import int8_targets, openvino_bench
    from benchmarks.pipeline import TimedOdometer, time_preprocessing
    from benchmarks.timing import interleaved
    from benchmarks.torch_step import step_fn
    from dbvio_runtime.options import OdometerOptions
    from dbvio_train.model.profile import profile_step

    model, model_dir, export_s = export_cached(name, args.cache, args.quick)
    prof = profile_step(model.cfg, name)
    graph_cache = args.out / "graph_cache" / name
    shutil.rmtree(graph_cache, ignore_errors=True)
    # memory first, in fresh processes: the first load (builds the optimised-graph cache), then
    # the shipped steady state (cache warm), then without a cache
    soak_steps = args.soak_steps if args.soak_steps is not None else (200 if args.quick else
                                                                       (10_000 if name == "small" else 100))
    soak_first = _soak(model_dir, min(soak_steps, 20), args.soak_threads, graph_cache)
    soak = _soak(model_dir, soak_steps, args.soak_threads, graph_cache)
    soak_nocache = _soak(model_dir, min(soak_steps, 20), args.soak_threads, "none")
    # the int8 folder as from_dir loads it by default (backend / conv form chosen here): first load, then
    # warm; at the threads its step is timed at, so that its peak RSS is the timed configuration's (a
    # thread budget of 1 runs the graphs one after the other: less memory than the default's parallel step)
    _soak(model_dir / "int8", 5, args.threads, graph_cache)
    soak_int8 = _soak(model_dir / "int8", min(soak_steps, 1000), args.threads, graph_cache)
    # the memory-first profile (OdometerOptions.low_memory()), timed below at the same threads
    soak_int8_lowmem = _soak(model_dir / "int8", min(soak_steps, 1000), args.threads, graph_cache,
                             *int8_targets.LOW_MEMORY_ARGS)
    if not args.keep_samples:
        for s_ in (soak_first, soak, soak_nocache, soak_int8, soak_int8_lowmem):
            s_.pop("samples", None)
    variants = {"ort_fp32": (model_dir, True), "ort_int8": (model_dir / "int8", True),
                "ort_int8_qlinearconv": (model_dir / QLINEARCONV, True),
                "ort_fp32_sequential": (model_dir, False), "ort_int8_sequential": (model_dir / "int8", False)}
    odos = {k: TimedOdometer.load(d, threads=args.threads, parallel=par, graph_cache=graph_cache)
            for k, (d, par) in variants.items()}
    # timed as it is soaked: the profile's own settings, not a copy of them
    low = OdometerOptions.low_memory()
    odos["int8_low_memory"] = TimedOdometer.load(model_dir / "int8", threads=args.threads, parallel=low.parallel,
                                                 graph_cache=graph_cache, backend=low.backend, int8_conv=low.int8_conv)
    # the same graphs on OpenVINO (fp32; int8 QDQ; the lowered int8 where OpenVINO reads it; QDQ with
    # OpenVINO encoders): see benchmarks/openvino_bench.py
    ov_odos, ov_skipped = openvino_bench.load_variants(openvino_bench.variant_folders(model_dir, QLINEARCONV),
                                                       args.threads, graph_cache)
    odos.update(ov_odos)
    # what Odometer.from_dir picks with default options (measured per graph at first load, then cached),
    # and the same in front of the stereo depth source
    choices: dict[str, Any] = {}
    odos["default_int8"] = TimedOdometer.load(model_dir / "int8", threads=args.threads, graph_cache=graph_cache,
                                              backend="auto", choices=choices)
    with_stereo = TimedOdometer.load(model_dir / "int8", threads=args.threads, graph_cache=graph_cache, backend="auto")
    stereo = int8_targets.stereo_step(model.cfg.height, model.cfg.width)
    stereo_half = int8_targets.stereo_step(model.cfg.height, model.cfg.width, rectified_scale=0.5)
    start = {k: o.start() for k, o in odos.items()}
    with_stereo.start()
    fns = {"torch_eager": step_fn(model), "torch_bf16": step_fn(model, bf16=True), **{k: o.step for k, o in odos.items()},
           "stereo_depth": stereo, "stereo_depth_half_res": stereo_half,
           "default_int8_with_stereo": lambda: (stereo(), with_stereo.step())}
    timings = interleaved(fns, args.repeats, block=args.block)
    bd = {k: o.breakdown() for k, o in odos.items()}
    pre = {k: v.to_dict() for k, v in time_preprocessing(model_dir, repeats=args.repeats).items()}

    flops = prof.flops_step
    floor_ms = flops / (peak_gflops * 1e9) * 1e3
    med = {k: t.median_ms for k, t in timings.items()}
    graph_eff = {}
    for g, stats in bd["ort_fp32"]["graphs"].items():
        f = prof.flops.get(g, 0)
        if f:
            gflops = f / (stats["median_ms"] * 1e-3) / 1e9
            graph_eff[g] = {"gflop": round(f / 1e9, 4), "achieved_gflops": round(gflops, 1),
                            "fraction_of_peak": round(gflops / peak_gflops, 3)}
    enc = [g for g in ("rgb_encoder", "depth_encoder") if g in graph_eff]
    enc_flops = sum(prof.flops[g] for g in enc)
    # the encoders may run side by side (one core each): their FLOPs over the wall time they covered
    enc_ms = odos["ort_fp32"].covered_median_ms(enc) if enc else 0.0
    res: dict[str, Any] = {
        "config": name, "input_hw": [model.cfg.height, model.cfg.width], "width_mult": model.cfg.width_mult,
        "params_step": prof.params_step, "gflop_step": round(flops / 1e9, 4),
        "torch_eager_ms": round(med["torch_eager"], 3), "torch_bf16_ms": round(med["torch_bf16"], 3),
        "ort_fp32_ms": round(med["ort_fp32"], 3), "ort_int8_ms": round(med["ort_int8"], 3),
        "floor_ms": round(floor_ms, 3),
        "glue_ms": bd["ort_fp32"]["glue"]["median_ms"], "glue_fraction": bd["ort_fp32"]["glue_fraction"],
        "int8_glue_ms": bd["ort_int8"]["glue"]["median_ms"],
        "rss_mb": soak["peak_rss_mb"], "steady_rss_mb": soak["steady_rss_mb"],
        "rss_drift_mb": soak["steady_drift_mb"], "soak": soak, "soak_first_load": soak_first,
        "soak_no_graph_cache": soak_nocache,
        "ort_fp32_sequential_ms": round(med["ort_fp32_sequential"], 3),
        "ort_int8_sequential_ms": round(med["ort_int8_sequential"], 3),
        "ort_int8_qlinearconv_ms": round(med["ort_int8_qlinearconv"], 3),
        "ratios": {
            "qlinearconv_over_conv_gemm_int8": round(med["ort_int8_qlinearconv"] / med["ort_int8"], 3),
            "eager_over_ort_fp32": round(med["torch_eager"] / med["ort_fp32"], 3),
            "sequential_over_parallel_fp32": round(med["ort_fp32_sequential"] / med["ort_fp32"], 3),
            "sequential_over_parallel_int8": round(med["ort_int8_sequential"] / med["ort_int8"], 3),
            "int8_over_bf16": round(med["ort_int8"] / med["torch_bf16"], 3),
            "bf16_over_eager": round(med["torch_bf16"] / med["torch_eager"], 3),
            "floor_over_ort_fp32": round(floor_ms / med["ort_fp32"], 3),
            "encoders_fraction_of_peak": round(enc_flops / (enc_ms * 1e-3) / 1e9 / peak_gflops, 3) if enc_ms else None,
        },
        "int8_hz": round(1e3 / med["ort_int8"], 2),
        "timings": {k: t.to_dict() for k, t in timings.items()},
        "breakdown": bd, "preprocessing_direct": pre, "graph_efficiency": graph_eff,
        "warmup": {**start, "torch_eager_first_ms": timings["torch_eager"].first_ms,
                   "torch_bf16_first_ms": timings["torch_bf16"].first_ms},
        "flops_by_part_gflop": {k: round(v / 1e9, 4) for k, v in prof.flops.items()},
        "export_s": round(export_s, 1), "model_dir": str(model_dir),
    }
    res.update(openvino_bench.results(odos, med, bd, ov_skipped, enc))
    res.update(int8_targets.results(med, timings, flops, peak_int8, soak_int8,
                                    {g: c.to_dict() for g, c in choices.items()}, soak_int8_lowmem))
    return res


def _md_table(rows: list[list[str]], head: list[str]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render_markdown(doc: dict[str, Any]) -> str:
    """The human-readable report of ``bench.json``."""
    from benchmarks import int8_targets, openvino_bench

    env, out = doc["environment"], []
    out.append(f"# dbvio benchmark ({'quick' if doc['quick'] else 'full'})\n")
    out.append(f"{env['cpu']} · {env['cpu_count']} CPUs · threads {doc['threads']} · onnxruntime "
               f"{env['onnxruntime']} · torch {env['torch']} · flags {' '.join(env['cpu_flags'])}  ")
    out.append(f"load average at start {env['load_avg_start']}, at end {env['load_avg_end']} "
               "(shared machine: read the ratios, measured side by side)  ")
    pk = doc["peak_gemm"]
    out.append(f"peak fp32 GEMM {pk['peak_gflops']:.1f} GFLOP/s (NumPy {pk['before']['numpy_gflops']}, "
               f"ORT {pk['before']['ort_gflops']}; after: best {pk['after']['peak_gflops']:.1f})  ")
    imp = doc["import"]
    out.append(f"`import dbvio_runtime` {imp['dbvio_runtime']['import_ms']:.1f} ms (torch loaded: "
               f"{imp['dbvio_runtime']['torch_loaded']}, onnxruntime loaded: {imp['dbvio_runtime']['onnxruntime_loaded']}); "
               f"`import dbvio_runtime.odometer` + sessions {imp['dbvio_runtime.sessions']['import_ms']:.1f} ms\n")
    head = ["config", "GFLOP/step", "torch eager", "torch bf16", "ORT fp32", "ORT int8", "floor", "glue",
            "eager/ORT fp32", "int8/bf16", "int8 Hz", "enc. % peak", "peak RSS", "RSS drift"]
    rows = []
    for c in doc["configs"].values():
        r = c["ratios"]
        rows.append([c["config"], f"{c['gflop_step']:.2f}", f"{c['torch_eager_ms']:.1f}", f"{c['torch_bf16_ms']:.1f}",
                     f"{c['ort_fp32_ms']:.1f}", f"{c['ort_int8_ms']:.1f}", f"{c['floor_ms']:.1f}",
                     f"{c['glue_ms']:.2f} ({100 * c['glue_fraction']:.1f} %)", f"{r['eager_over_ort_fp32']:.2f}x",
                     f"{r['int8_over_bf16']:.2f}", f"{c['int8_hz']:.1f}",
                     "-" if r["encoders_fraction_of_peak"] is None else f"{100 * r['encoders_fraction_of_peak']:.0f} %",
                     f"{c['rss_mb']:.0f} MB", f"{c['rss_drift_mb']:.2f} MB / {c['soak']['steps']}"])
    out.append("## Full step (ms, medians; ORT = `Odometer.step` incl. pre-processing)\n")
    out.append(_md_table(rows, head) + "\n")
    for c in doc["configs"].values():
        out.append(f"## {c['config']}: per graph (ms) and breakdown\n")
        rows = []
        f32, i8 = c["breakdown"]["ort_fp32"], c["breakdown"]["ort_int8"]
        for g, s in f32["graphs"].items():
            q = i8["graphs"].get(g, {})
            eff = c["graph_efficiency"].get(g)
            rows.append([g, f"{s['median_ms']:.3f}", f"{s['p90_ms']:.3f}", f"{q.get('median_ms', float('nan')):.3f}",
                         f"{q.get('p90_ms', float('nan')):.3f}",
                         "-" if not eff else f"{eff['gflop']:.3f}", "-" if not eff else f"{eff['achieved_gflops']:.0f}",
                         "-" if not eff else f"{100 * eff['fraction_of_peak']:.0f} %"])
        rows.append(["glue (step - time in graphs)", f"{f32['glue']['median_ms']:.3f}", f"{f32['glue']['p90_ms']:.3f}",
                     f"{i8['glue']['median_ms']:.3f}", f"{i8['glue']['p90_ms']:.3f}", "", "", ""])
        rows.append(["full step", f"{f32['step']['median_ms']:.3f}", f"{f32['step']['p90_ms']:.3f}",
                     f"{i8['step']['median_ms']:.3f}", f"{i8['step']['p90_ms']:.3f}", f"{c['gflop_step']:.3f}", "", ""])
        out.append(_md_table(rows, ["graph", "fp32 median", "fp32 p90", "int8 median", "int8 p90", "GFLOP",
                                    "fp32 GFLOP/s", "fp32 % peak"]) + "\n")
        pre = ", ".join(f"{k} {v['median_ms']:.3f}" for k, v in c["preprocessing_direct"].items())
        w = c["warmup"]
        out.append(f"glue pieces called directly (ms): {pre}  ")
        out.append(f"load + first steps (ms): fp32 load {w['ort_fp32']['load_ms']:.0f}, first inference step "
                   f"{w['ort_fp32']['first_step_ms']:.1f}; int8 load {w['ort_int8']['load_ms']:.0f}, first "
                   f"{w['ort_int8']['first_step_ms']:.1f}; torch eager first {w['torch_eager_first_ms']:.1f}, bf16 "
                   f"first {w['torch_bf16_first_ms']:.1f}  ")
        r = c["ratios"]
        out.append(f"graph schedule (same run): sequential policy fp32 {c['ort_fp32_sequential_ms']:.1f} ms "
                   f"({r['sequential_over_parallel_fp32']:.2f}x the parallel step), int8 "
                   f"{c['ort_int8_sequential_ms']:.1f} ms ({r['sequential_over_parallel_int8']:.2f}x)  ")
        out.append(openvino_bench.render(c))
        out.append(int8_targets.render(c))
        w8 = w["default_int8"]
        out.append(f"default int8 load {w8['load_ms']:.0f} ms (includes the per-graph trials when the choice is not "
                   f"cached), first step {w8['first_step_ms']:.1f} ms  ")
        q = c["breakdown"]["ort_int8_qlinearconv"]["graphs"]
        enc = ", ".join(f"{g} {q[g]['median_ms']:.1f} vs {i8['graphs'][g]['median_ms']:.1f}"
                        for g in ("rgb_encoder", "depth_encoder") if g in q)
        out.append(f"int8 convolutions (same run): every conv a QLinearConv {c['ort_int8_qlinearconv_ms']:.1f} ms "
                   f"({r['qlinearconv_over_conv_gemm_int8']:.2f}x the default step, which lowers the large ones to "
                   f"im2col + integer GEMM); encoders (ms, QLinearConv vs default): {enc}  ")
        s = c["soak"]
        out.append(f"memory (fp32 runtime alone, {s['steps']} steps, optimised-graph cache warm): after load "
                   f"{s['rss_after_load_mb']:.0f} MB, peak "
                   f"{s['peak_rss_mb']:.0f} MB, steady {s['steady_rss_mb']:.0f} MB, drift {s['steady_drift_mb']:.2f} MB, "
                   f"slope {s['steady_slope_mb_per_1000_steps']:.3f} MB/1000 steps  ")
        f1, nc = c["soak_first_load"], c["soak_no_graph_cache"]
        out.append(f"memory, first load (builds the cache): peak {f1['peak_rss_mb']:.0f} MB, load {f1['load_ms']:.0f} ms; "
                   f"no cache: peak {nc['peak_rss_mb']:.0f} MB, load {nc['load_ms']:.0f} ms; warm cache load "
                   f"{s['load_ms']:.0f} ms; process before loading: {s['rss_start_mb']:.0f} MB\n")
    if doc.get("training"):
        out.append("## Training data path and throughput (small config)\n")
        out.append("```\n" + json.dumps(doc["training"], indent=1) + "\n```\n")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (bench.md, bench.json)")
    ap.add_argument("--quick", action="store_true", help="CI smoke mode: small config, few repeats (< 60 s)")
    ap.add_argument("--configs", default=None, help="comma list of paper,small (default: both; --quick: small)")
    ap.add_argument("--cache", type=Path, default=None, help="exported-model cache (default: OUT/models)")
    ap.add_argument("--threads", type=int, default=2, help="torch and onnxruntime intra-op threads")
    ap.add_argument("--repeats", type=int, default=None, help="timed steps per variant")
    ap.add_argument("--block", type=int, default=3, help="interleaving block size")
    ap.add_argument("--soak-steps", type=int, default=None, help="default: 10000 small, 100 paper, 200 quick")
    ap.add_argument("--soak-threads", type=int, default=1,
                    help="intra-op threads of the fp32 memory soaks (1 keeps them short on shared cores); the int8 "
                         "soaks run at --threads, the configuration whose step is timed")
    ap.add_argument("--no-training", action="store_true", help="skip the training-throughput section")
    ap.add_argument("--keep-samples", action="store_true", help="keep the soak's RSS samples in bench.json")
    args = ap.parse_args(argv)
    configs = [c.strip() for c in (args.configs or ("small" if args.quick else ",".join(CONFIGS))).split(",") if c.strip()]
    bad = [c for c in configs if c not in CONFIGS]
    if bad:
        ap.error(f"unknown configs {bad}; choose from {CONFIGS}")
    if args.repeats is None:
        args.repeats = 6 if args.quick else 15
    args.out.mkdir(parents=True, exist_ok=True)
    args.cache = args.cache or args.out / "models"

    import numpy as np
    import onnxruntime
    import torch

    from benchmarks.import_time import measure_import
    from benchmarks.peak import measure_peak_gemm, measure_peak_int8_gemm

    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    load_start = _load_avg()
    imports = {m: measure_import(m, repeats=1 if args.quick else 3) for m in ("dbvio_runtime", "dbvio_runtime.sessions")}
    sizes = (256, 512) if args.quick else (512, 1024, 2048)
    peak_before = measure_peak_gemm(sizes, threads=args.threads)
    peak_int8 = measure_peak_int8_gemm(sizes, threads=args.threads)
    results = {c: bench_config(c, args, peak_before.peak_gflops, peak_int8) for c in configs}
    peak_after = measure_peak_gemm(sizes, threads=args.threads)
    training = None
    if not args.quick and not args.no_training:
        from benchmarks.train_speed import measure_training

        training = measure_training(threads=args.threads)
    doc = {
        "quick": args.quick, "threads": args.threads, "configs": results, "training": training,
        "peak_int8_gemm": peak_int8.to_dict(),
        "peak_gemm": {"before": peak_before.to_dict(), "after": peak_after.to_dict(),
                      "peak_gflops": round(peak_before.peak_gflops, 1),
                      "note": "floor_ms uses the 'before' peak (measured in this run before the configs)"},
        "import": imports,
        "environment": {"cpu": cpu.cpu_model(), "cpu_count": os.cpu_count(),
                        "physical_cores": cpu.physical_cores(), "int8_dot_product": cpu.has_int8_dot(),
                        "native_bf16": cpu.has_native_bf16(), "cpu_flags": cpu.reported_flags(), "python": platform.python_version(),
                        "onnxruntime": onnxruntime.__version__, "torch": torch.__version__, "numpy": np.__version__,
                        "load_avg_start": load_start, "load_avg_end": _load_avg()},
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    (args.out / "bench.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    (args.out / "bench.md").write_text(render_markdown(doc), encoding="utf-8")
    print(render_markdown(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
