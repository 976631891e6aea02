"""CI soak: 1000 steps of a driver-like stream (jitter, dropped frames, IMU dropouts) in a
runtime-only process (``benchmarks/soak.py``); the 10 000-step run stays in benchmarks/.

Bounds and why:
* memory: over the steady second half, RSS drift <= 4 MiB and slope <= 2 MiB / 1000 steps
  (measured: ~0.03 MiB).  Leaking one preprocessed frame pair a step (48 kB for this model)
  would add ~24 MiB over those 500 steps; anything >= ~8 kB a step breaks the bound.  Smaller
  per-step growth of the streaming state is caught exactly by ``max_imu_tail_samples``.
* latency: median of the last quartile of steps <= 2x the first quartile's (measured 1.01x).
  Generous because the 2-core CI box is shared; a state that grows with the stream length
  (trajectory, IMU tail) makes the ratio grow with the steps, which this still catches.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[1]
STEPS = 1000


@pytest.fixture(scope="module")
def soak_result(full, tmp_path_factory):
    out = tmp_path_factory.mktemp("soak") / "soak.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "soak.py"), "--model", str(full[1]),
                           "--steps", str(STEPS), "--threads", "1", "--sample-every", "25", "--json", str(out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "torch was imported" not in proc.stderr
    res = json.loads(out.read_text())
    print(f"\n[reliability] soak: {res['steps']} steps, {res['accepted_inference_steps']} inferences, "
          f"events {res['events']}, {res['imu_gap_resets']} documented resets, steady RSS "
          f"{res['steady_rss_mb']} MiB (drift {res['steady_drift_mb']} MiB), latency quartiles "
          f"{res['first_quartile_median_ms']} -> {res['last_quartile_median_ms']} ms")
    return res


def test_soak_outputs_are_finite_and_the_faults_really_happened(soak_result):
    r = soak_result
    assert r["steps"] == STEPS and r["outputs_finite"]
    ev = r["events"]
    assert ev["frames_dropped"] > 0 and ev["short_imu_gaps"] > 0 and ev["long_imu_gaps"] > 0
    # every refusal is explained by a long dropout: at most the frames it spans (+2) each
    frames_per_gap = math.ceil(0.25 / 0.05) + 2
    assert ev["long_imu_gaps"] <= r["imu_gap_resets"] <= ev["long_imu_gaps"] * frames_per_gap
    # dropped frames and short dropouts are served, not refused
    assert r["accepted_inference_steps"] == STEPS - 1 - r["imu_gap_resets"]


def test_soak_memory_is_constant(soak_result):
    r = soak_result
    assert r["steady_drift_mb"] <= 4.0, r["samples"]
    assert abs(r["steady_slope_mb_per_1000_steps"]) <= 2.0, r["samples"]
    assert r["max_imu_tail_samples"] <= 4  # the carried IMU tail does not grow with the stream


def test_soak_latency_does_not_drift(soak_result):
    r = soak_result
    assert r["last_quartile_median_ms"] <= 2.0 * r["first_quartile_median_ms"]
