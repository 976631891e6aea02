"""Experiment (issue 17, MAV translation): the MAV demo at fixed steps, one factor changed (by default
the input resolution, doubled to 128 x 256).

Why: at 64 x 128 and 20 Hz a MAV step moves the image ~0.6 px by translation (1.6 px by rotation),
and the network's step lengths barely correlate with the true ones (0.37-0.43 in every MAV run).
A 10 Hz camera doubled the motion per pair and did not help (``mav_10hz_demo.py``), but it also
halved the frames.  Here the data, seeds and schedule are the default MAV demo's and only the
pixels change: the renderer keeps its field of view, so the focal length doubles (78 -> 156 px)
and so does every motion in pixels (translation ~1.2 px a step).

The steps are fixed at those of the recorded default run (``docs/demo_mav_results.json``:
882 / 483 / 483, the budget's 0.39 / 0.80 / 0.80 of the configured steps, applied here as fewer
steps per epoch so the learning-rate schedules keep their shape) and the wall-clock budget is off,
since at 4x the pixels the encoders cost ~4x per step and a 900 s budget would cut the comparison.

    python benchmarks/mav_hires_demo.py OUT [--quick] [--scale 2] [--width-mult W] [--seq-len N] [--clean-imu]

``--scale 1`` is the same fixed-step run at the default 64 x 128, the same-machine baseline.
``--width-mult W`` sets the encoders' channel multiplier (the small config's 0.25; 0.5 is 4x their
FLOPs): the next suspect, the encoder's capacity.  ``--seq-len N`` trains on windows of N frames (the
config's 6): the LSTMs start every training window from a zero state, so a longer window is more
steps in which they can carry a velocity.  ``--batch-size B`` with ``--seq-len``: long windows at
about the same frame pairs per step (``--seq-len 24 --batch-size 2``: 46 pairs a step against the
config's 8 x 5 = 40), so the LSTMs learn to carry a velocity over 23 steps at the same compute.
``--steps-mult M``: every stage runs M times the recorded steps (training length alone).
``--prior-frontend``: the front-end is trained (stage 1) under the dual decoder with AGE on, so
the AGE rotation prior carries the rotation from the first step and the front-end's gradient is the
translation's (by default stage 1 runs the single LSTM without the prior, and with alpha = 100 its
pose loss ends ~10x the AGE stage's, where the prior carries the rotation: the front-end learns
rotation first); the later stages keep AGE on.
``--clean-imu`` drops the drawn ADIS16448 unit (turn-on
biases of ~0.35 m/s^2 and ~0.016 rad/s, scale, misalignment, vibration, clock shift) from every
sequence, leaving the noise densities: whether the IMU's errors are what hides the translation.
Recorded (README, the MAV section): ``docs/demo_mav_{hires,fixed_steps,width05,seq12,clean_imu,
prior_frontend,steps3x,seq24_batch2}_results.json`` (``--scale 2``; ``--scale 1``; ``--scale 1`` with
``--width-mult 0.5``, ``--seq-len 12``, ``--clean-imu``, ``--prior-frontend``, ``--steps-mult 3``,
``--seq-len 24 --batch-size 2``).
"""
import argparse
import sys
from dataclasses import replace

import dbvio_train.train.config as config
from mav_fit import RECORDED_STEPS  # this folder is the script's sys.path[0]
from dbvio_train import demo

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("out")
ap.add_argument("--quick", action="store_true")
ap.add_argument("--scale", type=int, default=2, help="input size over the default 64 x 128")
ap.add_argument("--width-mult", type=float, default=None, help="encoder channel multiplier (default: the config's)")
ap.add_argument("--seq-len", type=int, default=None, help="training window length (default: the config's)")
ap.add_argument("--clean-imu", action="store_true", help="no drawn IMU unit errors (noise densities only)")
ap.add_argument("--batch-size", type=int, default=None, help="windows per batch (default: the config's)")
ap.add_argument("--steps-mult", type=float, default=1.0, help="every stage's fixed steps times this")
ap.add_argument("--prior-frontend", action="store_true",
                help="stage 1 trains the front-end under the dual decoder with AGE and its rotation prior")
args = ap.parse_args()
#: steps run per stage in the recorded default MAV run (results.json ``steps_per_stage``)
STEPS = RECORDED_STEPS

_load = config.load_config


def load_hires(path):
    cfg = _load(path)
    stages = tuple(s if args.quick or s.name not in STEPS else
                   replace(s, steps_per_epoch=max(1, round(args.steps_mult * STEPS[s.name] / s.epochs)))
                   for s in cfg.stages)
    height, width = (32, 64) if args.quick else (64, 128)
    wm = {} if args.width_mult is None else {"width_mult": args.width_mult}
    window = {} if args.seq_len is None else {"seq_len": args.seq_len}
    if args.batch_size is not None:
        window["batch_size"] = args.batch_size
    if args.prior_frontend:
        stages = tuple(replace(s, decoder="dual", use_age=True, lambda1=0.2, lambda2=16.0) if s.name == "frontend"
                       else replace(s, use_age=True) for s in stages)
    return replace(cfg, **window, model={**cfg.model, "height": height * args.scale, "width": width * args.scale, **wm},
                   stages=stages)


config.load_config = load_hires
if args.clean_imu:
    _specs = demo._mav_specs

    def clean_specs(plan, seed):
        return [(split, {k: v for k, v in kw.items() if k != "imu_errors"}) for split, kw in _specs(plan, seed)]

    demo._mav_specs = clean_specs
key = ("mav", args.quick)
plan = demo.PLANS[key]
demo.PLANS[key] = replace(plan, height=plan.height * args.scale, width=plan.width * args.scale)
demo.run_demo(args.out, preset="mav", quick=args.quick, budget_s=None, progress=False, argv=sys.argv)
