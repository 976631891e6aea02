"""``import dbvio_runtime`` time, measured in a fresh interpreter (nothing cached in-process)."""

from __future__ import annotations

import json
import subprocess
import sys

_SNIPPET = """
import json, sys, time
t0 = time.perf_counter()
import {module}
t1 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "torch_loaded": "torch" in sys.modules,
                   "onnxruntime_loaded": "onnxruntime" in sys.modules}}))
"""


def measure_import(module: str = "dbvio_runtime", repeats: int = 3) -> dict:
    """Median import time (ms) of ``module`` over ``repeats`` fresh interpreters (the first warms the disk cache)."""
    runs = []
    for _ in range(repeats + 1):
        out = subprocess.run([sys.executable, "-c", _SNIPPET.format(module=module)], capture_output=True,
                             text=True, timeout=120, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    times = sorted(r["import_s"] * 1e3 for r in runs[1:])
    return {"module": module, "import_ms": round(times[len(times) // 2], 2),
            "torch_loaded": runs[-1]["torch_loaded"], "onnxruntime_loaded": runs[-1]["onnxruntime_loaded"]}
