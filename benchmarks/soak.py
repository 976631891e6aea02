"""Soak: run the torch-free runtime over a long synthetic stream and watch its memory.

    python benchmarks/soak.py --model DIR [--steps 10000] [--threads 2] [--json OUT]

Run in its own process (the harness starts it with ``subprocess``), so the figures are the
runtime's alone: no torch, no other model in memory.  RSS is sampled every
``--sample-every`` steps; *steady* is the second half of the run (after allocator and
onnxruntime arena warm-up), *drift* the max - min of RSS over it, and *slope* the
least-squares RSS growth over it in MB per 1000 steps.  The odometer keeps no trajectory
(``keep_trajectory=False``: a stream's trajectory grows by design, ~0.25 kB a frame).

``--stream realistic`` (the default) is a driver-like stream (:class:`RealisticStream`):
camera at 20 Hz with +-2 ms jitter, IMU at 200 Hz with +-0.3 ms jitter, dropped frames
(their IMU is passed on with the next delivered frame, as the odometer documents), short
IMU dropouts (a few samples, under ``max_imu_gap_s``: served) and long ones (over it: the
step raises ``ImuWindowError`` and the soak does what the odometer documents -- ``reset()``
and start a new stream with that frame; the frames whose interval the IMU does not cover
until it catches up are refused the same way, so one long dropout costs a few resets).  ``--stream uniform`` is the old clean stream.
The result adds the event counts, the latency medians of the first and last quartile of
the accepted steps, the largest IMU tail the odometer carried, and whether every output
was finite.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class DriverItem:
    """One delivered camera frame and the IMU that arrived since the previous delivered one."""

    frame: NDArray[np.uint8]
    depth: NDArray[np.float32]
    imu: NDArray[np.float64]
    t_s: float
    dropped_before: int  #: camera frames dropped since the previous delivered frame


class RealisticStream:
    """Camera + IMU with jitter, dropped frames and IMU dropouts; memory stays constant.

    IMU samples are delivered up to and including the first one at or after the frame time
    (the odometer's delivery rule); a dropped frame's samples stay pending for the next one.
    """

    def __init__(self, height: int, width: int, fps: float = 20.0, imu_hz: float = 200.0, seed: int = 0,
                 p_drop: float = 0.03, p_short_gap: float = 0.005, p_long_gap: float = 0.0005,
                 short_gap_s: float = 0.03, long_gap_s: float = 0.25, n_frames: int = 4, scale: float = 1.5):
        self.rng = np.random.default_rng(seed)
        fh, fw = int(round(height * scale)), int(round(width * scale))
        self.frames = [self.rng.integers(0, 256, (fh, fw, 3), dtype=np.uint8) for _ in range(n_frames)]
        self.depths = [self.rng.uniform(1.0, 40.0, (fh, fw)).astype(np.float32) for _ in range(n_frames)]
        self.frame_dt_s, self.imu_dt_s = 1.0 / fps, 1.0 / imu_hz
        self.p_drop, self.p_short_gap, self.p_long_gap = p_drop, p_short_gap, p_long_gap
        self.short_gap_s, self.long_gap_s = short_gap_s, long_gap_s
        self.k = 0  # camera tick
        self.imu_k = 0  # IMU tick
        self.t0 = 100.0
        self.pending: list[NDArray[np.float64]] = []
        self.silent_until_s = -np.inf
        self.events = {"frames_dropped": 0, "short_imu_gaps": 0, "long_imu_gaps": 0}

    def _imu_sample(self, t: float) -> NDArray[np.float64]:
        w = 2 * np.pi * 0.2
        gyro = [0.3 * np.sin(w * t), 0.2 * np.cos(0.7 * w * t), 0.1 * np.sin(1.3 * w * t)]
        acc = [0.3 * np.sin(w * t), 0.1, 9.81 + 0.2 * np.cos(w * t)]
        return np.r_[t, np.asarray(gyro) + 0.01 * self.rng.standard_normal(3),
                     np.asarray(acc) + 0.05 * self.rng.standard_normal(3)]

    def _imu_until(self, t_frame: float) -> None:
        """Emit IMU samples up to and including the first one at or after ``t_frame``."""
        while True:
            t = self.t0 - 0.05 + self.imu_k * self.imu_dt_s + self.rng.uniform(-3e-4, 3e-4)
            self.imu_k += 1
            if t < self.silent_until_s:
                continue
            u = self.rng.random()
            if u < self.p_long_gap:
                self.silent_until_s = t + self.long_gap_s
                self.events["long_imu_gaps"] += 1
                continue
            if u < self.p_long_gap + self.p_short_gap:
                self.silent_until_s = t + self.short_gap_s
                self.events["short_imu_gaps"] += 1
                continue
            self.pending.append(self._imu_sample(t))
            if t >= t_frame:
                return

    def next(self) -> DriverItem:
        dropped = 0
        while True:
            t = self.t0 + self.k * self.frame_dt_s + self.rng.uniform(-2e-3, 2e-3)
            self.k += 1
            self._imu_until(t)
            if self.k > 1 and self.rng.random() < self.p_drop:
                dropped += 1
                self.events["frames_dropped"] += 1
                continue
            block = np.array(self.pending).reshape(-1, 7)
            self.pending = []
            i = self.k % len(self.frames)
            return DriverItem(self.frames[i], self.depths[i], block, float(t), dropped)


def soak(model_dir: str | Path, steps: int, threads: int | None = 2, sample_every: int = 100,
         stream: str = "realistic", seed: int = 0, graph_cache: str = "auto", backend: str = "auto",
         int8_conv: str = "auto", low_memory: bool = False) -> dict:
    """Run ``steps`` odometer steps; return RSS samples and their summary (MiB), latency and events.

    ``backend``/``int8_conv`` force :class:`~dbvio_runtime.options.OdometerOptions`' choices
    (``"auto"``: what ``from_dir`` picks on this machine); ``low_memory``: the
    :meth:`~dbvio_runtime.options.OdometerOptions.low_memory` profile instead (it sets both)."""
    from benchmarks.memory import peak_rss_mb, rss_mb
    from benchmarks.workload import SyntheticStream
    from dbvio_runtime.errors import ImuWindowError
    from dbvio_runtime.odometer import Odometer, OdometerOptions

    rss_start = rss_mb()
    t0 = time.perf_counter()
    cache = None if graph_cache == "none" else graph_cache
    if low_memory:
        opts = OdometerOptions.low_memory(threads=threads, keep_trajectory=False, graph_cache=cache)
    else:
        opts = OdometerOptions(threads=threads, keep_trajectory=False, graph_cache=cache, backend=backend,
                               int8_conv=int8_conv)
    odo = Odometer.from_dir(model_dir, options=opts)
    load_s = time.perf_counter() - t0
    rss_loaded = rss_mb()
    m = odo.manifest
    if stream == "realistic":
        # at the model's training rate when it records one (a faster camera would be refused: FrameRateError)
        fps = 1.0 / m.frame_interval_s if m.frame_interval_s else 20.0
        src = RealisticStream(m.input_height, m.input_width, seed=seed, fps=fps, imu_hz=fps * 10)
    elif stream == "uniform":
        src = SyntheticStream(m.input_height, m.input_width, imu_per_frame=max(1, m.imu_samples - 1))
    else:
        raise ValueError(f"unknown stream {stream!r} (realistic or uniform)")
    samples: list[tuple[int, float]] = []
    step_s: list[float] = []
    resets = 0
    finite = True
    max_tail = 0
    for i in range(steps):
        it = src.next()
        t = time.perf_counter()
        try:
            r = odo.step(it.frame, it.imu, timestamp=it.t_s, depth=it.depth)
        except ImuWindowError:  # an IMU dropout longer than max_imu_gap_s: the documented reset
            odo.reset()
            resets += 1
            r = odo.step(it.frame, it.imu, timestamp=it.t_s, depth=it.depth)
        else:
            if r.index > 0:
                step_s.append(time.perf_counter() - t)
        finite &= bool(np.all(np.isfinite(r.pose)) and np.all(np.isfinite(r.attitude)))
        max_tail = max(max_tail, odo.state().imu_tail.shape[0])
        if i % sample_every == 0 or i == steps - 1:
            samples.append((i, rss_mb()))
    idx = np.array([s[0] for s in samples], dtype=np.float64)
    rss = np.array([s[1] for s in samples])
    half = rss[len(rss) // 2:]
    hidx = idx[len(idx) // 2:]
    slope = float(np.polyfit(hidx, half, 1)[0] * 1000) if half.size >= 2 else 0.0
    q = max(len(step_s) // 4, 1)
    return {
        "model": str(model_dir), "steps": steps, "threads": threads, "stream": stream, "graph_cache": graph_cache,
        "backend": opts.backend, "int8_conv": opts.int8_conv, "parallel": opts.parallel,
        "graph_choices": {g: f"{c.get('backend')}/{c.get('variant')}" for g, c in odo.graph_choices.items()},
        "rss_start_mb": round(rss_start, 2), "rss_after_load_mb": round(rss_loaded, 2),
        "peak_rss_mb": round(peak_rss_mb(), 2), "steady_rss_mb": round(float(np.median(half)), 2),
        "steady_drift_mb": round(float(half.max() - half.min()), 3),
        "steady_slope_mb_per_1000_steps": round(slope, 4),
        "load_ms": round(load_s * 1e3, 1), "step_median_ms": round(float(np.median(step_s)) * 1e3, 3),
        "first_quartile_median_ms": round(float(np.median(step_s[:q])) * 1e3, 3),
        "last_quartile_median_ms": round(float(np.median(step_s[-q:])) * 1e3, 3),
        "accepted_inference_steps": len(step_s), "imu_gap_resets": resets,
        "events": dict(getattr(src, "events", {})), "max_imu_tail_samples": int(max_tail),
        "outputs_finite": bool(finite),
        "samples": [(int(i), round(float(r), 2)) for i, r in samples],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="model folder (manifest.json + graphs)")
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sample-every", type=int, default=100)
    ap.add_argument("--stream", choices=("realistic", "uniform"), default="realistic")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--graph-cache", default="auto",
                    help="optimised-graph cache folder, 'auto' (the runtime default) or 'none'")
    ap.add_argument("--backend", default="auto", help="OdometerOptions.backend (auto, onnxruntime, openvino)")
    ap.add_argument("--int8-conv", default="auto", help="OdometerOptions.int8_conv (auto, conv_gemm, qlinearconv)")
    ap.add_argument("--low-memory", action="store_true",
                    help="OdometerOptions.low_memory() (onnxruntime, QLinearConv, graphs one after the other)")
    ap.add_argument("--json", type=Path, help="write the result here (default: stdout)")
    args = ap.parse_args(argv)
    res = soak(args.model, args.steps, args.threads, args.sample_every, args.stream, args.seed, args.graph_cache,
               args.backend, args.int8_conv, args.low_memory)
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
