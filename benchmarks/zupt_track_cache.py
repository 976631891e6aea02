"""The zero-velocity detector along a still run, before and after its track images were carried by the run.

    python benchmarks/zupt_track_cache.py [--size 256x512] [--json OUT]

Before (``beb3c02``): every step converted the previous frame to grey again, and a step whose one-frame
test failed converted the current frame a second time and the long baseline's first frame again.
After: the run carries the previous frame's and the anchor's 128-px track images, so each frame is
converted once.  Both versions run in this process (the old module read from git), alternating
blocks over the same 40 frames of a textured view jittering by 0.15 px at the tracking width (a
noisy sensor at rest: the one-frame test fails, the long test fires); the flags must be equal.
Needs the git history (a clone, not an sdist).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):
    sys.path.insert(0, str(ROOT))

BEFORE = "beb3c02"


def _old_module() -> types.ModuleType:
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BEFORE}:dbvio_runtime/zero_velocity.py"],
                         capture_output=True, text=True, check=True).stdout
    src = src.replace("from .imu import GRAVITY_M_S2", "from dbvio_runtime.imu import GRAVITY_M_S2")
    mod = types.ModuleType("zero_velocity_before")
    sys.modules[mod.__name__] = mod  # dataclasses look their module up
    exec(compile(src, f"{BEFORE}:zero_velocity.py", "exec"), mod.__dict__)
    return mod


def _frames(h: int, w: int, n: int = 40) -> list[np.ndarray]:
    import cv2

    rng = np.random.default_rng(0)
    pad = 48
    base = np.stack([cv2.GaussianBlur(rng.uniform(0, 1, (h, w + pad)).astype(np.float32), (0, 0), 3.0) * 3 - 1.0
                     for _ in range(3)])
    dx = 0.15 * w / 128  # 0.15 px at the tracking width
    out = []
    for i in range(n):
        M = np.float32([[1, 0, dx * (-1) ** i], [0, 1, 0]])
        out.append(np.clip(np.stack([cv2.warpAffine(c, M, (w + pad, h))[:, pad // 2:pad // 2 + w] for c in base]),
                           -0.5, 0.5))
    return out


def measure(h: int, w: int, blocks: int = 12) -> dict:
    from dbvio_runtime import cpu
    import dbvio_runtime.zero_velocity as after
    from dbvio_runtime.imu import GRAVITY_M_S2
    from dbvio_runtime.options import OdometerOptions

    before = _old_module()
    frames = _frames(h, w)
    t = np.linspace(0.0, 0.1, 11)
    rows = np.column_stack([t, np.zeros((11, 3)), np.tile([0.0, 0.0, GRAVITY_M_S2], (11, 1))])
    opts = OdometerOptions()

    def run(mod) -> tuple[float, list[bool]]:
        r, flags = mod.StillRun(), []
        t0 = time.perf_counter()
        for a, b in zip(frames, frames[1:]):
            still, r = mod.detect_still(rows, a, b, r, opts)
            flags.append(still)
        return (time.perf_counter() - t0) / (len(frames) - 1), flags

    times: dict[str, list[float]] = {"before": [], "after": []}
    for k in range(blocks):  # alternate the order within each pair of blocks
        for name in (("before", "after") if k % 2 == 0 else ("after", "before")):
            times[name].append(run(before if name == "before" else after)[0])
    fb, fa = run(before)[1], run(after)[1]
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"input_hw": [h, w], "before_commit": BEFORE, "steps": len(frames) - 1, "blocks": blocks,
            "flags_equal": fb == fa, "still_steps": int(sum(fa)),
            "step_ms_median": {k: 1e3 * v for k, v in med.items()},
            "step_ms_min": {k: 1e3 * min(v) for k, v in times.items()},
            "after_over_before": med["after"] / med["before"],
            "cpu": cpu.cpu_model(), "cpu_flags": cpu.reported_flags()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="256x512", help="HxW of the pre-processed frames")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    h, w = (int(v) for v in a.size.split("x"))
    res = measure(h, w)
    print(f"{h}x{w}, {res['steps']} steps of a still run ({res['still_steps']} still), flags equal: "
          f"{res['flags_equal']}; detect_still per step: before {res['step_ms_median']['before']:.2f} ms, "
          f"after {res['step_ms_median']['after']:.2f} ms (ratio {res['after_over_before']:.3f})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0 if res["flags_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
