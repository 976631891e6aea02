"""Soak: run the torch-free runtime over a long synthetic stream and watch its memory.

    python benchmarks/soak.py --model DIR [--steps 10000] [--threads 2] [--json OUT]

Run in its own process (the harness starts it with ``subprocess``), so the figures are the
runtime's alone: no torch, no other model in memory.  RSS is sampled every
``--sample-every`` steps; *steady* is the second half of the run (after allocator and
onnxruntime arena warm-up), *drift* the max - min of RSS over it, and *slope* the
least-squares RSS growth over it in MB per 1000 steps.  The odometer keeps no trajectory
(``keep_trajectory=False``: a stream's trajectory grows by design, ~0.25 kB a frame).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def soak(model_dir: str | Path, steps: int, threads: int | None = 2, sample_every: int = 100) -> dict:
    """Run ``steps`` odometer steps; return RSS samples and their summary (MiB)."""
    from benchmarks.memory import peak_rss_mb, rss_mb
    from benchmarks.workload import SyntheticStream
    from dbvio_runtime.odometer import Odometer, OdometerOptions

    rss_start = rss_mb()
    t0 = time.perf_counter()
    odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=threads, keep_trajectory=False))
    load_s = time.perf_counter() - t0
    rss_loaded = rss_mb()
    m = odo.manifest
    stream = SyntheticStream(m.input_height, m.input_width, imu_per_frame=max(1, m.imu_samples - 1))
    samples: list[tuple[int, float]] = []
    step_s: list[float] = []
    for i in range(steps):
        it = stream.next()
        t = time.perf_counter()
        odo.step(it.frame, it.imu, timestamp=it.t_s, depth=it.depth)
        step_s.append(time.perf_counter() - t)
        if i % sample_every == 0 or i == steps - 1:
            samples.append((i, rss_mb()))
    idx = np.array([s[0] for s in samples], dtype=np.float64)
    rss = np.array([s[1] for s in samples])
    half = rss[len(rss) // 2:]
    hidx = idx[len(idx) // 2:]
    slope = float(np.polyfit(hidx, half, 1)[0] * 1000) if half.size >= 2 else 0.0
    return {
        "model": str(model_dir), "steps": steps, "threads": threads,
        "rss_start_mb": round(rss_start, 2), "rss_after_load_mb": round(rss_loaded, 2),
        "peak_rss_mb": round(peak_rss_mb(), 2), "steady_rss_mb": round(float(np.median(half)), 2),
        "steady_drift_mb": round(float(half.max() - half.min()), 3),
        "steady_slope_mb_per_1000_steps": round(slope, 4),
        "load_ms": round(load_s * 1e3, 1), "step_median_ms": round(float(np.median(step_s)) * 1e3, 3),
        "samples": [(int(i), round(float(r), 2)) for i, r in samples],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="model folder (manifest.json + graphs)")
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sample-every", type=int, default=100)
    ap.add_argument("--json", type=Path, help="write the result here (default: stdout)")
    args = ap.parse_args(argv)
    res = soak(args.model, args.steps, args.threads, args.sample_every)
    text = json.dumps(res, indent=1)
    if args.json:
        args.json.write_text(text + "\n", encoding="utf-8")
    else:
        print(text)
    if "torch" in sys.modules:  # the runtime must stay torch-free; say so if it did not
        print("warning: torch was imported during the soak", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
