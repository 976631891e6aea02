"""What the step's health flags and covariance cost, against the step itself (issue 20: < 2 %).

    python benchmarks/status_cost.py [--model DIR] [--steps 300] [--threads 2] [--json OUT]

Without ``--model`` a random-init ``ModelConfig.small()`` (64x128, uncertainty heads: the demo's
network, the cheapest step and so the largest relative cost) is exported to a temporary folder.
The stream is a synthetic car drive rendered at the model's input size.  Measured, as medians
over the same steps: the whole ``Odometer.step``, and each check on that step's inputs alone --
``image_status`` (on the pre-processed frame), ``depth_coverage`` (on the metric depth map),
``imu_status`` and ``frame_status`` (the interval's IMU rows, the recent frame intervals) and the
covariance (``step_covariance`` + ``propagate_pose_covariance``), and the zero-velocity detector
(``detect_still``) in its worst case, counted as if on every step: the IMU agrees with rest, the
one-frame image test fails and the long baseline's image test runs too (two Lucas-Kanade tracks;
on a moving platform the IMU test fails first and neither runs), inside a run (the previous frame's
and the anchor's track images come from the run: only the current frame is converted); the one-frame
test at a run's first interval converts both frames.  Beside it, the image test alone
as shipped (on the frames shrunk to ``zero_velocity.TRACK_WIDTH_PX``) and at the input size (as
before that), in the same run: they differ only where the input is wider than 128 px.  The sum of the pieces over the
step bounds the overhead from above: inside the step ``image_status`` runs in the RGB encoder's
worker, beside the other encoder.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _median_us(fn, reps: int = 200) -> float:
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t) * 1e6)


def _export_small(root: Path) -> Path:
    import torch

    from dbvio_train.model import DBVIO, ModelConfig
    from dbvio_export.to_onnx import export_model

    torch.manual_seed(0)
    return export_model(DBVIO(ModelConfig.small()).eval(), root / "small", exporter="torchscript")


def measure(model_dir: Path, steps: int, threads: int | None) -> dict:
    from dbvio_runtime import Odometer, OdometerOptions, cpu
    from dbvio_runtime.health import depth_coverage, frame_status, image_status, imu_status
    from dbvio_runtime.preprocess import preprocess_rgb
    from dbvio_runtime.uncertainty import propagate_pose_covariance, step_covariance
    from dbvio_runtime.imu import GRAVITY_M_S2
    from dbvio_runtime.zero_velocity import (TRACK_WIDTH_PX, StillRun, corner_disparity_px, detect_still, imu_still,
                                             track_image)
    from dbvio_train.data.synthetic import make_sequence

    odo = Odometer.from_dir(model_dir, options=OdometerOptions(threads=threads))
    h, w = odo.manifest.input_height, odo.manifest.input_width
    seq = make_sequence("car", seconds=steps / 10.0 + 1.0, height=h, width=w, seed=3)
    n = min(steps + 1, len(seq.times_s))
    frames = [seq.load_rgb(i) for i in range(n)]
    depths = [seq.load_depth(i) for i in range(n)]
    imu, times = seq.imu, seq.times_s
    step_s, start = [], 0
    odo.reset(R_world_cam0=seq.initial_attitude)
    for i in range(n):
        end = int(np.searchsorted(imu[:, 0], times[i], side="left")) + 1
        t0 = time.perf_counter()
        r = odo.step(frames[i], imu[start:end], timestamp=float(times[i]), depth=depths[i])
        if i:
            step_s.append(time.perf_counter() - t0)
        start = end
    # the pieces, on a mid-stream step's inputs
    i = n // 2
    rgb = preprocess_rgb(frames[i], h, w)
    prev_rgb = preprocess_rgb(frames[i - 1], h, w)
    rows = imu[(imu[:, 0] >= times[i - 1] - 0.02) & (imu[:, 0] <= times[i] + 0.02)]
    opts, recent = odo.options, tuple(np.diff(times[:16]))
    lv = np.log(np.diag(r.covariance)) if r.covariance is not None else np.full(6, -8.0)
    P = np.eye(6) * 1e-4
    # the detector's worst case: IMU rows at rest (so both image tests run on the moving frames)
    rest = np.column_stack([rows[:, 0], np.zeros((len(rows), 3)), np.tile([0.0, 0.0, GRAVITY_M_S2], (len(rows), 1))])
    # inside a run, as the stream carries it: the anchor's and the previous frame's track images
    long_run = StillRun(track_image(preprocess_rgb(frames[i - 2], h, w)), opts.zupt_anchor_min_frames,
                        track_image(prev_rgb))
    assert imu_still(rest, opts) and not detect_still(rest, prev_rgb, rgb, StillRun(), opts)[0], \
        "the worst case needs a rest IMU and frames that fail the one-frame test"
    pieces = {
        "image_status": _median_us(lambda: image_status(rgb, opts)),
        "depth_coverage": _median_us(lambda: depth_coverage(depths[i])),
        "imu_status": _median_us(lambda: imu_status(rows, opts)),
        "frame_status": _median_us(lambda: frame_status(0.1, recent, opts)),
        "covariance": _median_us(lambda: propagate_pose_covariance(P, r.rotvec, r.trans, step_covariance(lv, (1.0, 1.0)),
                                                                   R=r.delta[:3, :3])),  # as the odometer calls it
        "zero_velocity_worst_case": _median_us(lambda: detect_still(rest, prev_rgb, rgb, long_run, opts)),
    }
    step_us = float(np.median(step_s) * 1e6)
    total = sum(pieces.values())
    # not a piece (the worst case above contains it): the one-frame image test alone, its first interval
    one_frame_us = _median_us(lambda: detect_still(rest, prev_rgb, rgb, StillRun(), opts))
    # the image test itself as shipped (tracked on the frames shrunk to TRACK_WIDTH_PX) and at the
    # input size (how it ran before; the same where the input is no wider), side by side
    image_test_us = {
        f"tracked at {TRACK_WIDTH_PX} px wide": _median_us(lambda: corner_disparity_px(prev_rgb, rgb)),
        "tracked at the input size": _median_us(lambda: corner_disparity_px(prev_rgb, rgb, track_width_px=None))}
    return {"model": str(model_dir), "input_hw": [h, w], "steps": len(step_s), "threads": threads,
            "cpu": cpu.cpu_model(), "cpu_flags": cpu.reported_flags(), "zero_velocity_one_frame_us": one_frame_us,
            "zero_velocity_image_test_us": image_test_us,
            "step_median_us": step_us, "pieces_median_us": pieces, "pieces_total_us": total,
            "health_total_us": total - pieces["covariance"],
            "overhead_pct": 100.0 * total / step_us, "health_overhead_pct": 100.0 * (total - pieces["covariance"]) / step_us}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="an exported model folder (default: a random-init small model)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(args.model) if args.model else _export_small(Path(tmp))
        res = measure(model, args.steps, args.threads)
    print(f"step median {res['step_median_us']:.0f} us ({res['input_hw'][0]}x{res['input_hw'][1]}, "
          f"{res['steps']} steps, {args.threads} threads)")
    for k, v in res["pieces_median_us"].items():
        print(f"  {k:19s} {v:7.1f} us  {100 * v / res['step_median_us']:5.2f} %")
    print(f"  (zero velocity, the one-frame image test alone: {res['zero_velocity_one_frame_us']:.1f} us)")
    for k, v in res["zero_velocity_image_test_us"].items():
        print(f"  (the image test, {k}: {v:.1f} us)")
    print(f"  health flags + zero-velocity tests {res['health_total_us']:.1f} us = {res['health_overhead_pct']:.2f} % of the step; "
          f"with the covariance {res['overhead_pct']:.2f} %")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
