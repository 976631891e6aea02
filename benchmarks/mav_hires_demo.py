"""Experiment (issue 17, MAV translation): the MAV demo at twice the input resolution (128 x 256).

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

    python benchmarks/mav_hires_demo.py OUT [quick]

Recorded: ``docs/demo_mav_hires_results.json``.
"""
import sys
from dataclasses import replace

import dbvio_train.train.config as config
from dbvio_train import demo

HEIGHT, WIDTH = 128, 256
#: steps run per stage in the recorded default MAV run (results.json ``steps_per_stage``)
STEPS = {"frontend": 882, "dual": 483, "age": 483}

_load = config.load_config


def load_hires(path):
    cfg = _load(path)
    quick = "quick" in str(path)
    stages = tuple(s if quick or s.name not in STEPS else
                   replace(s, steps_per_epoch=max(1, round(STEPS[s.name] / s.epochs))) for s in cfg.stages)
    return replace(cfg, model={**cfg.model, "height": HEIGHT // (2 if quick else 1), "width": WIDTH // (2 if quick else 1)},
                   stages=stages)


config.load_config = load_hires
QUICK = len(sys.argv) > 2 and sys.argv[2] == "quick"
key = ("mav", QUICK)
plan = demo.PLANS[key]
demo.PLANS[key] = replace(plan, height=plan.height * 2, width=plan.width * 2)
demo.run_demo(sys.argv[1], preset="mav", quick=QUICK, budget_s=None, progress=False, argv=sys.argv)
