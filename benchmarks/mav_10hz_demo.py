"""Experiment (issue 17, MAV translation): the MAV demo with a 10 Hz camera (200 Hz IMU, 20 samples a frame).

Why: at 64 x 128 and 20 Hz a MAV step moves the image ~0.6 px by translation (1.6 px by rotation):
sub-pixel.  At 10 Hz each pair spans twice the motion -- the same compute per training step, half
the frames.  ``python benchmarks/mav_10hz_demo.py OUT [quick | BUDGET_S]`` (none: every configured
step); recorded: ``docs/demo_mav_10hz_results.json`` (BUDGET_S 900, as the default MAV demo).
"""
import sys
from dataclasses import replace

import dbvio_train.train.config as config
from dbvio_train import demo

_load = config.load_config


def load_10hz(path):
    cfg = _load(path)
    return replace(cfg, model={**cfg.model, "imu_samples": 21})


config.load_config = load_10hz
_specs = demo._mav_specs


def specs_10hz(plan, seed):
    return [(split, {**kw, "frame_rate_hz": 10.0, "imu_per_frame": 20}) for split, kw in _specs(plan, seed)]


demo._mav_specs = specs_10hz
import dbvio_train.demo_static as demo_static  # noqa: E402

_static = demo_static.static_check_specs


def static_10hz(*a, **k):
    return [{**kw, "frame_rate_hz": 10.0, "imu_per_frame": 20} for kw in _static(*a, **k)]


demo_static.static_check_specs = static_10hz
QUICK = len(sys.argv) > 2 and sys.argv[2] == "quick"
BUDGET = float(sys.argv[2]) if len(sys.argv) > 2 and not QUICK else None
demo.run_demo(sys.argv[1], preset="mav", quick=QUICK, budget_s=BUDGET, progress=False, argv=sys.argv)
