"""One stage of a training run: its parts bundled in a frozen :class:`StageRun`, its loop, its result.

Why one object: a stage needs the model, its DDP wrapper, the optimiser and scheduler, the loss,
the precision, the data, the checkpoint policy and the log; passed one by one they made a
17-parameter function whose results came back through a mutated ``meta`` dict.  Now
:func:`prepare_stage` builds a :class:`StageRun` (what every stage of the run shares is a
:class:`TrainingRun`), :func:`run_stage` runs it and returns a :class:`StageResult`, and the
caller assembles the checkpoint's ``meta`` from the results (:func:`assemble_meta`) -- the one
place that does, used for the checkpoints a stage writes on its way too.

Position bookkeeping: a checkpoint stores the *next* thing to do -- ``stage`` index,
``epoch`` and ``batch`` within it (:class:`Position`) -- plus the global ``step`` count.
"""

from __future__ import annotations

from collections.abc import Callable

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import torch
from torch import nn
from torch.utils.data import DataLoader

from dbvio_train.data.windows import finish_on_device
from dbvio_train.errors import TrainingError

from . import ddp as ddp_mod
from .checkpoint import capture_rng_state, load_checkpoint_dict, restore_rng_state, save_checkpoint
from .config import StageConfig, TrainConfig
from .device import make_precision
from .metrics_log import MetricsLog
from .seeding import EpochTaggedSampler, SeededItems, derived_seed, worker_init
from .stages import apply_stage, make_optimizer, make_scheduler
from .validation import Validator

LAST_CHECKPOINT = "last.pt"
_LOG = logging.getLogger("dbvio_train")
_PRECISION_TEXT = {"bf16": "bf16 autocast", "fp16": "fp16 autocast + GradScaler", "fp32": "fp32"}


class Position(NamedTuple):
    """Where a run is: the next ``stage`` index, ``epoch`` and ``batch`` within it to do."""

    stage: int
    epoch: int
    batch: int


@dataclass(frozen=True)
class CheckpointPolicy:
    """Where and when the run writes ``last.pt`` (rank 0): every ``every_steps`` optimiser steps
    (0: at the end of every epoch only), and once the step count reaches ``stop_after_steps``
    (an interruption on purpose), after which the run stops."""

    directory: Path
    every_steps: int = 0
    stop_after_steps: int | None = None

    @property
    def last(self) -> Path:
        return self.directory / LAST_CHECKPOINT

    def due(self, step: int) -> bool:
        return bool(self.every_steps) and step % self.every_steps == 0

    def stops(self, step: int) -> bool:
        return self.stop_after_steps is not None and step >= self.stop_after_steps

    def keep(self, name: str) -> Path:
        """Copy ``last.pt`` to ``name`` in the same folder (``stage_<s>.pt``, ``best_<s>.pt``, ``final.pt``)."""
        return save_checkpoint(load_checkpoint_dict(self.last), self.directory / name)


@dataclass(frozen=True)
class TrainingRun:
    """What every stage of one run shares: the process group, the config, the model (on its
    device), the seeded windows, the log, the checkpoint policy and the validator (rank 0)."""

    ctx: ddp_mod.DistContext
    cfg: TrainConfig
    model: nn.Module
    items: SeededItems
    device: torch.device
    log: MetricsLog
    checkpoints: CheckpointPolicy
    validator: Validator | None = None
    progress: bool = False
    #: ``end_early(stage_index, epoch) -> bool`` after each epoch but the last: True ends the stage there
    #: (the next one starts); see ``train(end_stage_early=...)``
    end_early: Callable[[int, int], bool] | None = None


@dataclass(frozen=True)
class StageResult:
    """What a stage produced: the global ``step`` count after it, whether it ``stopped`` early
    (``stop_after_steps``), the ``precision`` it ran in (``meta["precision"][name]``), the last
    step's loss parts (``meta["metrics"]``; empty when it ran no step) and its clocks."""

    name: str
    step: int
    stopped: bool
    precision: Mapping[str, Any]
    metrics: Mapping[str, float]
    timing: Mapping[str, float]


def assemble_meta(meta: Mapping[str, Any], results: Sequence[StageResult],
                  validator: Validator | None = None) -> dict[str, Any]:
    """The checkpoint's ``meta``: the run's own record ``meta`` plus what the stages ``results`` produced
    (their precision per stage, the last step's loss parts) and the validator's record."""
    out = dict(meta)
    if results:
        out["precision"] = {**out.get("precision", {}), **{r.name: dict(r.precision) for r in results}}
    for r in results:
        if r.metrics:
            out["metrics"] = dict(r.metrics)
    if validator is not None:
        out["validation"] = validator.record
    return out


@dataclass(frozen=True)
class StageRun:
    """One stage, ready to run from ``start`` (global step count ``step``): the run's shared parts,
    the parameters the stage trains, the optimiser, scheduler, loss scaler, loss and autocast, the
    stage's sampler and loader, and ``meta`` -- the run's record as the stage starts."""

    run: TrainingRun
    start: Position
    step: int
    meta: Mapping[str, Any]
    net: nn.Module  # what the forward runs: the model, or its DistributedDataParallel wrapper
    params: list[nn.Parameter]
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    scaler: torch.amp.GradScaler | None
    loss_fn: nn.Module
    autocast: Any
    precision: Mapping[str, Any]
    sampler: ddp_mod.ResumableDistributedSampler
    loader: DataLoader
    steps_per_epoch: int

    @property
    def index(self) -> int:
        return self.start.stage

    @property
    def stage(self) -> StageConfig:
        return self.run.cfg.stages[self.index]

    def position_after(self, epoch: int, batches_done: int) -> Position:
        """The position after ``batches_done`` batches of ``epoch``: a finished epoch / stage points at the next."""
        stage_i, batch = self.index, batches_done
        if batch >= self.steps_per_epoch:
            epoch, batch = epoch + 1, 0
        if epoch >= self.stage.epochs:
            stage_i, epoch, batch = stage_i + 1, 0, 0
        return Position(stage_i, epoch, batch)


def prepare_stage(run: TrainingRun, start: Position, step: int, meta: Mapping[str, Any], precision: str,
                  resume: Mapping[str, Any] | None = None) -> StageRun:
    """Set the model up for stage ``start.stage`` and build its :class:`StageRun`.

    ``precision``: "bf16" | "fp16" | "fp32", what the stage's ``amp`` means here (``resolve_precision``).
    ``resume``: the checkpoint the run resumes from, when it stopped inside this stage: the optimiser,
    scheduler and loss-scaler states (when saved by this stage) and every rank's RNG states come from it.
    """
    from dbvio_train.losses import DBVIOLoss

    ctx, cfg, model = run.ctx, run.cfg, run.model
    index = start.stage
    stage = cfg.stages[index]
    own_state = resume is not None and int(resume["optimizer_stage"]) == index
    if stage.age_init == "from_raw" and not own_state and start.epoch == 0 and start.batch == 0:
        model.init_age_from_raw()  # once, at the stage's start; a resume inside the stage has its own weights
    model.freeze_frontend(stage.freeze_frontend)
    params = apply_stage(model, stage)
    net: nn.Module = model
    if ctx.distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[run.device.index] if run.device.type == "cuda" else None, find_unused_parameters=False
        )
    sampler = ddp_mod.ResumableDistributedSampler(
        run.items, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True, seed=derived_seed(cfg.seed, index) % 2**31
    )
    full_steps = math.ceil(sampler.num_samples / cfg.batch_size)
    steps_per_epoch = min(full_steps, stage.steps_per_epoch) if stage.steps_per_epoch else full_steps
    optimizer = make_optimizer(params, stage)
    scheduler = make_scheduler(optimizer, stage, steps_per_epoch)
    if own_state:
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
    if resume is not None:
        states = resume["rng_per_rank"]
        restore_rng_state(states[ctx.rank] if ctx.rank < len(states) else states[0])
    loss_fn = DBVIOLoss(alpha=stage.alpha, lambda1=stage.lambda1, lambda2=stage.lambda2)
    amp = stage.amp_mode(cfg.amp)
    autocast, scaler = make_precision(run.device.type, precision)
    if scaler is not None and own_state and resume.get("grad_scaler"):
        scaler.load_state_dict(resume["grad_scaler"])
    if ctx.is_main:
        _LOG.info("stage %s: amp=%s -> %s on %s", stage.name, amp, _PRECISION_TEXT[precision], run.device.type)
    # one loader per stage: with workers they persist across epochs (no re-fork, no re-opened caches);
    # the epoch reaches them through the sampler's (stage, epoch, index) keys
    gen = torch.Generator().manual_seed(derived_seed(cfg.seed, index, ctx.rank) % 2**63)
    loader = DataLoader(run.items, batch_size=cfg.batch_size, sampler=EpochTaggedSampler(sampler, run.items),
                        num_workers=cfg.num_workers, generator=gen, worker_init_fn=worker_init, drop_last=False,
                        pin_memory=run.device.type == "cuda", persistent_workers=cfg.num_workers > 0)
    return StageRun(
        run=run, start=start, step=step, meta=dict(meta), net=net, params=params, optimizer=optimizer,
        scheduler=scheduler, scaler=scaler, loss_fn=loss_fn, autocast=autocast,
        precision={"amp": amp, "bf16": precision == "bf16", "dtype": precision, "grad_scaler": scaler is not None},
        sampler=sampler, loader=loader, steps_per_epoch=steps_per_epoch,
    )


def run_stage(sr: StageRun) -> StageResult:
    """Run the stage from ``sr.start`` to its end (or to ``stop_after_steps``), writing checkpoints
    by the run's policy and validating every ``val_every_epochs`` epochs; returns what it produced."""
    run, stage, cfg = sr.run, sr.stage, sr.run.cfg
    step, metrics = sr.step, {}
    timing = {"data_s": 0.0, "step_s": 0.0, "samples": 0.0}

    def result(stopped: bool) -> StageResult:
        return StageResult(stage.name, step, stopped, sr.precision, dict(metrics), dict(timing))

    bar = None
    if run.progress and run.ctx.is_main:
        from tqdm.auto import tqdm

        bar = tqdm(total=stage.epochs * sr.steps_per_epoch,
                   initial=sr.start.epoch * sr.steps_per_epoch + sr.start.batch,
                   desc=f"stage {stage.name}", dynamic_ncols=True)
    try:
        for epoch in range(sr.start.epoch, stage.epochs):
            run.items.stage, run.items.epoch = sr.index, epoch
            sr.sampler.set_epoch(epoch)
            first = sr.start.batch if epoch == sr.start.epoch else 0
            sr.sampler.set_start(first * cfg.batch_size)
            run.model.train()
            batch_i = first
            t_data = time.perf_counter()
            for batch in sr.loader:
                if batch_i >= sr.steps_per_epoch:
                    break
                t_step = time.perf_counter()
                timing["data_s"] += t_step - t_data
                lr = sr.optimizer.param_groups[0]["lr"]  # the rate this step uses
                batch = finish_on_device({k: v.to(run.device, non_blocking=True) for k, v in batch.items()})
                parts = train_step(sr, batch)
                timing["samples"] += int(batch["rgb"].shape[0])
                step += 1
                batch_i += 1
                parts = ddp_mod.mean_across_ranks(run.ctx, parts)
                timing["step_s"] += time.perf_counter() - t_step
                if not math.isfinite(parts["loss"]):
                    raise TrainingError(f"non-finite loss {parts['loss']} at stage {stage.name!r} step {step}")
                if step % cfg.log_every_steps == 0:
                    run.log.log({"stage": stage.name, "epoch": epoch, "batch": batch_i, "step": step, **parts, "lr": lr})
                metrics = {"step": step, **parts}
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{parts['loss']:.4g}", lr=f"{lr:.2e}")
                stop = run.checkpoints.stops(step)
                if stop or run.checkpoints.due(step):
                    _save(sr, sr.position_after(epoch, batch_i), step, result(stop))
                    if stop:
                        return result(True)
                t_data = time.perf_counter()
            due = cfg.val_every_epochs and (epoch + 1) % cfg.val_every_epochs == 0
            improved = run.validator.run(run.model, stage, epoch, step) if (due and run.validator is not None) else False
            if due or not run.checkpoints.due(step):
                _save(sr, sr.position_after(epoch, sr.steps_per_epoch), step, result(False))
            if improved and run.ctx.is_main:
                run.checkpoints.keep(f"best_{stage.name}.pt")
            if run.end_early is not None and epoch + 1 < stage.epochs and _ends_early(run, sr.index, epoch):
                _save(sr, Position(sr.index + 1, 0, 0), step, result(False))  # a resume starts the next stage
                return result(False)
    finally:
        if bar is not None:
            bar.close()
    return result(False)


def _ends_early(run: TrainingRun, index: int, epoch: int) -> bool:
    """``run.end_early`` as rank 0 answers it (its clock), the same on every rank."""
    return bool(ddp_mod.from_rank0(run.ctx, lambda: bool(run.end_early(index, epoch))))


def train_step(sr: StageRun, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    """One optimiser step of stage ``sr`` on ``batch`` (on the device); returns the loss parts as floats."""
    from dbvio_train.losses import gaussian_nll

    model, stage, mcfg = sr.run.model, sr.stage, sr.run.model.cfg
    rgb, imu, target = batch["rgb"], batch["imu"], batch["rel_pose"]
    depth = batch["depth"] if mcfg.use_dgf else None
    phi = batch["phi"] if stage.use_age else torch.zeros_like(batch["phi"])
    if not mcfg.needs_phi:  # the AGE encoder or the rotation prior reads it
        phi = None
    sr.optimizer.zero_grad(set_to_none=True)
    uncertain = bool(getattr(mcfg, "predict_uncertainty", False))
    with sr.autocast:
        pred, *logvar, _ = sr.net(rgb, depth, imu, phi, decoder=stage.decoder, return_logvar=uncertain)
    loss, parts = sr.loss_fn(pred.float(), target)
    nll = gaussian_nll(pred, logvar[0], target) if uncertain else None
    total = loss if nll is None else loss + nll
    if sr.scaler is not None:
        sr.scaler.scale(total).backward()
        sr.scaler.unscale_(sr.optimizer)  # clip the true gradients
    else:
        total.backward()
    clip = sr.run.cfg.grad_clip_norm
    if clip > 0:
        # the variance heads apart: their gradient must not change how the pose path is clipped
        var_ids = {id(p) for p in model.variance_parameters()}
        pose_params = [p for p in sr.params if id(p) not in var_ids]
        torch.nn.utils.clip_grad_norm_(pose_params, clip)
        if len(pose_params) < len(sr.params):
            torch.nn.utils.clip_grad_norm_([p for p in sr.params if id(p) in var_ids], clip)
    if sr.scaler is not None:
        sr.scaler.step(sr.optimizer)  # skipped when the scaled gradients overflowed; the scale then shrinks
        sr.scaler.update()
    else:
        sr.optimizer.step()
    sr.scheduler.step()
    out = {"loss": float(loss.detach())}  # the paper's loss; the NLL is logged beside it
    out.update({f"loss_{k}": float(v) for k, v in parts.items() if k != "total"})
    if nll is not None:
        out["loss_nll"] = float(nll.detach())
    return out


def _save(sr: StageRun, position: Position, step: int, so_far: StageResult) -> None:
    """``last.pt`` at ``position`` (rank 0 writes; every rank's RNG states go in; all ranks wait)."""
    run = sr.run
    rngs = ddp_mod.all_gather_objects(run.ctx, capture_rng_state())
    if run.ctx.is_main:
        cfg = run.cfg
        payload = {
            "model": run.model.state_dict(),
            "model_config": run.model.cfg.to_dict(),
            "train_config": cfg.to_dict(),
            "optimizer": sr.optimizer.state_dict(),
            "scheduler": sr.scheduler.state_dict(),
            "optimizer_stage": sr.index,
            "rng": rngs[0],
            "rng_per_rank": rngs,
            "stage": position.stage,
            "stage_name": cfg.stages[position.stage].name if position.stage < len(cfg.stages) else "done",
            "epoch": position.epoch,
            "batch": position.batch,
            "step": step,
            "meta": assemble_meta(sr.meta, [so_far], run.validator),
        }
        if sr.scaler is not None:
            payload["grad_scaler"] = sr.scaler.state_dict()
        save_checkpoint(payload, run.checkpoints.last)
    ddp_mod.barrier(run.ctx)
