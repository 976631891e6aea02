"""Fit a staged training run into a wall-clock budget on the machine it runs on.

Why: the demo's step counts were chosen on one 2-core CPU (AMX, native bf16); the same steps
took 3 420 s instead of ~720 s on a 2-core AVX-512 CPU without VNNI or bf16.  Rather than
hard-code one machine's step counts, the demo measures each stage's step time here with a
few probe steps and, if the planned steps would not fit, scales every stage's
``steps_per_epoch`` by one factor -- epochs and the LR milestones (in epochs) stay, so the
schedule keeps its shape, only each epoch is shorter.  The factor and the measurements are
recorded with the results: fewer steps on a slower machine is a stated trade, not a hidden one.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import StageConfig, TrainConfig

#: the fewest steps an epoch is scaled down to (below that a stage barely moves)
MIN_STEPS_PER_EPOCH = 10


@dataclass(frozen=True)
class BudgetPlan:
    """What the probe measured and what was decided."""

    budget_s: float
    seconds_per_step: dict[str, float]
    planned_steps: dict[str, int]
    predicted_s: float
    step_scale: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def planned_steps(stage: StageConfig) -> int:
    """Optimiser steps the stage runs (its ``steps_per_epoch`` must be set: a fixed-size stage)."""
    if stage.steps_per_epoch is None:
        raise ValueError(f"stage {stage.name!r}: a time budget needs steps_per_epoch set")
    return stage.epochs * stage.steps_per_epoch


def step_scale(seconds_per_step: dict[str, float], steps: dict[str, int], budget_s: float) -> float:
    """The factor (<= 1) on every stage's steps that makes the predicted time fit ``budget_s``."""
    predicted = sum(seconds_per_step[k] * steps[k] for k in steps)
    if budget_s <= 0:
        raise ValueError(f"no time left for training (budget {budget_s:.0f} s)")
    return 1.0 if predicted <= budget_s else budget_s / predicted


def scale_stages(cfg: TrainConfig, scale: float) -> TrainConfig:
    """``cfg`` with every stage's ``steps_per_epoch`` times ``scale`` (at least MIN_STEPS_PER_EPOCH)."""
    if not 0 < scale <= 1:
        raise ValueError(f"scale must lie in (0, 1], got {scale}")
    if scale == 1:
        return cfg
    stages = []
    for s in cfg.stages:
        planned_steps(s)
        steps = max(MIN_STEPS_PER_EPOCH, int(round(s.steps_per_epoch * scale)))
        stages.append(dataclasses.replace(s, steps_per_epoch=min(steps, s.steps_per_epoch)))
    return dataclasses.replace(cfg, stages=tuple(stages))


def probe_seconds_per_step(cfg: TrainConfig, train_sequences: Sequence, steps: int = 6) -> dict[str, float]:
    """Time per step of each stage (loading its batch + the step), from ``steps`` steps of it alone.

    The trainer's own clocks are used, so model construction and window indexing (once per
    run) are left out; the first step (allocation, autocast warm-up) is in, so the figure errs
    on the slow side.  Each stage is probed on a fresh model (a frozen-front-end stage costs
    the same whether or not the front-end was trained).
    """
    from .loop import train

    out: dict[str, float] = {}
    for stage in cfg.stages:
        probe = dataclasses.replace(cfg, stages=(dataclasses.replace(stage, epochs=1, steps_per_epoch=steps),),
                                    checkpoint_every_steps=0)
        with tempfile.TemporaryDirectory(prefix="dbvio-probe-") as tmp:
            res = train(probe, Path(tmp), train_sequences=train_sequences, progress=False)
        out[stage.name] = (res.timing["step_s"] + res.timing["data_s"]) / steps
    return out


def fit_to_budget(cfg: TrainConfig, train_sequences: Sequence, budget_s: float,
                  probe_steps: int = 6) -> tuple[TrainConfig, BudgetPlan]:
    """Probe, decide, and return the (possibly shortened) config with what was measured."""
    sps = probe_seconds_per_step(cfg, train_sequences, probe_steps)
    steps = {s.name: planned_steps(s) for s in cfg.stages}
    scale = step_scale(sps, steps, budget_s)
    plan = BudgetPlan(budget_s=float(budget_s), seconds_per_step=sps, planned_steps=steps,
                      predicted_s=float(sum(sps[k] * steps[k] for k in steps)), step_scale=float(scale))
    return scale_stages(cfg, scale), plan
