"""Diagnostic (issue 17): does a trained MAV model fit translation on its *training* flights?

    python benchmarks/mav_fit.py CHECKPOINT OUT.json [--window 5] [--train 0 3 6 9]

Renders the chosen training sequences of the default MAV demo plan (seed 0; indices into its
training list: by default two generated flights and two V1_02 replays, of the slowest and a
faster speed scale) and its three held-out sequences, runs the checkpoint over each in torch,
and reports the per-step translation statistics of ``dbvio_train.eval.per_step`` (estimated path /
true path, Pearson correlation of the step lengths, median step error) twice: with the LSTM state
carried over the whole sequence (the runtime's protocol, ``stream``) and with every window of
``--window`` pairs started from a zero state (a training window's start, ``zero_state``).

Why: a held-out path ratio of ~0.45 can be over-fitting (the training flights fit, the held-out
ones do not) or under-fitting (neither fits).  The two call for opposite remedies.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dbvio_runtime.geometry import accumulate_poses, se3_exp_rt
from dbvio_train.demo import MAV_FULL, _render, dataset_specs
from dbvio_train.eval.per_step import rotation_per_step, translation_per_step
from dbvio_train.train.checkpoint import load_checkpoint
from dbvio_train.train.evaluate import predict_relative_poses


#: optimiser steps per stage of the recorded default MAV demo run (its results.json ``steps_per_stage``),
#: at which the fixed-step probes (``mav_hires_demo.py``, ``mav_derotate.run_probe``) train
RECORDED_STEPS: dict[str, int] = json.loads(
    (Path(__file__).resolve().parents[1] / "docs" / "demo_mav_results.json").read_text())["steps_per_stage"]


def scores(seq, rel: np.ndarray) -> dict:
    gt = {seq.name: seq.T_world_cam}
    est = {seq.name: accumulate_poses(se3_exp_rt(rel), seq.T_world_cam[0])}
    return translation_per_step(gt, est) | {"rot_median_deg": rotation_per_step(gt, est)["median_deg"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--window", type=int, default=5, help="pairs per zero-state window (seq_len 6 = 5 pairs)")
    ap.add_argument("--train", type=int, nargs="*", default=[0, 3, 6, 9], help="training sequences (indices)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, _ = load_checkpoint(args.checkpoint)
    specs = dataset_specs(MAV_FULL, 0)
    train = [kw for split, kw in specs if split == "train"]
    jobs = [("train", train[i]) for i in args.train] + [(s, kw) for s, kw in specs if s == "test"]
    res: dict = {"checkpoint": args.checkpoint, "window": args.window, "sequences": {}}
    for split, kw in jobs:
        t0 = time.time()
        seq = _render(MAV_FULL, f"{split}_{kw['preset']}_s{kw['seed']}", kw)
        r = {"split": split, "speed_scale": kw.get("speed_scale", 1.0),
             "stream": scores(seq, predict_relative_poses(model, seq)),
             "zero_state": scores(seq, predict_relative_poses(model, seq, window=args.window, carry_state=False))}
        res["sequences"][seq.name] = r
        print(f"{seq.name} ({time.time() - t0:.0f} s)", flush=True)
        for k in ("stream", "zero_state"):
            v = r[k]
            print(f"  {k:10s} path {v['path_ratio']:.2f}  corr {v['speed_correlation']:.2f}  "
                  f"median step error {v['median_error_m']:.4f} m  rot {v['rot_median_deg']:.3f} deg", flush=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
