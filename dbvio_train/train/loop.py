"""The trainer: staged schedule, Adam + step LR, clipping, bf16 autocast, exact resume, DDP.

Exact resume (the loss curve after ``--resume`` equals the uninterrupted run's) rests on
three things, each of which the checkpoint captures or makes a pure function of position:

* model / optimizer / scheduler state and the global RNG states (dropout) -- saved;
* the sample order -- a permutation that depends only on (seed, stage, epoch), entered
  part-way by :class:`~dbvio_train.train.ddp.ResumableDistributedSampler`;
* augmentation randomness -- re-seeded per item from (seed, stage, epoch, index) by
  :class:`~dbvio_train.train.seeding.SeededItems`, so it does not depend on worker count,
  worker RNG or resume.

"Equal" means to float round-off on the same machine, torch build and thread count (a
different intra-op thread count changes summation order, and Adam's first steps amplify it).

This module sets a run up (device, data, model, resume or initial weights, the run's own
``meta``), runs the stages in order (:mod:`.stage_run`: each returns a ``StageResult``) and
assembles each stage's starting ``meta`` from the results before it.  Seeding, the device and
precision, the metrics log and validation have modules of their own.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence as TypingSequence

import torch
from torch import nn
from torch.utils.data import Dataset

from dbvio_runtime.errors import DbvioRuntimeError
from dbvio_train.errors import ConfigError, TrainingError

from . import ddp as ddp_mod
from . import sources
from .checkpoint import git_commit, load_checkpoint_dict, remove_stale_temp_files
from .config import TrainConfig, resolve_precision
from .device import check_device_available, cuda_setup, make_precision, training_device
from .metrics_log import METRICS_CSV, MetricsLog
from .seeding import EpochTaggedSampler, SeededItems, seed_everything
from .stage_run import (
    LAST_CHECKPOINT,
    CheckpointPolicy,
    Position,
    StageResult,
    TrainingRun,
    assemble_meta,
    prepare_stage,
    run_stage,
)
from .validation import Validator

__all__ = [
    "CHECKPOINT_DIR", "FINAL_CHECKPOINT", "LAST_CHECKPOINT", "METRICS_CSV", "EpochTaggedSampler", "MetricsLog",
    "SeededItems", "TrainResult", "TrainingError", "Validator", "cuda_setup", "init_from_flownet", "make_precision",
    "seed_everything", "train",
]

CHECKPOINT_DIR = "checkpoints"
FINAL_CHECKPOINT = "final.pt"
_LOG = logging.getLogger("dbvio_train")
#: what the checkpoint of a resumed run hands on to the resumed run's ``meta``
_CARRIED_META = ("validation", "flownet_init", "init_frontend", "precision")


@dataclass
class TrainResult:
    """What :func:`train` produced: the last checkpoint, the metrics rows, the trained model."""

    checkpoint_path: Path
    history: list[dict[str, Any]]
    model: nn.Module | None = None
    finished: bool = True  # False when stopped early by ``stop_after_steps``
    timing: dict[str, float] = field(default_factory=dict)
    #: the config the stages ran (``before_stage`` may have changed the later stages' steps)
    config: TrainConfig | None = None


def train(
    train_cfg: TrainConfig,
    out_dir: str | Path,
    train_sequences: TypingSequence | None = None,
    progress: bool = True,
    resume: bool | str | Path = False,
    stop_after_steps: int | None = None,
    val_sequences: TypingSequence | None = None,
    before_stage: Callable[[int, TrainConfig], TrainConfig] | None = None,
    end_stage_early: Callable[[int, int], bool] | None = None,
) -> TrainResult:
    """Train ``train_cfg``'s stages; checkpoints and ``metrics.csv`` go to ``out_dir``.

    ``train_sequences``: in-memory ``Sequence`` objects (else built from ``train_cfg.data``).
    ``val_sequences``: held-out sequences for ``val_every_epochs`` (else ``data.val_sequences``,
    else the test sequences, built from the config; see :class:`Validator`).
    ``resume``: True = ``out_dir/checkpoints/last.pt``, or a checkpoint path.
    ``stop_after_steps``: stop (with a checkpoint) once the global step count reaches it --
    an interruption on purpose, used by tests and by time-sliced jobs.
    ``before_stage(index, cfg)``: called (on rank 0; the others take its answer) before each stage that
    starts after another ran in this call (not before the first one, nor on resume); it may return
    ``cfg`` with other ``steps_per_epoch`` for stages ``index`` on and nothing else
    (:class:`~dbvio_train.train.budget.BudgetGuard` does).
    Checkpoints then record that config: resume with it.
    ``end_stage_early(index, epoch)``: called (rank 0) after each epoch of a stage but its last; True ends
    the stage there and starts the next (its LR schedule's later epochs are skipped).  A wall-clock
    decision, so a run that used it does not resume to the same curve; the budgeted demo uses it.
    Under ``torchrun`` each rank calls this; rank 0 writes files.
    """
    from dbvio_train.model import DBVIO

    train_cfg.validate()
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / CHECKPOINT_DIR
    check_device_available(train_cfg.device)  # before any data is read (minutes)
    ctx = ddp_mod.init_distributed(train_cfg.device)
    try:
        if ctx.is_main:
            ckpt_dir.mkdir(parents=True, exist_ok=True)
            remove_stale_temp_files(ckpt_dir)
        mcfg = train_cfg.model_config()
        ckpt = _resume_checkpoint(resume, ckpt_dir, mcfg)
        # the order below is the RNG's: seed, data, then the model's initial weights
        seed_everything(train_cfg.seed + ctx.rank)
        device = training_device(train_cfg.device)
        cuda_meta = cuda_setup(device)
        if train_sequences is None:
            train_sequences = sources.build_sequences(train_cfg.data, "train", min_frames=train_cfg.seq_len)
        items = SeededItems(_build_dataset(train_cfg, mcfg, train_sequences), train_cfg.seed)
        model = DBVIO(mcfg)
        if ctx.is_main:
            # DDP averages gradients over ranks: one optimiser step sees batch_size x world_size windows and
            # the configured LR applies to that global batch as it is (no automatic scaling)
            _LOG.info("global batch %d = %d per rank x %d rank(s); learning rates as configured (per step of the "
                      "global batch, not scaled with the world size: scale lr_schedule yourself, e.g. linearly, "
                      "when you change the global batch)", train_cfg.batch_size * ctx.world_size,
                      train_cfg.batch_size, ctx.world_size)
        meta = _run_meta(train_cfg, ctx, mcfg, train_sequences, cuda_meta)
        position, step = Position(0, 0, 0), 0
        if ckpt is not None:
            model.load_state_dict(ckpt["model"])
            position = Position(int(ckpt["stage"]), int(ckpt["epoch"]), int(ckpt["batch"]))
            step = int(ckpt["step"])
            old = ckpt.get("meta") or {}
            meta.update({k: old[k] for k in _CARRIED_META if k in old})  # the best so far survives a resume
        else:
            meta.update(_initial_weights(model, train_cfg))
        model.to(device)
        validator = None
        if train_cfg.val_every_epochs and ctx.is_main:
            if val_sequences is None:
                val_sequences = sources.build_sequences(train_cfg.data, "val")
            validator = Validator(train_cfg, list(val_sequences), out_dir, meta.get("validation"))
        run = TrainingRun(
            ctx=ctx, cfg=train_cfg, model=model, items=items, device=device,
            log=MetricsLog(out_dir, ctx.is_main, keep_up_to_step=step if ckpt is not None else 0),
            checkpoints=CheckpointPolicy(ckpt_dir, train_cfg.checkpoint_every_steps, stop_after_steps),
            validator=validator, progress=progress, end_early=end_stage_early,
        )
        results, run = _run_stages(run, position, step, meta, ckpt, before_stage)
        finished = not (results and results[-1].stopped)
        if finished and ctx.is_main:
            run.checkpoints.keep(FINAL_CHECKPOINT)
        ddp_mod.broadcast_buffers(ctx, model)
        ddp_mod.barrier(ctx)
        run.log.close()
        model.eval().cpu()
        path = ckpt_dir / (FINAL_CHECKPOINT if finished else LAST_CHECKPOINT)
        return TrainResult(path, list(run.log.rows), model, finished, _total_timing(results), run.cfg)
    finally:
        ddp_mod.shutdown(ctx)


def _run_stages(run: TrainingRun, position: Position, step: int, meta: dict[str, Any],
                ckpt: dict[str, Any] | None,
                before_stage: Callable[[int, TrainConfig], TrainConfig] | None = None,
                ) -> tuple[list[StageResult], TrainingRun]:
    """Run the stages from ``position`` on, in order, until one stops early; each starts from the
    ``meta`` assembled from the results before it.  ``ckpt``: the resumed checkpoint (its stage's state).
    Returns the results and the run (its config as ``before_stage`` left it)."""
    results: list[StageResult] = []
    for index in range(position.stage, len(run.cfg.stages)):
        here = index == position.stage
        if before_stage is not None and not here:
            new = ddp_mod.from_rank0(run.ctx, lambda: before_stage(index, run.cfg))
            check_steps_only_change(run.cfg, new, index)
            run = replace(run, cfg=new)
        stage = run.cfg.stages[index]
        precision = resolve_precision(stage.amp_mode(run.cfg.amp), run.device.type)
        sr = prepare_stage(run, position if here else Position(index, 0, 0), step,
                           assemble_meta(meta, results, run.validator), precision, ckpt if here else None)
        result = run_stage(sr)
        results.append(result)
        step = result.step
        if result.stopped:
            break
        if run.ctx.is_main:
            run.checkpoints.keep(f"stage_{stage.name}.pt")
    return results, run


def check_steps_only_change(old: TrainConfig, new: TrainConfig, index: int) -> None:
    """``new`` may differ from ``old`` only in the ``steps_per_epoch`` of stages ``index`` on: anything
    else would change what the stages already run (or the data, model, seed) under the run's feet."""
    if len(new.stages) != len(old.stages):
        raise ConfigError(f"before_stage changed the number of stages ({len(old.stages)} -> {len(new.stages)})")
    for i, (a, b) in enumerate(zip(old.stages, new.stages)):
        same = a == b if i < index else replace(b, steps_per_epoch=a.steps_per_epoch) == a
        if not same:
            what = "a stage that already ran" if i < index else "more than steps_per_epoch of"
            raise ConfigError(f"before_stage changed {what} stage {a.name!r}")
        if i >= index and (b.steps_per_epoch is None or b.steps_per_epoch < 1):
            raise ConfigError(f"before_stage gave stage {a.name!r} steps_per_epoch={b.steps_per_epoch}")
    if replace(new, stages=old.stages) != old:
        raise ConfigError("before_stage changed the run's config outside the stages' steps_per_epoch")


def _total_timing(results: TypingSequence[StageResult]) -> dict[str, float]:
    """Seconds loading data (``data_s``) and stepping (``step_s``), windows trained (``samples``), summed over stages."""
    keys = ("data_s", "step_s", "samples")
    return {k: float(sum(r.timing[k] for r in results)) for k in keys}


def _resume_checkpoint(resume: bool | str | Path, ckpt_dir: Path, mcfg) -> dict[str, Any] | None:
    """The checkpoint to resume from (``resume`` True: ``last.pt``), checked against the config's model."""
    if not resume:
        return None
    path = ckpt_dir / LAST_CHECKPOINT if resume is True else Path(resume)
    ckpt = load_checkpoint_dict(path)
    if ckpt["model_config"] != mcfg.to_dict():
        raise TrainingError(f"{path}: checkpoint model config differs from the config's model")
    return ckpt


def _build_dataset(cfg: TrainConfig, mcfg, sequences) -> Dataset:
    from dbvio_train.data.windows import Augmentation, VioWindowDataset

    return VioWindowDataset(
        sequences,
        seq_len=cfg.seq_len,
        stride=cfg.data.stride,
        k=mcfg.imu_samples - 1,
        height=mcfg.height,
        width=mcfg.width,
        use_depth=mcfg.use_dgf,
        augment=Augmentation(per_frame_gain=cfg.data.augment_frame_gain,
                             sensor_noise=cfg.data.augment_sensor_noise) if cfg.data.augment else False,
        depth_norm=mcfg.depth_normalisation,
        seed=cfg.seed,
        cache_dir=cfg.data.cache_dir,
        raw_frames=True,  # normalisation and augmentation on the training device (finish_on_device)
    )


def _run_meta(cfg: TrainConfig, ctx: ddp_mod.DistContext, mcfg, sequences, cuda_meta: dict[str, Any]) -> dict[str, Any]:
    """The run's own record, the start of every checkpoint's ``meta`` (the stages add theirs:
    :func:`~dbvio_train.train.stage_run.assemble_meta`): the data, the commit, the world size and
    global batch, the CUDA setup, the manifest fields of the training data (:func:`dbvio_train.data.rig.rig_meta`:
    rig, virtual camera, frame interval, and ``depth_normalisation`` -- the model's min/max with the median
    of the training inputs, the one place training records it; export takes min/max from the model and
    the median from here) and, with DGF, which depth source the depth inputs came from."""
    from dbvio_train.data.rig import rig_meta

    meta: dict[str, Any] = {
        "dataset": cfg.data.kind,
        "sequences": [getattr(s, "name", str(i)) for i, s in enumerate(sequences)],
        "commit": git_commit() or "",
        "world_size": ctx.world_size,
        "global_batch": cfg.batch_size * ctx.world_size,
        "metrics": {},
    }
    if cuda_meta:
        meta["cuda"] = cuda_meta
    meta.update(rig_meta(sequences, mcfg.height, mcfg.width, mcfg.depth_normalisation))
    if mcfg.use_dgf:  # which depth source the DGF inputs came from (dbvio-depth's manifest); export copies it
        from dbvio_runtime.depth_provenance import common_source

        meta["depth_source"] = common_source([getattr(s, "depth_provenance", None) for s in sequences])
    return meta


def _initial_weights(model, cfg: TrainConfig) -> dict[str, Any]:
    """A fresh run's initial weights from ``flownet_init`` and then ``init_frontend`` (the trained
    front-end wins where both apply); returns what was loaded, for ``meta``."""
    out: dict[str, Any] = {}
    if cfg.flownet_init:
        out["flownet_init"] = init_from_flownet(model, cfg.flownet_init)
    if cfg.init_frontend:
        from .checkpoint import load_frontend

        out["init_frontend"] = load_frontend(model, cfg.init_frontend)
    return out


def init_from_flownet(model, path: str | Path) -> dict[str, Any]:
    """Initialise the visual encoders from a FlowNetS(-BN) checkpoint file (the ``flownet_init`` key).

    Why: the paper's lineage (DeepVO, VS-VIO) starts its encoders from FlowNetS trained on optical
    flow; a user supplies that file (no weights are downloaded).  Loaded with ``weights_only=True``
    (no code in the file runs) by :func:`dbvio_train.model.load_flownet_state_dict`; returns what was
    loaded, for ``meta["flownet_init"]``.
    """
    from dbvio_runtime.manifest import sha256_file
    from dbvio_train.model import load_flownet_state_dict

    p = Path(path)
    if not p.is_file():
        raise ConfigError("flownet_init: no such checkpoint file", p)
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickled code, a truncated file, not a torch file
        raise ConfigError(f"flownet_init: cannot load it as a weights-only torch checkpoint: {e}", p) from None
    if not isinstance(sd, dict):
        raise ConfigError(f"flownet_init: expected a state dict, got {type(sd).__name__}", p)
    try:
        out = {"path": str(p), "sha256": sha256_file(p),
               "rgb_encoder": len(load_flownet_state_dict(model.rgb_encoder, sd))}
        if getattr(model, "depth_encoder", None) is not None:
            out["depth_encoder"] = len(load_flownet_state_dict(model.depth_encoder, sd))
    except DbvioRuntimeError as e:
        raise ConfigError(f"flownet_init: {e}", p) from None
    _LOG.info("encoders initialised from FlowNetS %s (%s tensors)", p, out)
    return out
