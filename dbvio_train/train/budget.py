"""Fit a staged training run into a wall-clock budget on the machine it runs on.

Why: the demo's step counts were chosen on one 2-core CPU (AMX, native bf16); the same steps
took 3 420 s instead of ~720 s on a 2-core AVX-512 CPU without VNNI or bf16.  Rather than
hard-code one machine's step counts, the demo measures each stage's step time here with a
few probe steps and, if the planned steps would not fit, scales every stage's
``steps_per_epoch`` by one factor -- epochs and the LR milestones (in epochs) stay, so the
schedule keeps its shape, only each epoch is shorter.  The factor and the measurements are
recorded with the results: fewer steps on a slower machine is a stated trade, not a hidden one.

A few probe steps cannot see how fast a shared machine will be ten minutes later: on one 2-core
VM the same stage ran 18-41 % slower than its probe, and as often faster.  So :class:`BudgetGuard`
plans the first stage (the long one) with a margin (``FIRST_STAGE_MARGIN``) and re-fits once, when
it has run: the stages not yet run get the time that is left, by one factor on their configured steps, at the probe's rates -- times how much slower the
first stage ran than its probe, never faster (the probe errors of the stages measured here were not
one machine-wide factor: the first stage's probe ran 20-30 % slow while the later stages' ran 9-15 %
fast).  Once, and one factor, because later stages are often alternatives to each other (the car
demo's DB and w/o-DB decoders): re-fitting each boundary gave them unequal steps, which biases the
ablation.  What the later stages' own probe error costs is left to the reserve after training.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Callable
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import StageConfig, TrainConfig

#: the fewest steps an epoch is scaled down to (below that a stage barely moves)
MIN_STEPS_PER_EPOCH = 10
#: the first stage is planned as if it ran this much slower than its probe: on this project's 2-core VM
#: stage 1 has run 0.80-1.31x its probe's time; the guard gives what it does not use to the later stages
FIRST_STAGE_MARGIN = 1.3


@dataclass(frozen=True)
class BudgetPlan:
    """What the probe measured and what was decided."""

    budget_s: float
    seconds_per_step: dict[str, float]
    planned_steps: dict[str, int]
    predicted_s: float  # the configured steps at the probe's rates
    step_scale: float
    #: the factor on stage 1's probe rate the plan used (FIRST_STAGE_MARGIN)
    first_stage_margin: float = 1.0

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


def scale_stages(cfg: TrainConfig, scale: float, first: int = 0) -> TrainConfig:
    """``cfg`` with the ``steps_per_epoch`` of every stage from index ``first`` on times ``scale``
    (at least MIN_STEPS_PER_EPOCH, at most the configured); the stages before ``first`` as they are."""
    if not 0 < scale <= 1:
        raise ValueError(f"scale must lie in (0, 1], got {scale}")
    if scale == 1:
        return cfg
    stages = list(cfg.stages[:first])
    for s in cfg.stages[first:]:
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


def fit_to_budget(cfg: TrainConfig, train_sequences: Sequence, budget_s: float, probe_steps: int = 6,
                  first_stage_margin: float = FIRST_STAGE_MARGIN) -> tuple[TrainConfig, BudgetPlan]:
    """Probe, decide, and return the (possibly shortened) config with what was measured.

    Stage 1 is planned at ``first_stage_margin`` x its probe's rate: a slow spell during it can only be
    made up by the later stages, and at ~70 % of the time it leaves them nothing (one car run went 1.31x
    its probe there and its later stages got 10 steps an epoch).  With :class:`BudgetGuard` the time it
    does not use goes to the later stages."""
    if first_stage_margin < 1:
        raise ValueError(f"first_stage_margin must be >= 1, got {first_stage_margin}")
    sps = probe_seconds_per_step(cfg, train_sequences, probe_steps)
    steps = {s.name: planned_steps(s) for s in cfg.stages}
    first = cfg.stages[0].name
    scale = step_scale({**sps, first: sps[first] * first_stage_margin}, steps, budget_s)
    plan = BudgetPlan(budget_s=float(budget_s), seconds_per_step=sps, planned_steps=steps,
                      predicted_s=float(sum(sps[k] * steps[k] for k in steps)), step_scale=float(scale),
                      first_stage_margin=float(first_stage_margin))
    return scale_stages(cfg, scale), plan


@dataclass(frozen=True)
class StageRefit:
    """One re-fit at a stage boundary: what had been spent, what was left, what was decided."""

    stage: str
    elapsed_s: float
    left_s: float
    speed: float  # time since the budget began (the probe's own included) / the probe's prediction of the stages run
    predicted_s: float  # the stages left at their configured steps, at the probe's rates x max(speed, 1)
    step_scale: float  # on the configured steps of the stages left

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class BudgetGuard:
    """``train(..., before_stage=guard)``: keeps a staged run inside ``plan.budget_s`` whatever the
    machine does after the probe.

    ``configured``: the config as written (before :func:`fit_to_budget` shortened it); the stages
    left are re-scaled from it, so a fast first stage gives the later ones their steps back.
    ``started``: the clock reading at which the budget's time began (before the probe ran).
    ``planned``: the config :func:`fit_to_budget` returned; with it :meth:`end_stage_early` (for
    ``train(end_stage_early=...)``) ends stage 1 at an epoch boundary when another of its epochs would
    leave the later stages less than their planned time -- a slow spell beyond the margin then costs
    stage 1 its last epochs instead of leaving the later stages 10 steps an epoch.
    Re-fits at its first call only (see the module docstring); later calls keep the config.
    """

    def __init__(self, configured: TrainConfig, plan: BudgetPlan, started: float,
                 clock: Callable[[], float] = time.perf_counter, planned: TrainConfig | None = None) -> None:
        self.configured, self.plan, self.started, self.clock = configured, plan, float(started), clock
        self.planned = planned
        self.refits: list[StageRefit] = []
        self.cuts: list[dict[str, Any]] = []

    def end_stage_early(self, index: int, epoch: int) -> bool:
        """Whether stage ``index`` ends after its epoch ``epoch`` (only the first stage is ever ended)."""
        if index != 0 or self.planned is None:
            return False
        elapsed = self.clock() - self.started
        epoch_s = elapsed / (epoch + 1)  # the probe's seconds included: errs towards ending
        rest_s = sum(self.plan.seconds_per_step[s.name] * planned_steps(s) for s in self.planned.stages[1:])
        left = self.plan.budget_s - elapsed
        if left - epoch_s >= rest_s:
            return False
        self.cuts.append({"stage": self.planned.stages[0].name, "after_epoch": int(epoch),
                          "epochs": int(self.planned.stages[0].epochs), "elapsed_s": float(elapsed),
                          "left_s": float(left), "epoch_s": float(epoch_s), "later_stages_planned_s": float(rest_s)})
        return True

    def __call__(self, index: int, cfg: TrainConfig) -> TrainConfig:
        """The config for stages ``index`` on (called before each stage after the first one run)."""
        if self.refits:
            return cfg
        sps, now = self.plan.seconds_per_step, self.clock()
        elapsed, left = now - self.started, self.plan.budget_s - (now - self.started)
        done = sum(sps[s.name] * planned_steps(s) for s in cfg.stages[:index])
        # the probe's prediction for the steps that did run, against the wall time they (and the probe) took
        speed = elapsed / done if done > 0 else 1.0
        rest = self.configured.stages[index:]
        predicted = max(speed, 1.0) * sum(sps[s.name] * planned_steps(s) for s in rest)
        scale = 1.0 if predicted <= left else max(left, 0.0) / predicted
        out = dataclasses.replace(cfg, stages=tuple(cfg.stages[:index]) + tuple(rest))
        out = scale_stages(out, max(scale, 1e-9), first=index)
        self.refits.append(StageRefit(stage=cfg.stages[index].name, elapsed_s=float(elapsed), left_s=float(left),
                                      speed=float(speed), predicted_s=float(predicted), step_scale=float(scale)))
        return out

    def to_dict(self) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self.refits]
