"""Stereo depth for DGF: accuracy against rendered depth and cost, at the paper and small input sizes.

    python benchmarks/stereo_depth.py [--sizes 64x128,128x256,256x512] [--baseline-m 0.54]
                                      [--frames 8] [--repeats 20] [--threads 1] [--json OUT]

Renders a left/right pair of the synthetic world (a street drive and a KITTI-00 replay, KITTI's
0.54 m baseline) at each size, runs :class:`dbvio_runtime.stereo.StereoDepthSource` (rectify,
SGBM, depth back in the left camera's pixels) and reports, over rendered depths in 1-20 m,
the median and p90 of ``|d_stereo - d| / d``, the valid fraction (pixels with a depth), and
the median / p90 latency of one call (OpenCV threads set by ``--threads``: the runtime's step
runs beside it).  ``HxW@s`` matches at ``s`` times the resolution (``rectified_scale``).  Needs the training package (the renderer); the source itself is torch-free.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def stereo_errors(src: Any, pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, float]:
    """``(|d_stereo - d| / d over the valid pixels, valid fraction)`` against rendered depth in [1, 20] m,
    over ``(left, right, rendered depth)`` pairs: the accuracy definition of the benchmark and the tests."""
    errs, valid, total = [], 0, 0
    for left, right, gt in pairs:
        d = src(left, right)
        m = (gt >= 1.0) & (gt <= 20.0)
        ok = m & (d > 0)
        errs.append(np.abs(d[ok] - gt[ok]) / gt[ok])
        valid += int(ok.sum())
        total += int(m.sum())
    return np.concatenate(errs), valid / total


def measure(height: int, width: int, baseline_m: float, frames: int, repeats: int,
            rectified_scale: float = 1.0) -> dict[str, Any]:
    from dbvio_runtime.stereo import StereoDepthSource
    from dbvio_train.data.synthetic import make_sequence

    seqs = [make_sequence(p, seconds=3.0, height=height, width=width, seed=s, stereo_baseline_m=baseline_m)
            for p, s in (("car", 3), ("kitti_replay", 5))]
    cam = seqs[0].camera
    t0 = time.perf_counter()
    src = StereoDepthSource(cam, cam, seqs[0].T_right_left, min_depth_m=1.0, rectified_scale=rectified_scale)
    build_ms = (time.perf_counter() - t0) * 1e3
    pairs = []
    for s in seqs:
        for i in np.linspace(0, len(s) - 1, frames // len(seqs)).astype(int):
            pairs.append((s.load_rgb(i), s.load_right_rgb(i), s.load_depth(i)))
    e, valid_fraction = stereo_errors(src, pairs)
    times = []
    for r in range(repeats):
        left, right, _ = pairs[r % len(pairs)]
        t = time.perf_counter()
        src(left, right)
        times.append(time.perf_counter() - t)
    t_ms = np.asarray(times) * 1e3
    return {"size_hw": [height, width], "rectified_scale": rectified_scale, "baseline_m": baseline_m, "num_disparities": src.num_disparities,
            "frames": len(pairs), "median_rel_err": round(float(np.median(e)), 5),
            "p90_rel_err": round(float(np.percentile(e, 90)), 5), "frac_rel_err_over_10pct": round(float((e > 0.1).mean()), 4),
            "valid_fraction": round(valid_fraction, 4), "median_ms": round(float(np.median(t_ms)), 3),
            "p90_ms": round(float(np.percentile(t_ms, 90)), 3), "build_ms": round(build_ms, 1)}


def main(argv: list[str] | None = None) -> int:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="64x128,128x256,256x512,256x512@0.5",
                    help="HxW[@rectified_scale] list (small, mid, paper, paper matched at half resolution)")
    ap.add_argument("--baseline-m", type=float, default=0.54)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)
    rows = []
    print(f"{'size':>13} {'ndisp':>5} {'median |dd|/d':>13} {'p90':>7} {'valid':>6} {'median ms':>9} {'p90 ms':>7}")
    for s in args.sizes.split(","):
        hw, _, sc = s.partition("@")
        h, w = (int(x) for x in hw.lower().split("x"))
        r = measure(h, w, args.baseline_m, args.frames, args.repeats, float(sc) if sc else 1.0)
        rows.append(r)
        print(f"{s:>13} {r['num_disparities']:>5} {100 * r['median_rel_err']:>12.2f}% {100 * r['p90_rel_err']:>6.1f}% "
              f"{r['valid_fraction']:>6.3f} {r['median_ms']:>9.2f} {r['p90_ms']:>7.2f}")
    if args.json:
        import os
        import subprocess

        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[1]).stdout.strip()
        Path(args.json).write_text(json.dumps({"commit": commit, "threads": args.threads,
                                               "load_average": [round(x, 2) for x in os.getloadavg()],
                                               "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
