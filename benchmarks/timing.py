"""Timing utilities: warm-up kept apart, medians and p90 over repeats, block-interleaved runs."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Timing:
    """Latency statistics of one measured callable (ms); ``first_ms`` is the first (warm-up) call."""

    name: str
    n: int
    median_ms: float
    p90_ms: float
    mean_ms: float
    min_ms: float
    first_ms: float | None = None
    p99_ms: float | None = None

    def to_dict(self) -> dict[str, float | int | str | None]:
        return {"name": self.name, "n": self.n, "median_ms": round(self.median_ms, 3), "p90_ms": round(self.p90_ms, 3),
                "p99_ms": None if self.p99_ms is None else round(self.p99_ms, 3),
                "mean_ms": round(self.mean_ms, 3), "min_ms": round(self.min_ms, 3),
                "first_ms": None if self.first_ms is None else round(self.first_ms, 3)}


def summarize(name: str, times_s: list[float] | np.ndarray, first_s: float | None = None) -> Timing:
    """Statistics of a list of durations in seconds."""
    t = np.asarray(times_s, dtype=np.float64) * 1e3
    if t.size == 0:
        raise ValueError(f"{name}: no timings")
    return Timing(name, int(t.size), float(np.median(t)), float(np.percentile(t, 90)), float(t.mean()), float(t.min()),
                  None if first_s is None else first_s * 1e3, float(np.percentile(t, 99)))


def time_call(fn: Callable[[], object]) -> float:
    """One call's wall time (s)."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def time_fn(name: str, fn: Callable[[], object], repeats: int, warmup: int = 1) -> Timing:
    """``warmup`` untimed calls (the first one's time is kept as ``first_ms``), then ``repeats`` timed."""
    first = time_call(fn) if warmup > 0 else None
    for _ in range(max(0, warmup - 1)):
        fn()
    return summarize(name, [time_call(fn) for _ in range(repeats)], first)


def interleaved(fns: Mapping[str, Callable[[], object]], repeats: int, block: int = 3,
                warmup: int = 1) -> dict[str, Timing]:
    """Time several callables side by side: after each one's warm-up, run them in round-robin
    blocks of ``block`` calls until each has ``repeats`` timings, so that machine load drifts
    hit every variant alike.  Blocks (not single calls) keep each variant's caches warm."""
    firsts: dict[str, float | None] = {}
    for name, fn in fns.items():
        firsts[name] = time_call(fn) if warmup > 0 else None
        for _ in range(max(0, warmup - 1)):
            fn()
    times: dict[str, list[float]] = {n: [] for n in fns}
    while any(len(v) < repeats for v in times.values()):
        for name, fn in fns.items():
            for _ in range(min(block, repeats - len(times[name]))):
                times[name].append(time_call(fn))
    return {n: summarize(n, times[n], firsts[n]) for n in fns}
